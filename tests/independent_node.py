"""A plant node for the smc-dbc protocol written from docs/protocol.md alone (issue 20).

No import of the project: python-can for the bus, ``struct``-free integer packing, its own CRC
from the spec's parameter table, its own copy of the spec's signal tables, and the plant FMU
stepped through FMPy directly (the file and the parameters are given on the command line, as a
bench would be given them). It plays the plant against ``smc-hil controller``:

- lockstep: INIT, wait for the controller's READY, RUNNING, then per cycle publish y(t_k)
  (classic: HIL_MEAS_EXT then HIL_MEAS), wait for HIL_CMD of counter k (CRC, length, ranges
  checked), apply it over [t_k, t_k+1), step; at the end y(t_N) and FINISHED with N;
- realtime: publish y(t_k) at the wall-clock boundary t_k, apply the newest command of cycle
  k-1 (at most ``--max-age`` late) from t_k;
- ``--fault-cycles``: before the genuine PDU of each listed cycle it sends every malformed frame
  the spec names (unknown ID, remote frame, error frame, wrong length, bad CRC, a head without
  its extension, stale, out of sequence, out of range), after the controller's answer an exact
  duplicate and a PDU with the same counter and other content; the kinds and counts it sent go
  to ``--sent`` (JSON) for the test to compare with the controller's counters.

Rows of ``--rows`` (CSV): k, t, q1, q1_dot, lambda, u1_applied, u2_applied.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import sys
import time
import tomllib
from collections import Counter

import can
from fmpy import extract, read_model_description
from fmpy.fmi2 import FMU2Slave

# -- the spec's tables (docs/protocol.md, "Frames, signals and codes") -------------------------
HIL_CMD, HIL_MEAS_EXT, HIL_MEAS, HIL_MEAS_FD = 0x100, 0x181, 0x182, 0x190
HIL_PLANT_STATUS, HIL_CTRL_STATUS = 0x401, 0x402
#: name: (start bit, bits, signed, scale, min, max)
SIGNALS = {
    HIL_CMD: {"u1": (24, 20, True, 1e-4, -50.0, 50.0), "u2": (44, 20, True, 1e-4, -50.0, 50.0)},
    HIL_MEAS_EXT: {"q1": (0, 34, True, 1e-9, -8.5, 8.5),
                   "q1_dot": (34, 30, True, 4e-9, -2.1, 2.1)},
    HIL_MEAS: {"echo_code": (24, 2, False, 1, 0, 3), "echo_counter": (26, 8, False, 1, 0, 255),
               "lambda": (34, 30, True, 2e-7, -100.0, 100.0)},
    HIL_PLANT_STATUS: {"state": (24, 8, False, 1, 0, 5), "cycle_index": (32, 32, False, 1, 0, 2**32 - 1)},
    HIL_CTRL_STATUS: {"state": (24, 8, False, 1, 0, 6), "cycle_index": (32, 32, False, 1, 0, 2**32 - 1)},
}
PLANT_STATE = {"INIT": 0, "RUNNING": 1, "SAFE_ZERO": 2, "SAFE_HOLD": 3, "FINISHED": 4, "FAULT": 5}
CTRL_STATE = {"INIT": 0, "RUNNING": 1, "HOLD": 2, "FINISHED": 3, "FAULT": 4, "SAFE_STOP": 5,
              "READY": 6}
ECHO = {"COMMAND": 0, "INITIAL": 1, "SAFE_ZERO": 2, "SAFE_HOLD": 3}
UNKNOWN_ID = 0x7FF


# -- E2E profile 5 with the spec's parameters ----------------------------------------------------
def crc16(data: bytes) -> int:
    """CRC-16/AUTOSAR: polynomial 0x1021, init 0xFFFF, not reflected, no final XOR."""
    crc = 0xFFFF
    for byte in data:
        crc ^= byte << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1021) & 0xFFFF if crc & 0x8000 else (crc << 1) & 0xFFFF
    return crc


def protect(frame_id: int, data: bytearray, counter: int, covered: bytes = b"") -> bytearray:
    """Counter into byte 2, then the CRC over bytes 2.., ``covered`` (HIL_MEAS: the extension's
    8 bytes) and the data ID low byte first, into bytes 0-1 low byte first."""
    data[2] = counter % 256
    crc = crc16(bytes(data[2:]) + covered + bytes((frame_id & 0xFF, frame_id >> 8)))
    data[0], data[1] = crc & 0xFF, crc >> 8
    return data


def crc_ok(frame_id: int, data: bytes, covered: bytes = b"") -> bool:
    return len(data) > 2 and data[0] | data[1] << 8 == crc16(
        bytes(data[2:]) + covered + bytes((frame_id & 0xFF, frame_id >> 8)))


# -- packing (little-endian bit numbering, two's complement) -------------------------------------
def pack(frame_id: int, values: dict, length: int = 8) -> bytearray:
    whole = 0
    for name, (start, bits, signed, scale, lo, hi) in SIGNALS[frame_id].items():
        raw = round(min(max(values.get(name, 0), lo), hi) / scale)
        whole |= (raw & ((1 << bits) - 1)) << start
    return bytearray(whole.to_bytes(length, "little"))


def unpack(frame_id: int, data: bytes) -> dict:
    whole, out = int.from_bytes(data, "little"), {}
    for name, (start, bits, signed, scale, lo, hi) in SIGNALS[frame_id].items():
        raw = (whole >> start) & ((1 << bits) - 1)
        if signed and raw >> (bits - 1):
            raw -= 1 << bits
        out[name] = raw * scale
    return out


def in_range(frame_id: int, values: dict) -> bool:
    return all(math.isfinite(values[n]) and s[4] <= values[n] <= s[5]
               for n, s in SIGNALS[frame_id].items())


def msg(frame_id: int, data, fd: bool = False, **kw) -> can.Message:
    return can.Message(arbitration_id=frame_id, data=bytes(data), is_extended_id=False,
                       is_fd=fd, bitrate_switch=fd, **kw)


# -- the plant: the FMU through FMPy -----------------------------------------------------------
class FmuPlant:
    """ConstrainedRobot FMI 2.0 co-simulation, parameters by name, inputs u1/u2 [N]."""

    OUTPUTS = ("q1", "q1_dot", "lambda")

    def __init__(self, path: str, params: dict) -> None:
        md = read_model_description(path)
        self.vr = {v.name: v.valueReference for v in md.modelVariables}
        self.fmu = FMU2Slave(guid=md.guid, unzipDirectory=extract(path),
                             modelIdentifier=md.coSimulation.modelIdentifier, instanceName="node")
        self.fmu.instantiate()
        self.fmu.setupExperiment(startTime=0.0)
        self.fmu.enterInitializationMode()
        names = [n for n in params if n in self.vr]
        self.fmu.setReal([self.vr[n] for n in names], [float(params[n]) for n in names])
        self.fmu.exitInitializationMode()

    def set_inputs(self, u: dict) -> None:
        self.fmu.setReal([self.vr["u1"], self.vr["u2"]], [u["u1"], u["u2"]])

    def outputs(self) -> dict:
        return dict(zip(self.OUTPUTS, self.fmu.getReal([self.vr[n] for n in self.OUTPUTS])))

    def step(self, t: float, h: float, u: dict) -> dict:
        self.set_inputs(u)
        self.fmu.doStep(currentCommunicationPoint=t, communicationStepSize=h)
        return self.outputs()

    def close(self) -> None:
        self.fmu.terminate()
        self.fmu.freeInstance()


# -- the node ----------------------------------------------------------------------------------
class PlantNode:
    def __init__(self, bus: can.BusABC, args) -> None:
        self.bus, self.args = bus, args
        self.dt = 1.0 / args.rate
        self.n = round(args.duration * args.rate)
        self.status_counter = 0
        self.last_cmd: int | None = None  # counter of the last accepted command
        self.sent: Counter[str] = Counter()
        self.faults = set(args.fault_cycles)

    # bus
    def status(self, state: str, k: int) -> None:
        data = pack(HIL_PLANT_STATUS, {"state": PLANT_STATE[state], "cycle_index": k})
        self.bus.send(msg(HIL_PLANT_STATUS, protect(HIL_PLANT_STATUS, data, self.status_counter)))
        self.status_counter += 1

    def pdu(self, k: int, y: dict, echo: tuple[str, int]) -> list[can.Message]:
        if "echo" in self.args.broken:  # a deliberately broken node: always "INITIAL"
            echo = ("INITIAL", 0)
        values = {**y, "echo_code": ECHO[echo[0]], "echo_counter": echo[1] % 256}
        ext, head = pack(HIL_MEAS_EXT, values), pack(HIL_MEAS, values)
        if self.args.fd:
            data = protect(HIL_MEAS_FD, head + ext, k)
            return [msg(HIL_MEAS_FD, data, fd=True)]
        return [msg(HIL_MEAS_EXT, ext), msg(HIL_MEAS, protect(HIL_MEAS, head, k, bytes(ext)))]

    def publish(self, frames) -> None:
        for f in frames:
            self.bus.send(f)

    def command(self, m: can.Message) -> tuple[int, dict] | None:
        """(counter, u) of a valid HIL_CMD, else None (length, CRC, ranges)."""
        if m.arbitration_id != HIL_CMD or m.is_error_frame or m.is_remote_frame \
                or len(m.data) != 8 or not crc_ok(HIL_CMD, m.data):
            return None
        u = unpack(HIL_CMD, m.data)
        return (m.data[2], u) if in_range(HIL_CMD, u) else None

    def wait_ready(self, timeout_s: float = 60.0) -> None:
        """INIT every 0.1 s until a valid HIL_CTRL_STATUS arrives (the spec's handshake)."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            self.status("INIT", 0)
            m = self.bus.recv(0.1)
            if m is not None and m.arbitration_id == HIL_CTRL_STATUS and len(m.data) == 8 \
                    and crc_ok(HIL_CTRL_STATUS, m.data):
                return  # READY or any later state: a controller is there
        raise SystemExit("no READY from the controller")

    def wait_command(self, k: int, timeout_s: float) -> dict | None:
        deadline = time.monotonic() + timeout_s
        while (left := deadline - time.monotonic()) > 0:
            m = self.bus.recv(left)
            got = None if m is None else self.command(m)
            if got is not None and got[0] == k % 256 and got[0] != self.last_cmd:
                self.last_cmd = got[0]
                return got[1]
        return None

    # the malformed frames of the spec, kind by kind
    def before(self, k: int, y: dict, echo) -> None:
        frames = self.pdu(k, y, echo)
        head = frames[-1]
        self._send("unknown", [msg(UNKNOWN_ID, bytes(8))])
        self._send("unknown", [msg(head.arbitration_id, b"", is_remote_frame=True, dlc=8)])
        self._send("unknown", [can.Message(arbitration_id=0x20000004, is_error_frame=True,
                                           data=bytes(8), is_extended_id=True)])
        self._send("corrupted", [msg(head.arbitration_id, head.data[:7], fd=self.args.fd)])
        bad = bytearray(head.data)
        bad[5] ^= 0x10
        self._send("corrupted", frames[:-1] + [msg(head.arbitration_id, bad, fd=self.args.fd)])
        if not self.args.fd:  # a head whose extension was lost
            self._send("incomplete", [frames[-1]])
        self._send("stale", self.pdu(k - 3, y, echo))
        self._send("out_of_sequence", self.pdu(k + 5, y, echo))
        self._send("out_of_range", self._out_of_range(k, y, echo))

    def _out_of_range(self, k: int, y: dict, echo) -> list[can.Message]:
        """lambda at its largest raw value (107.37 N > 100 N) under a valid CRC."""
        values = {**y, "echo_code": ECHO[echo[0]], "echo_counter": echo[1] % 256}
        ext, head = pack(HIL_MEAS_EXT, values), pack(HIL_MEAS, values)
        whole = int.from_bytes(head, "little") | ((1 << 29) - 1) << 34
        whole &= ~(1 << 63)
        head = bytearray(whole.to_bytes(8, "little"))
        if self.args.fd:
            return [msg(HIL_MEAS_FD, protect(HIL_MEAS_FD, head + ext, k), fd=True)]
        return [msg(HIL_MEAS_EXT, ext), msg(HIL_MEAS, protect(HIL_MEAS, head, k, bytes(ext)))]

    def after(self, k: int, y: dict, echo) -> None:
        self._send("repeated", self.pdu(k, y, echo))
        other = {**y, "q1": y["q1"] + 1e-3}
        self._send("masquerade", self.pdu(k, other, echo))

    def _send(self, kind: str, frames) -> None:
        self.publish(frames)
        self.sent[kind] += 1

    # the run
    def lockstep(self, plant: FmuPlant, u0: dict, rows) -> None:
        u, echo = dict(u0), ("INITIAL", 0)
        plant.set_inputs(u)  # y(t_0) with u(0): lambda feeds through u2
        y = plant.outputs()
        if "handshake" not in self.args.broken:  # a broken node starts without INIT and READY
            self.wait_ready()
            self.status("RUNNING", 0)
        for k in range(self.n):
            if k in self.faults:
                self.before(k, y, echo)
            self.publish(self.pdu(k, y, echo))
            cmd = self.wait_command(k, self.args.timeout)
            if k in self.faults:
                self.after(k, y, echo)
            if cmd is not None:
                u, echo = cmd, ("COMMAND", k)
            rows.writerow([k, k * self.dt, y["q1"], y["q1_dot"], y["lambda"], u["u1"], u["u2"]])
            y = plant.step(k * self.dt, self.dt, u)
        self.publish(self.pdu(self.n, y, echo))
        rows.writerow([self.n, self.n * self.dt, y["q1"], y["q1_dot"], y["lambda"], "", ""])
        self.status("FINISHED", self.n)

    def receive_until(self, deadline: float, k: int) -> None:
        """Commands until ``deadline`` (perf_counter [s]), then every frame already queued
        (a node running late still takes its commands); the newest valid one is kept."""
        while True:
            left = deadline - time.perf_counter()
            m = self.bus.recv(max(left, 0.0))
            if m is None:
                if left <= 0:
                    return
                continue
            got = self.command(m)
            if got is not None and got[0] != self.last_cmd:
                j = k - 1 - (k - 1 - got[0]) % 256  # the latest published cycle with it
                self.last_cmd, self.newest = got[0], (j, got[1])

    def realtime(self, plant: FmuPlant, u0: dict, rows) -> None:
        u, echo = dict(u0), ("INITIAL", 0)
        plant.set_inputs(u)
        y = plant.outputs()
        self.wait_ready()
        self.status("RUNNING", 0)
        self.newest: tuple[int, dict] | None = None  # (cycle, command) received, not applied
        start = time.perf_counter() + 0.2
        k = 0
        while k < self.n:
            self.receive_until(start + k * self.dt, k)  # then whatever is queued
            late = time.perf_counter() > start + (k + 1) * self.dt  # a whole period missed
            if not late:
                self.publish(self.pdu(k, y, echo))  # y(t_k) and what acted over [t_k-1, t_k)
            if self.newest is not None and k - 1 - self.newest[0] <= self.args.max_age:
                u, echo = self.newest[1], ("COMMAND", self.newest[0])  # acts from t_k on
            self.newest = None
            rows.writerow([k, k * self.dt, y["q1"], y["q1_dot"], y["lambda"], u["u1"], u["u2"]])
            y = plant.step(k * self.dt, self.dt, u)
            k += 1
        while (left := start + self.n * self.dt - time.perf_counter()) > 0:
            self.bus.recv(left)
        self.publish(self.pdu(self.n, y, echo))
        rows.writerow([self.n, self.n * self.dt, y["q1"], y["q1_dot"], y["lambda"], "", ""])
        self.status("FINISHED", self.n)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--interface", default="unix_dgram")
    p.add_argument("--channel", required=True)
    p.add_argument("--fmu", required=True, help="ConstrainedRobot FMI 2.0 co-simulation FMU")
    p.add_argument("--scenario", required=True, help="TOML whose [plant] table holds parameters")
    p.add_argument("--initial", required=True, help="u(0) as u1,u2 [N]")
    p.add_argument("--rate", type=float, default=1000.0)
    p.add_argument("--duration", type=float, required=True)
    p.add_argument("--mode", choices=("lockstep", "realtime"), default="lockstep")
    p.add_argument("--timeout", type=float, default=10.0, help="lockstep wait for CMD(k) [s]")
    p.add_argument("--max-age", type=int, default=2, help="realtime: cycles a command may be late")
    p.add_argument("--fd", action="store_true")
    p.add_argument("--fault-cycles", type=int, nargs="*", default=[])
    p.add_argument("--broken", nargs="*", default=[], choices=("handshake", "echo"),
                   help="break a rule on purpose (for the conformance test)")
    p.add_argument("--rows", required=True)
    p.add_argument("--sent", default=None)
    args = p.parse_args(argv)
    with open(args.scenario, "rb") as fh:
        params = tomllib.load(fh)["plant"]
    u1, u2 = (float(x) for x in args.initial.split(","))
    kwargs = {"send_timeout": 1.0} if args.interface == "unix_dgram" else {}
    plant = FmuPlant(args.fmu, params)
    try:
        with can.Bus(interface=args.interface, channel=args.channel, fd=args.fd, **kwargs) as bus, \
                open(args.rows, "w", newline="") as fh:
            rows = csv.writer(fh)
            rows.writerow(["k", "t", "q1", "q1_dot", "lambda", "u1_applied", "u2_applied"])
            node = PlantNode(bus, args)
            getattr(node, args.mode)(plant, {"u1": u1, "u2": u2}, rows)
    finally:
        plant.close()
    if args.sent:
        with open(args.sent, "w") as fh:
            json.dump(dict(node.sent), fh)
    return 0


if __name__ == "__main__":
    sys.exit(main())
