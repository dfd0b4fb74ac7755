"""``smc-hil conformance --role plant|controller``: play the other side of docs/protocol.md
against a node under test and say, check by check, which rules it meets.

``--role controller`` tests a controller (this command is its plant); ``--role plant`` tests a
plant (this command is its controller). Lockstep only: the node under test and this command
must use the same config (``--config``/``--set``, or ``--bus`` for the usual bus kinds). Every
frame of the node under test is checked by the project's own receiver (length, CRC, DBC ranges,
counters); the session then runs the protocol's sequence and injects the faults of the spec:

- controller: READY before anything else; one command per measurement, with its counter, in
  time; no answer to a corrupted, an out-of-range or a repeated measurement; after the plant's
  SAFE_ZERO no command and a HOLD (or SAFE_STOP / FINISHED) status;
- plant: INIT, nothing published before READY, y(t_0) with counter 0 and echo INITIAL after
  RUNNING; consecutive counters; the echo names the command that acted (after a lost command,
  the last valid one; an out-of-range command is not applied, the genuine one that follows is);
  the command watchdog goes safe within ``watchdog.command_cycles`` (+1) silent cycles; FINISHED
  with the last cycle's index.

Exit 0 only if every check passed, 1 otherwise; ``--junit FILE`` writes the checks as JUnit XML
(one testcase each).
"""

from __future__ import annotations

import argparse
import time
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path

from bridge.can import codec as cc
from bridge.can.e2e import profile5_crc
from bridge.can.transport import open_transport
from bridge.config.hil_config import load_hil_config
from bridge.config.run_config import RunConfig
from bridge.core.cycle import counter_of
from smc_hil.errors import UserError

#: How long the node under test gets, by default, to announce itself and start (READY / INIT,
#: then its first frame) [s]: ``--announce-timeout``.
ANNOUNCE_TIMEOUT_S = 30.0
#: How long a frame that must not come is waited for [s].
GRACE_S = 0.05
#: A plant that publishes within this after its INIT without READY fails the handshake [s].
NO_START_WINDOW_S = 0.5
#: Cycles with injected faults (counted from 0) and the default length of a session.
FAULT_CYCLES = (10, 20)
DEFAULT_CYCLES = 60
#: ``--bus KIND:WHERE`` -> the --set items it stands for.
BUS_KINDS = {"unix": "bus.transport=embedded bus.embedded_server=unix bus.channel={}",
             "hub": "bus.transport=embedded bus.embedded_server=hub bus.port={}",
             "socketcan": "bus.transport=socketcan bus.channel={}",
             "virtual": "bus.transport=virtual bus.channel={}"}


@dataclass
class Check:
    name: str
    ok: bool = True
    notes: list[str] = field(default_factory=list)

    def fail(self, why: str) -> None:
        self.ok = False
        if len(self.notes) < 5:
            self.notes.append(why)


