"""The smc-dbc controller's compiled cycle: receive-decode-law-encode in one C call (issue 21).

fmu_src/c/cycle/cycle.c (built by ``fmu_src.build.ensure_cycle_library`` with the SmcController
law of law.c linked in, as the compiled loop's) takes a received datagram of the embedded unix
bus as bytes, checks and decodes the measurement PDU as :mod:`bridge.can.frame_codec` and
:mod:`bridge.can.e2e` do, steps the C law (the twin of controller/, equal to it bit for bit) and
encodes the command frame into a preallocated datagram, with the row of controller.csv beside it.
Python keeps the wait (``select``, ``recv_into``), the send, the row log and the watchdogs.

The kernel takes only the ordinary datagram (the plant's PDU, in sequence, accepted); anything
else -- a status frame, a gap, a rejected or unknown frame -- goes to the Python path of
:class:`bridge.protocols.smc_dbc.link.DbcPlantLink`, which counts it as always. The state both
paths keep (the last cycle, the receiver's last counter and CRC history, the extension frame
held, the plant's last sequence number) is copied into Python before and back after such a
datagram (:meth:`CycleKernel.to_python`, :meth:`CycleKernel.from_python`).

:func:`why_python` names what the kernel cannot serve; the link then runs today's Python path
and says so once (``controller_path`` in controller_stats.json and metrics.json timing).
``timing.controller_cycle = "python"`` forces the Python path.
"""

from __future__ import annotations

import ctypes
import functools
import socket
import struct

import can
import numpy as np

from bridge.can import codec as cc
from bridge.can.frame_codec import FrameCodec
from bridge.can.transport import TransportIOError
from bridge.can.unix_bus import DATAGRAM, UnixDatagramBus
from controller.cartesian import CartesianController  # the laws law.c mirrors
from controller.friction1d import FrictionController
from fmu_src.build import ensure_cycle_library
from fmu_src.controller_map import WIRING, controller_params
from fmu_src.variables import SMC_CONTROLLER

MAX_SIGNALS, MAX_IO, MAX_FRAMES = 16, 16, 8
#: cycReceive's codes besides k >= 0 (fmu_src/c/cycle/cycle.h).
NONE, SLOW, LAW_FAILED, TIMEOUT, RECV_FAILED = -1, -2, -3, -4, -5
#: ``timing.controller_cycle``: the compiled cycle where it can serve, or the Python path always.
CYCLE_CHOICES = ("auto", "python")
_ORIGIN = _CAN_ID = struct.Struct("=I")
#: Offset of the sender's node id in a frame's datagram (after canfd_frame and the stamp).
_ORIGIN_AT = 80


class _Signal(ctypes.Structure):
    _fields_ = [("start", ctypes.c_int32), ("length", ctypes.c_int32), ("is_signed", ctypes.c_int32),
                ("identity", ctypes.c_int32), ("scale", ctypes.c_double), ("offset", ctypes.c_double),
                ("minimum", ctypes.c_double), ("maximum", ctypes.c_double)]


class _Frame(ctypes.Structure):
    _fields_ = [("frame_id", ctypes.c_uint32), ("length", ctypes.c_int32), ("n", ctypes.c_int32),
                ("has_header", ctypes.c_int32), ("sig", _Signal * MAX_SIGNALS)]


class Cyc(ctypes.Structure):
    """fmu_src/c/cycle/cycle.h ``Cyc``, field for field."""
    _fields_ = [("ext", _Frame), ("head", _Frame), ("cmd", _Frame), ("realtime", ctypes.c_int32),
                ("cmd_fd", ctypes.c_int32), ("cmd_brs", ctypes.c_int32), ("period", ctypes.c_double),
                ("law", ctypes.c_void_p), ("n_in", ctypes.c_int32), ("n_out", ctypes.c_int32),
                ("n_cmd", ctypes.c_int32), ("in_vr", ctypes.c_uint32 * MAX_IO),
                ("out_vr", ctypes.c_uint32 * MAX_IO), ("in_src", ctypes.c_int32 * MAX_IO),
                ("cmd_src", ctypes.c_int32 * MAX_SIGNALS), ("n_row", ctypes.c_int32),
                ("row_src", ctypes.c_int32 * (2 * MAX_IO + 2)), ("last_k", ctypes.c_int64),
                ("e2e_last", ctypes.c_int32), ("crc_now", ctypes.c_int32 * 256),
                ("crc_before", ctypes.c_int32 * 256), ("ext_data", ctypes.c_uint8 * 64),
                ("ext_fresh", ctypes.c_int32), ("origin_known", ctypes.c_int32),
                ("origin", ctypes.c_uint32), ("seq_last", ctypes.c_uint32), ("serving", ctypes.c_int32),
                ("k", ctypes.c_int64), ("values", ctypes.c_double * (2 * MAX_SIGNALS + MAX_IO)),
                ("row", ctypes.c_double * (2 * MAX_IO + 2)), ("clamps", ctypes.c_int64 * MAX_SIGNALS),
                ("tx", ctypes.c_uint8 * DATAGRAM.size),
                ("rx", ctypes.c_uint8 * (MAX_FRAMES * DATAGRAM.size + 1)), ("rx_size", ctypes.c_int64),
                ("error", ctypes.c_int32)]


