"""Master side: CiA 402 drives and a force sensor as one link for the controller.

Per cycle the master is the SYNC producer (``exchange``): it sends the RPDO of every drive
(controlword, target torque 0x6071), then one SYNC; each drive applies its RPDO on that SYNC,
and the drives and the sensor answer with their TPDOs (statusword, torque actual, position,
velocity; force). State changes go the same way, one SYNC per step of the CiA 402 state
machine, so bring-up and shutdown are paced by the protocol and run at any speed (the CI VM is
about 25x slower). canopen's ``BaseNode402`` is the drive proxy (PDO pointers, statusword
decoding, controlword); the transition table is canopen's ``State402``. The cyclic frames
themselves (RPDO, SYNC, TPDO) are raw bytes on the master's own loop
(:mod:`bridge.protocols.cia402.cyclic`), packed by codecs compiled from the configured PDO maps.
"""

from __future__ import annotations

import logging
import math
import struct
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path

import canopen
from canopen.profiles.p402 import BaseNode402, OperationMode, State402
from canopen.sdo import SdoAbortedError, SdoCommunicationError

from bridge.protocols.cia402 import od as odefs
from bridge.protocols.cia402.cyclic import CyclicMaster
from bridge.protocols.cia402.od import HEARTBEAT_BASE
from bridge.protocols.cia402.pdo import PdoCodec
from bridge.protocols.cia402.scaling import Allocation, AxisScaling, SensorScaling
from bridge.protocols.cia402.schema import AxisSettings, Cia402Settings, SensorSettings
from smc_hil.errors import UserError

log = logging.getLogger(__name__)

MODES = {"cyclic_synchronous_torque": "CYCLIC SYNCHRONOUS TORQUE",
         "profile_torque": "PROFILED TORQUE"}
CW_QUICK_STOP = State402.CW_QUICK_STOP
FAULT_STATES = ("FAULT", "FAULT REACTION ACTIVE")
CW_ENABLE = State402.CW_OPERATION_ENABLED


class DriveError(RuntimeError):
    """A drive did not do what the protocol asked (mode, state, PDO)."""


@dataclass(frozen=True)
class SyncTiming:
    """What the SYNC consumers are told (CiA 301): 0x1006 communication cycle period and 0x1007
    synchronous window length [us] (0: not used), 0x1019 synchronous counter overflow value
    (0: SYNC without counter)."""

    period_us: int
    window_us: int
    counter_overflow: int


def sync_window_s(c: Cia402Settings, period_s: float | None, realtime: bool) -> float:
    """How long after a SYNC its TPDOs are accepted [s]. Lockstep has no clock: the wait bound
    ``tpdo_timeout_s``; realtime: ``tpdo_window_s``, absent: one period (the next SYNC)."""
    if not realtime or period_s is None:
        return c.tpdo_timeout_s
    return c.tpdo_window_s or min(period_s, c.tpdo_timeout_s)


def write_sync_objects(node, timing: SyncTiming, who: str) -> None:
    """0x1006, 0x1007 (where the dictionary has them) and 0x1019 by SDO, in the order CiA 301
    requires: 0x1019 may be written only while 0x1006 is 0 (else abort 0x08000022), so 0x1006
    goes to 0 first, then 0x1019 and 0x1007, then 0x1006 gets the period. A counter the node
    cannot take is a user error, not a silent SYNC without identity."""
    od = node.object_dictionary
    if timing.counter_overflow and 0x1019 not in od:
        raise UserError(f"{who} (node {node.id}) has no 0x1019 (synchronous counter overflow) "
                        "in its dictionary: set cia402.sync_counter_overflow = 0")
    for index, value in ((0x1006, 0), (0x1019, timing.counter_overflow),
                         (0x1007, timing.window_us), (0x1006, timing.period_us)):
        if index in od:
            node.sdo[index].raw = value


class SdoRefused(UserError, SdoAbortedError):
    """A node aborted an SDO access of the set-up: the configuration does not fit the node
    (exit 2). The message names the node, the object and the abort code's CiA 301 meaning.
    Still an ``SdoAbortedError`` with its ``code``: canopen's own handling of particular
    aborts (a PDO map of fixed length) keeps working through the guard."""

    def __init__(self, message: str, code: int) -> None:
        UserError.__init__(self, message)
        self.code = code

    def __str__(self) -> str:
        return self.args[0]