class Session:
    """One conformance session: the bus, the project's codec, the checks by name."""

    def __init__(self, cfg: RunConfig | dict) -> None:

        self.config = RunConfig.of(cfg)
        bus = self.config.bus
        self.tx = cc.Codec(bus.dbc_path, fd=bus.fd)  # what this side sends
        self.rx = cc.Codec(bus.dbc_path, fd=bus.fd)  # what the node sends
        self.bus = open_transport(bus)
        self.timeout_s = self.config.timing.lockstep_timeout_s
        self.checks: dict[str, Check] = {}
        self.announce_s = ANNOUNCE_TIMEOUT_S  # --announce-timeout

    def check(self, name: str) -> Check:
        return self.checks.setdefault(name, Check(name))

    def send(self, msgs) -> None:
        for m in msgs:
            self.bus.send(m)

    def frames(self, timeout_s: float, until=None):
        """(name, values, msg) of the node's valid frames until ``timeout_s`` passes or
        ``until(name, values)`` is true (that frame included, then stop)."""
        deadline = time.monotonic() + timeout_s
        while (left := deadline - time.monotonic()) > 0:
            msg = self.bus.recv(left)
            if msg is None:
                return
            decoded = self.rx.decode(msg)
            if decoded is None:
                continue
            yield decoded[0], decoded[1], msg
            if until is not None and until(*decoded):
                return

    def finish_frame_checks(self, own: set[str]) -> None:
        """The node's every frame: the receiver's reject counts (of this session)."""
        rej = self.rx.rejected()
        c = self.check("length and CRC of every frame")
        if rej["corrupted"]:
            c.fail(f"{rej['corrupted']} frame(s) of a wrong length or with a bad CRC")
        c = self.check("values within the DBC ranges")
        if rej["out_of_range"]:
            c.fail(f"{rej['out_of_range']} frame(s), the last {self.rx.last_out_of_range}")
        c = self.check("E2E counters")
        for kind in ("repeated", "masquerade", "stale", "out_of_sequence", "incomplete"):
            if rej[kind]:
                c.fail(f"{rej[kind]} frame(s) {kind}")

    def close(self) -> None:
        self.bus.close()

    # frames of this side
    def status(self, frame: str, state: str, k: int):
        return [self.tx.encode(frame, {"state": self.tx.state_code(frame, state),
                                       "cycle_index": k})]

    def broken_crc(self, msgs):
        out = [cc.can.Message(arbitration_id=m.arbitration_id, data=bytearray(m.data),
                              is_extended_id=False, is_fd=m.is_fd, bitrate_switch=m.is_fd)
               for m in msgs]
        out[-1].data[0] ^= 0xFF
        return out

    def out_of_range(self, name: str, values: dict, counter: int):
        """The PDU of ``name`` with its last payload signal at the largest raw value, CRC made
        to match (a value beyond the DBC's max: the raw bits reach further)."""
        msgs = [cc.can.Message(arbitration_id=m.arbitration_id, data=bytearray(m.data),
                               is_extended_id=False, is_fd=m.is_fd, bitrate_switch=m.is_fd)
                for m in self.tx.encode_pdu(name, values, counter)]
        head = msgs[-1]
        sig = max((s for s in self.tx.frame(name).signals if s.name not in cc.HEADER),
                  key=lambda s: s.start)
        whole = int.from_bytes(head.data, "little") & ~(((1 << sig.length) - 1) << sig.start)
        whole |= ((1 << (sig.length - 1)) - 1) << sig.start
        head.data[:] = whole.to_bytes(len(head.data), "little")
        crc = profile5_crc(bytes(head.data) + b"".join(bytes(m.data) for m in msgs[:-1]),
                           head.arbitration_id)
        head.data[0], head.data[1] = crc & 0xFF, crc >> 8
        return msgs


# -- the node under test is a controller: this side is its plant -------------------------------
MEAS = {"q1": 0.0, "q1_dot": 0.0, "lambda": 6.0}
#: Controller states that say it stopped commanding.
STOPPED = ("HOLD", "SAFE_STOP", "FINISHED")