#: Index of the law's first output in ``Cyc.values`` (cycle.c OUT0).
OUT0 = 2 * MAX_SIGNALS


@functools.cache
def load_library() -> ctypes.CDLL:
    """The cycle library (built on first use, cached), loaded once per process."""
    lib = ctypes.CDLL(str(ensure_cycle_library()))
    if lib.cycSize() != ctypes.sizeof(Cyc):
        raise RuntimeError(f"cycle.h Cyc is {lib.cycSize()} bytes, cycle_kernel.Cyc "
                           f"{ctypes.sizeof(Cyc)}: the two layouts differ")
    lib.cycReceive.argtypes = [ctypes.POINTER(Cyc), ctypes.c_long]
    lib.cycReceive.restype = ctypes.c_long
    lib.cycWait.argtypes = [ctypes.POINTER(Cyc), ctypes.c_int, ctypes.c_double]
    lib.cycWait.restype = ctypes.c_long
    lib.cycServe.argtypes = [ctypes.POINTER(Cyc)]
    lib.cycServe.restype = ctypes.c_long
    lib.cycEncode.argtypes = [ctypes.POINTER(Cyc)]
    lib.cycEncode.restype = None
    lib.cycCrc.argtypes = [ctypes.c_char_p, ctypes.c_long, ctypes.c_uint]
    lib.cycCrc.restype = ctypes.c_uint
    lib.ctl_create.argtypes = [ctypes.POINTER(ctypes.c_uint), ctypes.c_size_t,
                               ctypes.POINTER(ctypes.c_double), ctypes.POINTER(ctypes.c_int)]
    lib.ctl_create.restype = ctypes.c_void_p
    lib.ctl_message.argtypes = [ctypes.c_void_p]
    lib.ctl_message.restype = ctypes.c_char_p
    lib.ctl_free.argtypes = [ctypes.c_void_p]
    return lib


def frame_spec(fc: FrameCodec | None) -> tuple[_Frame, str | None]:
    """The C description of a compiled frame, and why it cannot be described (None: it can)."""
    spec = _Frame()
    if fc is None:
        return spec, None
    if len(fc.signals) > MAX_SIGNALS:
        return spec, f"{fc.name} has more than {MAX_SIGNALS} signals"
    spec.frame_id, spec.length, spec.n, spec.has_header = fc.frame_id, fc.length, len(fc.signals), \
        int(fc.has_header)
    for i, s in enumerate(fc.signals):
        if s.kind == "integer" or s.length > 52:  # cantools' integer conversion: Python ints
            return spec, f"{fc.name}.{s.name} ({s.kind}, {s.length} bits) is not compiled"
        spec.sig[i] = _Signal(s.start, s.length, int(s.signed), int(s.kind == "identity"), s.scale,
                              s.offset, s.minimum, s.maximum)
    return spec, None


def why_python(link, controller, mode: str) -> str | None:
    """Why the cycle of ``link`` (a :class:`DbcPlantLink`, opened) with ``controller`` needs the
    Python path; None: the kernel serves it."""
    cfg = link.config
    reasons = [
        (mode == "python", "timing.controller_cycle = \"python\""),
        (type(bus_of(link.transport)) is not UnixDatagramBus,
         f"bus {type(bus_of(link.transport)).__name__} has no compiled raw path (the unix bus has)"),
        (type(controller) not in (CartesianController, FrictionController),
         f"controller {type(controller).__name__} has no C law (controller/ laws only)"),
        (bool(link.echoed), f"measured command {', '.join(link.echoed)} (an echo) is not compiled"),
        (bool(link.safety.limits), "a [safety] table is checked in Python"),
        (cfg.faults is not None and "controller" in cfg.faults.sides, "[faults] on the controller"),
    ]
    why = next((w for bad, w in reasons if bad), None)
    if why is not None:
        return why
    family = "robot" if isinstance(controller, CartesianController) else "drive"
    meas, cmds, sigs = WIRING[family]
    missing = [n for n in (*controller.measurement_names, *controller.command_names,
                           *controller.signals()) if n not in (*meas, *cmds.values(), *sigs.values())]
    if missing:
        return f"controller names {', '.join(missing)} not in the C law's"
    return None