def abort_meaning(code: int) -> str:
    """``0x08000022 (Data can not be ...)``: the code in hex with canopen's CiA 301 text."""
    return f"0x{code:08X} ({SdoAbortedError.CODES.get(code, 'not a CiA 301 abort code')})"


def _object_name(node, index: int, subindex: int, data: bytes | None = None) -> str:
    """``0x1019:00 (Synchronous counter overflow value)``, `` = value`` for a write."""
    var = node.object_dictionary.get_variable(index, subindex)
    text = f"0x{index:04X}:{subindex:02X} ({var.name if var is not None else 'not in the EDS'})"
    if data is not None and var is not None:
        try:
            text += f" = {var.decode_raw(data)}"
        except Exception:  # a value the dictionary cannot decode: the bytes say it
            text += f" = 0x{bytes(data).hex()}"
    return text


def guard_sdo(node, who: str) -> None:
    """From now on every SDO access of ``node`` that fails raises one line: a refusal
    (abort) as :class:`SdoRefused`, no answer as :class:`DriveError`, each naming ``who``
    (e.g. "drive x"), the node-ID and the object. Wraps the client's upload/download, through
    which canopen's variables and PDO maps make every access."""
    sdo = node.sdo
    upload, download = sdo.upload, sdo.download

    def failed(exc: Exception, verb: str, obj: str) -> Exception:
        where = f"{who} (node {node.id}): SDO {verb} of {obj}"
        if isinstance(exc, SdoAbortedError):
            return SdoRefused(f"{where} refused: abort {abort_meaning(exc.code)}", exc.code)
        return DriveError(f"{where} failed: {exc}")

    def guarded_upload(index: int, subindex: int) -> bytes:
        try:
            return upload(index, subindex)
        except (SdoAbortedError, SdoCommunicationError) as exc:
            raise failed(exc, "read", _object_name(node, index, subindex)) from None

    def guarded_download(index: int, subindex: int, data: bytes, force_segment: bool = False):
        try:
            return download(index, subindex, data, force_segment)
        except (SdoAbortedError, SdoCommunicationError) as exc:
            raise failed(exc, "write", _object_name(node, index, subindex, data)) from None

    sdo.upload, sdo.download = guarded_upload, guarded_download


#: Statusword -> canopen's 402 state name (a pure function of the word: filled as words come).
_STATE_OF_STATUSWORD: dict[int, str] = {}

#: 0x6076 (motor rated torque) is in mN m (CiA 402).
RATED_TORQUE_UNIT_NM = 1e-3


@dataclass
class LinkEvents:
    """What went wrong on the bus, for the run's report."""

    emcy: list[str] = field(default_factory=list)
    heartbeat_lost: list[str] = field(default_factory=list)
    missed_cycles: int = 0
    fault_resets: int = 0


def _load_od(node_id: int, eds: str | None, default, key: str):
    """The node's dictionary: its EDS (resolved from the config's folder at load) or ``default``."""
    if not eds:
        return default(node_id)
    if not Path(eds).is_file():
        raise UserError(f"{key}: EDS file {eds} does not exist (a relative path is taken from "
                        "the config file's folder)")
    try:
        return canopen.import_od(eds, node_id)
    except Exception as exc:  # canopen raises many kinds for a malformed file
        raise UserError(f"{key}: EDS file {eds} cannot be read: {exc}") from None