def test_controller(s: Session, cycles: int) -> None:
    pdu = s.tx.measurement_pdu
    s.send(s.status(cc.PLANT_STATUS, "INIT", 0))
    c = s.check("handshake: READY before the first measurement")
    ready = any(n == cc.CTRL_STATUS and s.rx.state_name(n, v["state"]) == "READY"
                for n, v, _ in s.frames(s.announce_s, _is_status(s, cc.CTRL_STATUS)))
    if not ready:
        c.fail(f"no HIL_CTRL_STATUS READY within {s.announce_s} s")
        return
    s.send(s.status(cc.PLANT_STATUS, "RUNNING", 0))
    echo = {"echo_code": s.tx.echo_code("INITIAL"), "echo_counter": 0}
    answers = s.check("one command per measurement, its counter, within lockstep_timeout_s")
    faults = s.check("no answer to a corrupted, out-of-range or repeated measurement")
    for k in range(cycles):
        values = {**MEAS, "q1": 1e-4 * k, **echo}
        if k in FAULT_CYCLES:
            s.send(s.broken_crc(s.tx.encode_pdu(pdu, values, k)))
            s.send(s.out_of_range(pdu, values, k))
            for n, v, _ in s.frames(GRACE_S, None):
                if n == cc.COMMAND:
                    faults.fail(f"cycle {k}: a command answered a faulty measurement")
        s.send(s.tx.encode_pdu(pdu, values, k))
        got = [m for n, _, m in s.frames(s.timeout_s, lambda n, v: n == cc.COMMAND)
               if m.arbitration_id == s.tx.frame(cc.COMMAND).frame_id]
        if not got:
            answers.fail(f"cycle {k}: no command within {s.timeout_s} s")
            return
        if got[-1].data[2] != counter_of(k):
            answers.fail(f"cycle {k}: command counter {got[-1].data[2]}")
        if k in FAULT_CYCLES:
            s.send(s.tx.encode_pdu(pdu, values, k))  # an exact repeat
            if any(n == cc.COMMAND for n, _, _ in s.frames(GRACE_S)):
                faults.fail(f"cycle {k}: a command answered a repeated measurement")
        echo = {"echo_code": s.tx.echo_code("COMMAND"), "echo_counter": counter_of(k)}
    stop = s.check("on the plant's SAFE_ZERO: no command, then HOLD/SAFE_STOP/FINISHED")
    s.send(s.status(cc.PLANT_STATUS, "SAFE_ZERO", cycles))
    safe_echo = {"echo_code": s.tx.echo_code("SAFE_ZERO"), "echo_counter": 0}
    reported = False
    for j in range(cycles, cycles + 3):  # a safe plant runs on without waiting
        s.send(s.tx.encode_pdu(pdu, {**MEAS, **safe_echo}, j))
        for n, v, _ in s.frames(4 * GRACE_S):
            if n == cc.COMMAND:
                stop.fail(f"cycle {j}: a command after SAFE_ZERO")
            elif n == cc.CTRL_STATUS and s.rx.state_name(n, v["state"]) in STOPPED:
                reported = True
    stopped = _is_state(s, cc.CTRL_STATUS, STOPPED)
    for n, v, _ in ([] if reported else s.frames(1.0, stopped)):
        reported = reported or stopped(n, v)
    if not reported:
        stop.fail("no HIL_CTRL_STATUS HOLD, SAFE_STOP or FINISHED within 1 s")