def bus_of(transport):
    """The python-can bus under a :class:`bridge.can.transport.Transport` (or the bus itself)."""
    return getattr(transport, "bus", transport)


class CycleKernel:
    """The compiled cycle of one run (module text): set up from the link and the controller
    (its law's parameters from ``scenario``, as :func:`fmu_src.controller_params` maps them)."""

    def __init__(self, link, controller, scenario) -> None:
        self.lib = load_library()
        self.cyc = c = Cyc()
        self.ref = ctypes.byref(c)
        codec, pdu = link.codec, link.codec.fast[link.pdu_id]
        self.head, self.pdu_id = pdu, link.pdu_id
        self.pdu_ids = {pdu.frame_id, *((pdu.extension.frame_id,) if pdu.extension else ())}
        self.cmd_fc = codec._fast_by_name[cc.COMMAND]
        specs = [frame_spec(pdu.extension), frame_spec(pdu), frame_spec(self.cmd_fc)]
        why = next((w for _, w in specs if w), None)
        if why is not None:
            raise NotCompiled(why)
        c.ext, c.head, c.cmd = (s for s, _ in specs)
        c.realtime, c.cmd_fd, c.cmd_brs, c.period = int(link.realtime), int(codec.fd), int(codec.fd), \
            link.period_s
        decoded = [s.name for s in (pdu.extension.signals if pdu.extension else ())] + \
            [s.name for s in pdu.signals]
        family = "robot" if "lambda" in controller.measurement_names else "drive"
        meas_in, cmd_out, sig_out = WIRING[family]
        by_name = SMC_CONTROLLER.by_name()
        outputs = [o for o, n in cmd_out.items() if n in controller.command_names]
        outputs += [o for o, n in sig_out.items() if n in controller.signals()]
        out_of = {cmd_out.get(o, sig_out.get(o)): i for i, o in enumerate(outputs)}
        inputs = [(meas_in[n], decoded.index(n)) for n in controller.measurement_names]
        c.n_in, c.n_out, c.n_cmd = len(inputs), len(outputs), len(controller.command_names)
        for i, (fmu_in, src) in enumerate(inputs):
            c.in_vr[i], c.in_src[i] = by_name[fmu_in].vr, src
        for i, o in enumerate(outputs):
            c.out_vr[i] = by_name[o].vr
        for i, s in enumerate(self.cmd_fc.signals):
            c.cmd_src[i] = out_of.get(s.name, -1)
        #: controller.csv's columns after k, t (the Python path's: log_row) and their sources
        self.meas_names = tuple(n for n in link.meas_names)
        self.cmd_names, self.sig_names = tuple(controller.command_names), tuple(controller.signals())
        self.meas_index = [decoded.index(n) for n in self.meas_names]
        sources = self.meas_index + [OUT0 + out_of[n] for n in (*self.cmd_names, *self.sig_names)]
        c.n_row = len(sources)
        for i, src in enumerate(sources):
            c.row_src[i] = src
        self.columns = ("k", "t", *(f"{n}_meas" for n in self.meas_names),
                        *(f"{n}_cmd" for n in self.cmd_names), *self.sig_names)
        self._open_law(controller_params(scenario, None))
        c.last_k, c.e2e_last = -1, -1
        c.crc_now[:] = c.crc_before[:] = [-1] * 256  # E2EReceiver's "none accepted yet"
        #: The row of the last served cycle (a view of Cyc.row: no copy per cycle).
        self.row = np.ctypeslib.as_array(c.row)[:2 + c.n_row]
        self.tx = memoryview(c.tx).cast("B")
        self.rx = memoryview(c.rx).cast("B")
        #: The unix bus node: the kernel reads a dup of its socket, sends through it.
        self.bus: UnixDatagramBus = bus_of(link.transport)
        self.sock = socket.socket(fileno=socket.dup(self.bus.fileno()))
        self.sock.setblocking(False)
        self.receive, self.wait = self.lib.cycReceive, self.lib.cycWait
        self.fd = self.sock.fileno()
        self.serve = self.lib.cycServe

    def _open_law(self, params: dict[str, float]) -> None:
        by_name = SMC_CONTROLLER.by_name()
        vr = (ctypes.c_uint * len(params))(*(by_name[n].vr for n in params))
        values = (ctypes.c_double * len(params))(*params.values())
        status = ctypes.c_int(0)
        law = self.lib.ctl_create(vr, len(params), values, ctypes.byref(status))
        if not law:
            raise MemoryError("cycle kernel: the law's instance")
        self.cyc.law = law
        if status.value > 1:
            message = self.law_message()
            self.close()
            raise NotCompiled(f"the C law refused the scenario's parameters: {message}")

    def law_message(self) -> str:
        return (self.lib.ctl_message(self.cyc.law) or b"").decode(errors="replace")

    # -- state shared with the Python path -------------------------------------------------
    def holds_pdu(self, size: int) -> bool:
        """Whether the datagram of ``size`` bytes in ``rx`` has a frame of the measurement PDU
        (else the Python path touches none of the PDU's state: only the sequence is copied --
        the wire node's echo of this node's own command, a status frame)."""
        return any(_CAN_ID.unpack_from(self.rx, i)[0] in self.pdu_ids
                   for i in range(0, size - size % DATAGRAM.size, DATAGRAM.size))

    def to_python(self, link, pdu: bool = True) -> None:
        """The kernel's share of the state into the Python path (before it takes a datagram;
        ``pdu`` False: one without a PDU frame, :meth:`holds_pdu`)."""
        c = self.cyc
        if c.origin_known:
            self.bus.resume_sequence(c.origin, c.seq_last)
        if not pdu:
            return
        receiver, head = link.codec.receiver, self.head
        link._k = c.last_k
        if c.e2e_last >= 0:
            receiver.last[self.pdu_id] = c.e2e_last
            receiver._crc_now[self.pdu_id] = list(c.crc_now)
            receiver._crc_before[self.pdu_id] = list(c.crc_before)
        if head.extension is not None:
            head.received_extension[:] = bytes(c.ext_data[:head.extension.length])
            head.extension_fresh = bool(c.ext_fresh)

    def from_python(self, link, size: int = 0, pdu: bool = True) -> None:
        """The Python path's state back into the kernel (after it took a datagram of ``size``
        bytes in ``rx``: a measurement in it names the plant's node)."""
        c = self.cyc
        if pdu:
            self._pdu_from_python(link, size)
        if c.origin_known:
            seq = self.bus.last_sequence(c.origin)
            c.origin_known, c.seq_last = int(seq is not None), seq or 0

    def _pdu_from_python(self, link, size: int) -> None:
        c, receiver, head = self.cyc, link.codec.receiver, self.head
        c.last_k = link._k
        last = receiver.last.get(self.pdu_id)
        c.e2e_last = -1 if last is None else last
        if last is not None:
            c.crc_now[:] = receiver._crc_now[self.pdu_id]
            c.crc_before[:] = receiver._crc_before[self.pdu_id]
        if head.extension is not None:
            c.ext_data[:head.extension.length] = head.received_extension
            c.ext_fresh = int(head.extension_fresh)
        if size and link._k >= 0 and not c.origin_known:
            c.origin = _ORIGIN.unpack_from(self.rx, size - DATAGRAM.size + _ORIGIN_AT)[0]
            c.origin_known = 1

    def send(self) -> None:
        """The command datagram in ``tx`` to the bus's peers."""
        try:
            self.bus.send_frame_datagram(self.tx)
        except (OSError, can.CanError) as exc:
            raise TransportIOError(f"compiled cycle: send failed: {exc}") from exc

    def set_inputs(self, meas) -> None:
        """A measurement the Python path decoded, as the kernel's decoded values."""
        values = self.cyc.values
        for name, i in zip(self.meas_names, self.meas_index):
            values[i] = meas[name]

    def take_clamps(self, clamps) -> None:
        """The command clamps counted in C into ``clamps`` (the codec's Counter), once."""
        for i, s in enumerate(self.cmd_fc.signals):
            if self.cyc.clamps[i]:
                clamps[f"{self.cmd_fc.name}.{s.name}"] += self.cyc.clamps[i]
                self.cyc.clamps[i] = 0

    def close(self) -> None:
        if self.cyc.law:
            self.lib.ctl_free(self.cyc.law)
            self.cyc.law = None
        sock = getattr(self, "sock", None)
        if sock is not None:
            sock.close()


class NotCompiled(Exception):
    """The kernel cannot serve this run; the message says why (the Python path serves it)."""


class KernelCycle:
    """The cycle :meth:`DbcPlantLink.wait_cycle` returns on the compiled path (reused): ``k``,
    ``t_s``, and ``served`` (True: law, command and row are done in the kernel already)."""

    __slots__ = ("k", "t_s", "meas", "served", "received_ns")

    def __init__(self) -> None:
        self.k, self.t_s, self.meas, self.served, self.received_ns = 0, 0.0, None, False, 0