class DriveAxis:
    """One CiA 402 drive of axis ``name`` (x or y), configured from ``cia402.drives.<name>``."""

    def __init__(self, network: canopen.Network, name: str, axis: AxisSettings) -> None:
        self.name, self.axis = name, axis
        self.scaling = AxisScaling.from_config(axis)
        od = _load_od(axis.node_id, axis.eds, odefs.drive_od, f"cia402.drives.{name}.eds")
        self.node = BaseNode402(axis.node_id, od)
        network.add_node(self.node)
        self.who = f"drive {name}"
        #: measurement names, made once (the cycle builds the measurement every SYNC)
        self.names = (f"{name}.position", f"{name}.velocity", f"{name}.torque")
        self.rpdo: PdoCodec | None = None
        self._rpdo_is_controlword: tuple[bool, ...] = ()
        self._rpdo_pack: Callable[..., bytes] | None = None
        self.tpdos: list[PdoCodec] = []
        self.statusword_seen = False  # a TPDO with 0x6041 came: ``state`` is the drive's

    def configure(self, c: Cia402Settings, timing: SyncTiming) -> None:
        """NMT pre-operational, then by SDO (values from the ``[cia402]`` settings ``c``): 0x6007,
        0x605A, 0x6085, 0x1017, 0x1006/0x1007/0x1019, PDO mapping, mode of operation; the raw
        codecs of RPDO 1 and TPDO 1-2 are compiled from the saved maps."""
        node = self.node
        guard_sdo(node, self.who)
        node.nmt.state = "PRE-OPERATIONAL"
        write_sync_objects(node, timing, self.who)
        self.check_rated_torque()
        node.sdo[0x6007].raw = c.abort_connection_option
        node.sdo[0x605A].raw = c.quick_stop_option_code
        node.sdo[0x6085].raw = c.quick_stop_deceleration
        node.sdo[0x1017].raw = c.heartbeat_ms
        # Consumer heartbeat time: the drive watches the master (node-ID << 16 | time in ms).
        node.sdo[0x1016][1].raw = (c.master_node_id << 16) | c.master_heartbeat_timeout_ms
        node.tpdo.read()
        node.rpdo.read()
        self._map(node.rpdo, 1, (0x6040, 0x6071))
        self._map(node.tpdo, 1, (0x6041, 0x6077))
        self._map(node.tpdo, 2, (0x6064, 0x606C))
        for pdos, used in ((node.rpdo, 1), (node.tpdo, 2)):
            for number, pdo_map in pdos.map.items():
                if number > used and pdo_map.enabled:
                    pdo_map.enabled = False
                    pdo_map.save()
        self.rpdo = PdoCodec.from_map(node.rpdo[1])
        self._rpdo_is_controlword = tuple(i == 0x6040 for i in self.rpdo.indices)
        #: the map written above (controlword, target torque): one pack, no list per SYNC
        self._rpdo_pack = self.rpdo.layout.pack if self.rpdo.indices == (0x6040, 0x6071) else None
        self.tpdos = [PdoCodec.from_map(node.tpdo[n]) for n in (1, 2)]
        for codec in self.tpdos:  # as canopen's setup_pdos: 0 until the first TPDO
            node.tpdo_values.update(dict.fromkeys(codec.indices, 0))
        self._set_mode(MODES[c.mode])

    def check_rated_torque(self) -> None:
        """0x6076 [mN m] against ``rated_torque_Nm``: 0x6071 and 0x6077 are per mille of it, so
        a mismatch scales every force. Written first where ``write_rated_torque`` says so (and
        the drive takes it); a mismatch left is a user error before any torque."""
        want = round(self.axis.rated_torque_Nm / RATED_TORQUE_UNIT_NM)
        key = f"cia402.drives.{self.name}.rated_torque_Nm"
        if want == 0:
            raise UserError(f"{key}: value {self.axis.rated_torque_Nm:g} N m is below 0x6076's "
                            "resolution (allowed: at least 0.001 N m, as the drive's 0x6076)")
        if 0x6076 not in self.node.object_dictionary:
            raise UserError(f"{key}: {self.who} (node {self.node.id}) has no 0x6076 (motor rated "
                            "torque) in its dictionary: the per-mille torques cannot be checked")
        if self.axis.write_rated_torque and self.node.sdo[0x6076].raw != want:
            self.node.sdo[0x6076].raw = want
        have = self.node.sdo[0x6076].raw
        if have != want:
            raise UserError(
                f"{key}: value {self.axis.rated_torque_Nm:g} N m, but {self.who} (node "
                f"{self.node.id}) has 0x6076 (motor rated torque) = {have} mN m: every torque "
                f"would be off by {have / want:.3g}x (allowed: {have * RATED_TORQUE_UNIT_NM:g}, "
                f"or cia402.drives.{self.name}.write_rated_torque = true where the drive "
                "takes 0x6076)")

    @staticmethod
    def _map(pdos, number: int, indices: tuple[int, ...]) -> None:
        pdo_map = pdos[number]
        pdo_map.clear()
        for index in indices:
            pdo_map.add_variable(index)
        pdo_map.trans_type = 1  # synchronous: RPDO applied / TPDO sampled on every SYNC
        pdo_map.enabled = True
        pdo_map.save()

    def _set_mode(self, mode: str) -> None:
        if not self.node.is_op_mode_supported(mode):
            raise DriveError(f"drive {self.name} (node {self.node.id}): mode {mode} not "
                             f"supported (0x6502 = 0x{self.node.sdo[0x6502].raw:08X})")
        self.node.sdo[0x6060].raw = OperationMode.NAME2CODE[mode]
        shown = self.node.sdo[0x6061].raw
        if shown != OperationMode.NAME2CODE[mode]:
            raise DriveError(f"drive {self.name}: 0x6061 shows mode {shown} after setting {mode}")

    def rpdo_frame(self, controlword: int, permille: int) -> bytes:
        """RPDO 1's data: controlword 0x6040 and target torque 0x6071 [per mille]."""
        if self._rpdo_pack is not None:
            return self._rpdo_pack(controlword, permille)
        return self.rpdo.pack(*[controlword if cw else permille for cw in self._rpdo_is_controlword])

    def store(self, codec: PdoCodec):
        """Sink of one TPDO: its values into ``tpdo_values``, where canopen's ``BaseNode402``
        reads the statusword (its 402 state decoding stays canopen's)."""
        values, indices = self.node.tpdo_values, codec.indices
        has_status = 0x6041 in indices

        def sink(raw: tuple) -> None:
            values.update(zip(indices, raw))
            if has_status:
                self.statusword_seen = True
        return sink

    @property
    def state(self) -> str:
        """canopen's decoding of the last statusword (``BaseNode402.state``), remembered per
        statusword value: the cycle asks several times per SYNC."""
        word = self.node.tpdo_values.get(0x6041)
        if word is None:  # before the first TPDO configuration: canopen's own way (SDO)
            return self.node.state
        state = _STATE_OF_STATUSWORD.get(word)
        if state is None:
            state = _STATE_OF_STATUSWORD[word] = self.node.state
        return state

    @property
    def reported_state(self) -> str | None:
        """The state the drive's statusword last reported; None before its first TPDO (the
        stats say what the drive said, never a state assumed for it)."""
        return self.node.state if self.statusword_seen else None

    def next_controlword(self, target: str, reset_faults: bool = False) -> int | None:
        """Controlword for the next step toward ``target`` (None when there, or when the drive
        is in FAULT and ``reset_faults`` is false: a fault is never reset behind the user)."""
        current = self.state
        if current == target or (current in FAULT_STATES and not reset_faults):
            return None
        if current in FAULT_STATES:
            return State402.CW_SWITCH_ON_DISABLED  # fault reset (rising edge of bit 7)
        step = target if (current, target) in State402.TRANSITIONTABLE \
            else State402.next_state_indirect(current)
        return State402.TRANSITIONTABLE.get((current, step), State402.CW_DISABLE_VOLTAGE)

    def torque_actual(self) -> int:
        """0x6077 of the last TPDO [per mille]."""
        return self.node.tpdo_values[0x6077]

    def reader(self, quantity: str) -> Callable[[], float]:
        """The reader of ``quantity`` (position [m], velocity [m/s] or torque [N]) from the last
        TPDO values, made once: the same scaling as :meth:`measurement`, no dict per SYNC."""
        v, s = self.node.tpdo_values, self.scaling
        return {"position": lambda: s.counts_to_position(v[0x6064]),
                "velocity": lambda: s.units_to_velocity(v[0x606C]),
                "torque": lambda: s.permille_to_force(v[0x6077])}[quantity]

    def measurement(self) -> dict[str, float]:
        v, s, (position, velocity, torque) = self.node.tpdo_values, self.scaling, self.names
        return {position: s.counts_to_position(v[0x6064]),
                velocity: s.units_to_velocity(v[0x606C]),
                torque: s.permille_to_force(v[0x6077])}