# -- the node under test is a plant: this side is its controller -------------------------------
def test_plant(s: Session, cycles: int) -> None:
    c = s.check("handshake: INIT, nothing published before READY, RUNNING, y(t_0)")
    pdu_id = s.tx.frame(s.tx.measurement_pdu).frame_id
    # one announce window for INIT and y(t_0) both: a node that never starts costs it once
    deadline = time.monotonic() + s.announce_s
    init = [1 for n, v, _ in s.frames(s.announce_s, _is_state(s, cc.PLANT_STATUS, ("INIT",)))
            if n == cc.PLANT_STATUS]
    if not init:
        c.fail(f"no HIL_PLANT_STATUS INIT within {s.announce_s} s")
    if any(m.arbitration_id == pdu_id for _, _, m in s.frames(NO_START_WINDOW_S)):
        c.fail("a measurement before READY")
    first, running = None, False
    while first is None and time.monotonic() < deadline:
        s.send(s.status(cc.CTRL_STATUS, "READY", 0))
        for n, v, m in s.frames(0.1, lambda n, v: n == s.tx.measurement_pdu):
            if n == cc.PLANT_STATUS and s.rx.state_name(n, v["state"]) == "RUNNING":
                running = True
            if n == s.tx.measurement_pdu:
                first = (v, m)
    if first is None:
        c.fail("no measurement after READY")
        return
    if not running:
        c.fail("no HIL_PLANT_STATUS RUNNING before y(t_0)")
    values, msg = first
    if msg.data[2] != 0 or s.tx.echo_name(values["echo_code"]) != "INITIAL":
        c.fail(f"y(t_0): counter {msg.data[2]}, echo {s.tx.echo_name(values['echo_code'])}")
    s.send(s.status(cc.CTRL_STATUS, "RUNNING", 0))
    counters = s.check("measurement counters k mod 256, one after the other")
    echo = s.check("echo names the command that acted (lost: the last valid; out of range: "
                   "not applied)")
    cmd = {"u1": 0.0, "u2": 0.0}
    valid = None  # counter of the last command the plant should have applied
    k, last = 0, msg
    while k < cycles:
        if k in FAULT_CYCLES[:1]:  # a lost command: CRC broken
            s.send(s.broken_crc([s.tx.encode(cc.COMMAND, cmd, counter=k)]))
        elif k in FAULT_CYCLES[1:]:  # out of range first, then the genuine one
            s.send(s.out_of_range(cc.COMMAND, cmd, k))
            s.send([s.tx.encode(cc.COMMAND, cmd, counter=k)])
            valid = k
        else:
            s.send([s.tx.encode(cc.COMMAND, cmd, counter=k)])
            valid = k
        nxt = _next_measurement(s, s.timeout_s * 2)
        if nxt is None:
            counters.fail(f"no measurement after cycle {k}")
            return
        v, last = nxt
        k += 1
        if last.data[2] != counter_of(k):
            counters.fail(f"cycle {k}: counter {last.data[2]}")
        want = ("COMMAND", counter_of(valid)) if valid is not None else ("INITIAL", 0)
        got = (s.tx.echo_name(v["echo_code"]), int(v["echo_counter"]))
        if got[0] != want[0] or (want[0] == "COMMAND" and got[1] != want[1]):
            echo.fail(f"y(t_{k}): echo {got}, expected {want}")
    watchdog = s.check("command watchdog: safe within watchdog.command_cycles + 1 cycles")
    limit = s.config.watchdog.command_cycles + 1
    silent, safe, finished = 0, False, None
    deadline = time.monotonic() + (limit + 2) * s.timeout_s + 5.0
    while time.monotonic() < deadline and finished is None:
        for n, v, m in s.frames(0.2):
            if m.arbitration_id == pdu_id:
                silent += 1
                last = m
            elif n == cc.PLANT_STATUS:
                state = s.rx.state_name(n, v["state"])
                safe = safe or (state in ("SAFE_ZERO", "SAFE_HOLD") and silent <= limit)
                if state == "FINISHED":
                    finished = int(v["cycle_index"])
    if not safe:
        watchdog.fail(f"no SAFE_ZERO/SAFE_HOLD within {limit} silent cycles")
    end = s.check("FINISHED with cycle_index N (the last measurement's cycle)")
    if finished is None:
        end.fail("no HIL_PLANT_STATUS FINISHED")
    elif counter_of(finished) != last.data[2]:
        end.fail(f"FINISHED cycle_index {finished}, last measurement counter {last.data[2]}")


def _next_measurement(s: Session, timeout_s: float):
    for n, v, m in s.frames(timeout_s, lambda n, v: n == s.tx.measurement_pdu):
        if n == s.tx.measurement_pdu:
            return v, m
    return None


def _is_status(s: Session, frame: str):
    return lambda n, v: n == frame


def _is_state(s: Session, frame: str, states):
    return lambda n, v: n == frame and s.rx.state_name(n, v["state"]) in states


# -- report ------------------------------------------------------------------------------------
def report(checks: list[Check], role: str) -> str:
    lines = [f"smc-dbc conformance of a {role}:"]
    for c in checks:
        lines.append(f"  {'PASS' if c.ok else 'FAIL'}  {c.name}"
                     + (f": {'; '.join(c.notes)}" if c.notes else ""))
    failed = sum(not c.ok for c in checks)
    lines.append(f"{len(checks) - failed} of {len(checks)} checks passed")
    return "\n".join(lines)