class ForceSensor:
    """The force sensor: counts at 0x2000 by TPDO 1 (``mode = "tpdo"``) or a raw frame."""

    def __init__(self, network: canopen.Network, sensor: SensorSettings) -> None:
        self.settings = sensor
        self.scaling = SensorScaling(sensor.counts_per_N, sensor.direction)
        self.counts = 0
        self.network = network
        self.node = None
        #: frame mode: INTEGER32 little endian in bytes 0-3; tpdo mode: compiled at configure
        self.codec = PdoCodec(sensor.frame_cob_id, ((odefs.FORCE_OBJECT, 0),), struct.Struct("<i"))
        if sensor.mode == "tpdo":
            self.node = canopen.RemoteNode(sensor.node_id,
                                           _load_od(sensor.node_id, sensor.eds,
                                                    odefs.sensor_od, "cia402.sensor.eds"))
            network.add_node(self.node)

    who = "force sensor"

    def configure(self, timing: SyncTiming, heartbeat_ms: int) -> None:
        """tpdo mode: SYNC objects, 0x1017 (its heartbeat, watched like the drives'), TPDO 1."""
        if self.node is None:
            return
        guard_sdo(self.node, self.who)
        self.node.nmt.state = "PRE-OPERATIONAL"
        write_sync_objects(self.node, timing, self.who)
        self.node.sdo[0x1017].raw = heartbeat_ms
        self.node.tpdo.read()
        DriveAxis._map(self.node.tpdo, 1, (self.settings.object_index,))
        self.codec = PdoCodec.from_map(self.node.tpdo[1])

    def store(self, raw: tuple) -> None:
        """Sink of the sensor's TPDO or frame (one handler for its COB-ID): the counts."""
        self.counts = raw[0]

    def measurement(self) -> dict[str, float]:
        return {"sensor.force": self.scaling.counts_to_force(self.counts)}