def write_junit(path: Path, checks: list[Check], role: str) -> None:
    suite = ET.Element("testsuite", name=f"smc-dbc conformance ({role})", tests=str(len(checks)),
                       failures=str(sum(not c.ok for c in checks)), errors="0")
    for c in checks:
        case = ET.SubElement(suite, "testcase", classname=f"smc-dbc.{role}", name=c.name)
        if not c.ok:
            ET.SubElement(case, "failure", message="; ".join(c.notes) or "failed")
    tree = ET.ElementTree(suite)
    ET.indent(tree)
    tree.write(path, encoding="utf-8", xml_declaration=True)


EPILOG = """\
the node under test and this command use the same config; lockstep only. examples:
  smc-hil bus                                                     # prints --set bus.channel=DIR
  smc-hil controller --set bus.channel=DIR --duration 1 --out runs/c &
  smc-hil conformance --role controller --bus unix:DIR
  smc-hil plant --set bus.channel=DIR --out runs/p &
  smc-hil conformance --role plant --bus unix:DIR --junit plant.xml
--bus KIND:WHERE: unix:DIR, hub:PORT, socketcan:IFACE, virtual:NAME (or --set the bus keys).
exit 0 only if every check passed, 1 if one failed, 2 for a usage mistake.
"""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.epilog = EPILOG
    parser.add_argument("--role", required=True, choices=("plant", "controller"),
                        help="the role of the node under test (this command plays the other)")
    parser.add_argument("--bus", default=None, metavar="KIND:WHERE",
                        help="the bus: unix:DIR, hub:PORT, socketcan:IFACE, virtual:NAME")
    parser.add_argument("--config", default=None, metavar="FILE", help="HIL config (default "
                        "hil_configs/default.toml); the same as the node under test's")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    parser.add_argument("--cycles", type=int, default=DEFAULT_CYCLES,
                        help=f"cycles of the session (default {DEFAULT_CYCLES}; a plant under "
                             "test must run at least this + watchdog.command_cycles + 2)")
    parser.add_argument("--junit", type=Path, default=None, metavar="FILE",
                        help="write the checks as JUnit XML")
    parser.add_argument("--announce-timeout", type=float, default=ANNOUNCE_TIMEOUT_S, metavar="S",
                        help="how long the node under test gets to announce itself and send its "
                             f"first frame (default {ANNOUNCE_TIMEOUT_S:g} s; start it within this)")


def bus_sets(spec: str | None) -> list[str]:
    if spec is None:
        return []
    kind, _, where = spec.partition(":")
    if kind not in BUS_KINDS or not where:
        raise UserError(f"conformance: --bus {spec!r}: expected KIND:WHERE with KIND one of "
                        f"{', '.join(BUS_KINDS)}")
    return BUS_KINDS[kind].format(where).split()


def run(args: argparse.Namespace) -> int:

    if args.cycles <= max(FAULT_CYCLES):
        raise UserError(f"conformance: --cycles {args.cycles}: at least {max(FAULT_CYCLES) + 1} "
                        "(faults are injected at cycles " + ", ".join(map(str, FAULT_CYCLES)) + ")")
    config = RunConfig.of(load_hil_config(args.config, [*bus_sets(args.bus), *args.set]))
    if config.protocol != "smc-dbc" or config.timing.mode != "lockstep":
        raise UserError("conformance: bus.protocol = \"smc-dbc\" and timing.mode = \"lockstep\" "
                        f"only (got {config.protocol!r}, {config.timing.mode!r})")
    if not args.announce_timeout > 0:
        raise UserError(f"conformance: --announce-timeout {args.announce_timeout}: a positive "
                        "number of seconds")
    session = Session(config)
    session.announce_s = args.announce_timeout
    try:
        (test_controller if args.role == "controller" else test_plant)(session, args.cycles)
        session.finish_frame_checks(set())
    finally:
        session.close()
    checks = list(session.checks.values())
    print(report(checks, args.role))
    if args.junit:
        write_junit(args.junit, checks, args.role)
    return 0 if all(c.ok for c in checks) else 1