class HeartbeatWatch:
    """The master's heartbeat consumer (its 0x1016 entries): every CANopen node of the config
    -- both drives and, in tpdo mode, the force sensor -- by name."""

    def __init__(self, nodes: Mapping[str, canopen.RemoteNode]) -> None:
        self.last = dict.fromkeys(nodes, time.monotonic())
        for who, node in nodes.items():
            node.nmt.add_heartbeat_callback(self._seen(who))
        self._reported: set[str] = set()

    def _seen(self, who: str) -> Callable[[int], None]:
        def callback(state: int) -> None:
            self.last[who] = time.monotonic()
        return callback

    def arm(self) -> None:
        """From the NMT start on: every node was just heard of (its 0x1017 is running)."""
        now = time.monotonic()
        self.last = dict.fromkeys(self.last, now)

    def silent(self, timeout_s: float) -> list[tuple[str, float]]:
        """(name, silence [s]) of every node not heard for longer than ``timeout_s``, each
        reported once."""
        now = time.monotonic()
        if now - min(self.last.values(), default=now) <= timeout_s:  # every SYNC: all heard lately
            return []
        out = [(who, now - t) for who, t in self.last.items()
               if now - t > timeout_s and who not in self._reported]
        self._reported.update(who for who, _ in out)
        return out


class Cia402Link:
    """Two drives (x, y) and a force sensor behind one SYNC-paced exchange.

    ``start()`` brings the drives to OPERATION ENABLED and returns the measurement at t0;
    ``exchange(u)`` commands u1, u2 [N] and returns the measurement one SYNC later;
    ``stop()`` quick-stops (if asked) and brings the drives down to SWITCH ON DISABLED.
    Configured from the typed ``[cia402]`` settings ``c`` (``RunConfig.protocol_settings``).
    """

    def __init__(self, network: canopen.Network, c: Cia402Settings, period_s: float | None = None,
                 pace: Callable[[], None] | None = None) -> None:
        self.network, self.c, self.period_s = network, c, period_s
        self.pace = pace  # realtime: waits for the next SYNC deadline (None: SYNC at once)
        self.allocation = Allocation(c.gamma)
        self.drives = {name: DriveAxis(network, name, c.drives[name]) for name in ("x", "y")}
        self.sensor = ForceSensor(network, c.sensor)
        self.measure_map = dict(c.measurements)
        #: (name, reader) per measurement, bound once (:meth:`measurement` runs every SYNC)
        self._readers = [(name, self._reader(source)) for name, source in self.measure_map.items()]
        self.events = LinkEvents()
        self.clamps = 0
        self.controlword = State402.CW_DISABLE_VOLTAGE
        self.bcm = c.sync_producer == "bcm"
        realtime = pace is not None or self.bcm
        window_s = sync_window_s(c, period_s, realtime)
        # 0x1007 only when the window is configured: a node's own window would also bind the
        # state walks, which tolerate slow answers (below).
        told_us = round(c.tpdo_window_s * 1e6) if realtime and c.tpdo_window_s else 0
        self.timing = SyncTiming(round(period_s * 1e6) if period_s else 0, told_us,
                                 c.sync_counter_overflow)
        #: State walks (bring-up, fault reset, shutdown) wait for their answers as in lockstep:
        #: a late statusword there only slows the walk, it is never a plant period's measurement.
        self.state_window_s = c.tpdo_timeout_s
        self.cyclic = CyclicMaster(network, window_s, c.sync_counter_overflow, period_s)
        self._last_permille = self._each(0)
        self._heartbeat = None
        self.heartbeats = HeartbeatWatch({d.who: d.node for d in self.drives.values()}
                                         | ({self.sensor.who: self.sensor.node}
                                            if self.sensor.node is not None else {}))
        for drive in self.drives.values():
            drive.node.emcy.add_callback(self._emcy_callback(drive.name))

    # -- set-up ------------------------------------------------------------------------------
    def _nodes(self) -> list:
        """The CANopen nodes the master talks to: both drives and, in tpdo mode, the sensor."""
        nodes = [d.node for d in self.drives.values()]
        if self.sensor.node is not None:
            nodes.append(self.sensor.node)
        return nodes

    def _each(self, value: int) -> dict[str, int]:
        """The same controlword or target torque for every drive."""
        return {n: value for n in self.drives}

    def wait_for_nodes(self, timeout_s: float) -> None:
        """Until every node answers an SDO read of 0x1000 (device type): drives boot slowly."""
        deadline = time.monotonic() + timeout_s
        for node in self._nodes():
            while True:
                try:
                    _ = node.sdo[0x1000].raw  # an SDO read: answers once the node is up
                    break
                except (SdoCommunicationError, SdoAbortedError) as exc:
                    if time.monotonic() > deadline:
                        raise DriveError(f"node {node.id} does not answer SDO within "
                                         f"{timeout_s} s: {exc}") from None

    def configure(self) -> None:
        """SDO configuration of every node and NMT start; no torque yet."""
        for drive in self.drives.values():
            drive.configure(self.c, self.timing)
        self.sensor.configure(self.timing, self.c.heartbeat_ms)
        self._start_heartbeat()
        self._watch_tpdos()
        self.cyclic.attach()  # SDO done: from here the master's loop alone reads the bus
        self.network.nmt.state = "OPERATIONAL"  # broadcast NMT start
        self.heartbeats.arm()

    def _start_heartbeat(self) -> None:
        """The master's own heartbeat (state byte 0x05, operational) every master_heartbeat_ms:
        what the drives' 0x1016 consumes, so a dead master is detected the standard way."""
        if self._heartbeat is None:
            self._heartbeat = self.network.send_periodic(
                HEARTBEAT_BASE + self.c.master_node_id, bytes([0x05]),
                self.c.master_heartbeat_ms / 1000)

    def stop_heartbeat(self) -> None:
        if self._heartbeat is not None:
            self._heartbeat.stop()
            self._heartbeat = None

    def _watch_tpdos(self) -> None:
        """Every TPDO (and the sensor's frame) as one raw handler of the cyclic exchange."""
        for drive in self.drives.values():
            for codec in drive.tpdos:
                self.cyclic.add_tpdo(codec, drive.store(codec))
        self.cyclic.add_tpdo(self.sensor.codec, self.sensor.store)

    def _emcy_callback(self, name: str):
        def callback(err) -> None:
            text = f"drive {name}: EMCY 0x{err.code:04X} ({err.get_desc() or 'no description'})"
            if err.code:
                log.warning(text)
                self.events.emcy.append(text)
        return callback

    # -- one SYNC ------------------------------------------------------------------------------
    def sync(self, controlwords: Mapping[str, int], permille: Mapping[str, int],
             window_s: float | None = None) -> bool:
        """Send the RPDOs and one SYNC; wait for every TPDO. False if one did not come."""
        self.send_rpdos(controlwords, permille)
        return self.sync_wait(window_s)

    def send_rpdos(self, controlwords: Mapping[str, int], permille: Mapping[str, int]) -> None:
        """RPDO 1 of every drive, all in one go (:meth:`CyclicMaster.send_all`): applied by the
        drives on the next SYNC. On the unix bus they leave with that SYNC, at its deadline, in
        one datagram; elsewhere as soon as the law has computed them, the SYNC apart."""
        self.cyclic.send_all([(drive.rpdo.cob_id, drive.rpdo_frame(controlwords[name], permille[name]))
                              for name, drive in self.drives.items()])

    def sync_wait(self, window_s: float | None = None) -> bool:
        """One SYNC; every TPDO it triggers, within its window (``window_s``, default the
        cycle's). False if one did not come."""
        self.send_sync(window_s)
        return self.collect()

    def send_sync(self, window_s: float | None = None) -> None:
        """One SYNC at its deadline (paced), with the RPDOs waiting for it; the TPDOs it
        triggers are read by :meth:`collect`."""
        if self.pace is not None:
            self.pace()
        self.cyclic.sync(window_s)

    def collect(self) -> bool:
        """Every TPDO of the last SYNC, within its window; False (counted) if one did not come."""
        complete = self.cyclic.collect()
        if not complete:
            self.events.missed_cycles += 1
        return complete

    def transition(self, target: str, reset_faults: bool = False) -> int:
        """Walk every drive to ``target``, one SYNC per step (canopen's State402 table);
        returns the number of SYNCs sent."""
        for n_syncs in range(self.c.max_state_syncs):
            cws = {n: d.next_controlword(target, reset_faults) for n, d in self.drives.items()}
            if all(cw is None for cw in cws.values()):
                return n_syncs
            cws = {n: target_cw(target) if cw is None else cw for n, cw in cws.items()}
            self.sync(cws, self._each(0), self.state_window_s)
        states = ", ".join(f"{n}: {d.state}" for n, d in self.drives.items())
        raise DriveError(f"drives did not reach {target} within "
                         f"{self.c.max_state_syncs} SYNCs ({states})")

    def start(self) -> dict[str, float]:
        """Bring the drives to OPERATION ENABLED; the last SYNC samples the plant at t0."""
        self.configure()
        self.transition("SWITCHED ON")
        self.sync(self._each(CW_ENABLE), self._each(0), self.state_window_s)
        not_enabled = {n: d.state for n, d in self.drives.items() if d.state != "OPERATION ENABLED"}
        if not_enabled:
            raise DriveError(f"drives not in OPERATION ENABLED after enable: {not_enabled}")
        self.controlword = CW_ENABLE
        if self.bcm:  # t0 known: from here the kernel sends the SYNCs
            self.cyclic.use_bcm()
        return self.measurement()

    def read_only(self) -> dict[str, float]:
        """Dry run: one SYNC with the drives left disabled; the measurement it returns."""
        self.sync(self._each(State402.CW_DISABLE_VOLTAGE), self._each(0))
        return self.measurement()

    def axis_commands(self, command: Mapping[str, float]) -> dict[str, int]:
        """u1, u2 [N] -> 0x6071 per mille of each axis (allocation (11) and drive scaling)."""
        tau = self.allocation.forces(command["u1"], command["u2"])
        out = {}
        for name, drive in self.drives.items():
            out[name], clamped = drive.scaling.force_to_permille(tau[name])
            self.clamps += clamped
        return out

    def command(self, command: Mapping[str, float]) -> None:
        """u1, u2 [N] to the drives' RPDOs, applied over the period that starts at the next SYNC."""
        permille = self._last_permille = self.axis_commands(command)
        controlword = self.controlword  # send_rpdos with one controlword for all
        self.cyclic.send_all([(drive.rpdo.cob_id, drive.rpdo_frame(controlword, permille[name]))
                              for name, drive in self.drives.items()])

    def exchange(self, command: Mapping[str, float]) -> dict[str, float] | None:
        """Apply u1, u2 [N] over the next period; the measurement one SYNC later (None: lost)."""
        self.command(command)
        return self.measurement() if self.sync_wait() else None

    def measurement(self) -> dict[str, float]:
        """The controller's measurement from the last TPDOs: ``cia402.measurements`` name ->
        its source's value, read by the readers bound once (:meth:`_reader`)."""
        return {name: read() for name, read in self._readers}

    def _reader(self, source: str) -> Callable[[], float]:
        """The reader of one source (``schema.SOURCES``): a drive's position, velocity or
        torque, the sensor's force, or u1/u2 of the allocation's inverse of the axis torques."""
        owner, quantity = source.split(".")
        if owner == "sensor":
            sensor = self.sensor
            return lambda: sensor.scaling.counts_to_force(sensor.counts)
        if owner == "allocation":  # Allocation.inputs' one row, no dict per SYNC
            (wx, wy), fx, fy = (self.allocation.input_weights(quantity),
                                self.drives["x"].reader("torque"), self.drives["y"].reader("torque"))
            return lambda: wx * fx() + wy * fy()
        return self.drives[owner].reader(quantity)

    # -- supervision ---------------------------------------------------------------------------
    def problem(self) -> str | None:
        """First reason to stop: a drive in FAULT or QUICK STOP, a lost heartbeat, an EMCY."""
        for name, drive in self.drives.items():
            state = drive.state  # one decoding per drive and SYNC
            if state == "OPERATION ENABLED":
                continue
            if state in FAULT_STATES:
                last = self.events.emcy[-1] if self.events.emcy else "no EMCY received"
                return f"drive {name} in FAULT (last EMCY: {last})"
            return f"drive {name} left OPERATION ENABLED (now {state})"
        for who, silent in self.heartbeats.silent(self.c.heartbeat_timeout_s):
            text = f"{who}: no heartbeat for {silent:.3f} s"
            self.events.heartbeat_lost.append(text)
            return text
        if self.events.emcy and self.c.on_emcy == "quick_stop":
            return self.events.emcy[-1]
        return None

    def fault_reset(self) -> int | None:
        """Fault reset (bit 7 rising edge) and re-enable with zero torque; the number of SYNCs
        it took (each one is a plant period), or None if a drive stays disabled."""
        self.events.fault_resets += 1
        self.events.emcy.clear()
        try:
            n_syncs = self.transition("OPERATION ENABLED", reset_faults=True)
            if any(d.state != "OPERATION ENABLED" for d in self.drives.values()):
                return None
            return n_syncs
        except DriveError as exc:
            log.warning("fault reset failed: %s", exc)
            return None

    def quick_stop(self) -> int:
        """Quick stop every drive (controlword 0x0002, applied on the next SYNC), then keep
        SYNCing while a drive ramps its torque down (0x605A/0x6085): synchronous drives need
        the SYNCs to go on, and the ramp is over when 0x6077 reads zero. Returns the SYNCs sent."""
        self.controlword = CW_QUICK_STOP
        cws, zero = self._each(CW_QUICK_STOP), self._each(0)
        # The target stays what it was: the drive ramps from the torque it applies, not from 0.
        self.sync(cws, dict(self._last_permille))
        for n_syncs in range(1, self._ramp_syncs() + 1):
            if not any(d.state == "QUICK STOP ACTIVE" and d.torque_actual() for d in self.drives.values()):
                return n_syncs
            self.sync(cws, zero)
        log.warning("quick stop: torque not zero after %d SYNCs", self._ramp_syncs())
        return self._ramp_syncs() + 1

    def _ramp_syncs(self) -> int:
        """Bound of the ramp: rated torque down to zero at 0x6085 [per mille/s], plus margin."""
        if self.period_s is None:
            return self.c.max_state_syncs
        ramp_s = 1000.0 / self.c.quick_stop_deceleration
        return math.ceil(ramp_s / self.period_s) + self.c.max_state_syncs

    def stop(self) -> None:
        """A normal stop: quick stop (the torque ramps down as 0x605A/0x6085 say, never cut
        from OPERATION ENABLED), then disable voltage down to SWITCH ON DISABLED, then NMT
        pre-operational (no more TPDOs)."""
        self.cyclic.stop_producer()  # the shutdown walk on loop SYNCs, as the bring-up
        try:
            if any(d.state == "OPERATION ENABLED" for d in self.drives.values()):
                self.quick_stop()
            self.transition("SWITCH ON DISABLED")
        finally:
            self.network.nmt.state = "PRE-OPERATIONAL"  # first: then the drives stop consuming
            self.stop_heartbeat()


def target_cw(state: str) -> int:
    """The controlword that keeps a drive in ``state``."""
    return {"OPERATION ENABLED": CW_ENABLE, "SWITCHED ON": State402.CW_SWITCH_ON,
            "READY TO SWITCH ON": State402.CW_SHUTDOWN}.get(state, State402.CW_DISABLE_VOLTAGE)
