"""The CAN codec: the DBC loaded once, clamp-then-strict-encode, E2E on every frame.

Callers deal in physical values by signal name (``q1`` [m], ``u1`` [N], ...); nothing outside
this module packs bytes. cantools never saturates, so every value is first clamped to the
signal's ``[min, max]`` of the DBC; each clamp is counted in :attr:`Codec.clamps` (reported in
``metrics.json``), never silent.

Resolutions and ranges are the DBC's (``hil_configs/smc_hil.dbc``; the tables of
docs/protocol.md are checked against it by a test): q1 1e-9 m over +-8.5 m (34 bit), q1_dot
4e-9 m/s over +-2.1 m/s (30 bit), lambda 2e-7 N over +-100 N (30 bit), u1/u2 1e-4 N over +-50 N
(20 bit). The raw bits reach a little beyond each range (34 bits of 1e-9 m span +-8.59 m), so a
receiver checks every decoded value against its ``[min, max]`` too: a frame with a value outside
it (or not finite) is rejected and counted as ``out_of_range``, never applied.
:meth:`Codec.quantize_measurement` and :meth:`Codec.quantize_command` are the exact
encode/decode round trip, for ``simulate`` to reproduce a lockstep HIL run sample by sample.

Every message is compiled once at start-up (:mod:`bridge.can.frame_codec`: shifts, masks, a reused
buffer and Message per frame ID, the E2E CRC in C); cantools stays the reference
(:meth:`Codec.reference_encode`, :meth:`Codec.reference_decode`), and a test proves both give
the same bytes, values and clamp counts. The realtime loops use :meth:`Codec.encode_into` and
:meth:`Codec.decode_into` (no new Message, no new dict per frame).

>>> codec = default_codec()
>>> msg = codec.encode("HIL_CMD", {"u1": 2.5, "u2": 99.0}, counter=7)
>>> codec.decode(msg)
('HIL_CMD', {'u1': 2.5, 'u2': 50.0})
>>> codec.clamps["HIL_CMD.u2"]
1
"""

from __future__ import annotations

import functools
import math
from collections import Counter
from collections.abc import Iterable, Mapping
from pathlib import Path

import can
import cantools

from bridge.can import wire_time
from bridge.can.e2e import COUNTER_BYTE, E2EReceiver, E2ESender, profile5_crc
from bridge.can.frame_codec import FrameCodec, compile_message
from smc_hil import CONFIG_DIR
from smc_hil.errors import ConfigError

DEFAULT_DBC = CONFIG_DIR / "smc_hil.dbc"
PLANT, CONTROLLER = "PLANT", "CONTROLLER"
COMMAND = "HIL_CMD"
PLANT_STATUS, CTRL_STATUS = "HIL_PLANT_STATUS", "HIL_CTRL_STATUS"
#: Signals of the E2E header, written by :mod:`bridge.can.e2e`, not by callers.
HEADER = ("crc", "counter")
#: Signals of a measurement PDU naming the command that acted over [t_k-1, t_k) by identity.
ECHO_CODE, ECHO_COUNTER = "echo_code", "echo_counter"
STATUS_FRAMES = (PLANT_STATUS, CTRL_STATUS)
#: DBC message attributes of the protocol: which bus a frame belongs to ("any", "classic",
#: "fd"), and the frame without header a head frame's E2E CRC covers after its own bytes.
LAYOUT_ATTR, EXTENSION_ATTR, CYCLE_ATTR = "HilLayout", "E2EPduExtension", "GenMsgCycleTime"


class Codec:
    """Encoder/decoder of the smc-hil bus protocol.

    Parameters
    ----------
    dbc_path : path of the DBC (default ``hil_configs/smc_hil.dbc``)
    fd : the CAN FD layout (frames with ``HilLayout`` "fd" or "any", bit-rate switch on);
        otherwise the classic one ("classic" or "any")
    """

    def __init__(self, dbc_path: str | Path = DEFAULT_DBC, fd: bool = False) -> None:
        try:
            self.db = cantools.database.load_file(str(dbc_path))
        except (OSError, cantools.database.UnsupportedDatabaseFormatError) as exc:
            raise ConfigError(str(dbc_path), "(file)", f"cannot load DBC: {exc}") from None
        self.dbc_path, self.fd = Path(dbc_path), fd
        self.reset()
        self._by_id = {m.frame_id: m for m in self.db.messages}
        fast = {m.frame_id: compile_message(m, fd, self.dbc_path.name)
                for m in self.db.messages}
        #: The compiled codecs by frame ID and by name (messages cantools keeps are absent).
        self.fast: dict[int, FrameCodec] = {i: f for i, f in fast.items() if f is not None}
        self._fast_by_name = {f.name: f for f in self.fast.values()}
        self.layout = "fd" if fd else "classic"
        #: Head frame of the PDU by the frame ID of its extension.
        self._extension_of: dict[int, FrameCodec] = {}
        for m in self.db.messages:
            if self._attribute(m, EXTENSION_ATTR):
                self._link_extension(m)

    def reset(self) -> None:
        """Forget counts, running counters and E2E state (as a new codec, DBC kept)."""
        self.clamps: Counter[str] = Counter()
        self.quantize_clamps = 0
        self.receiver = E2EReceiver()
        self.unknown_frames = 0
        #: Head frames that came without their extension since the last head (a frame lost).
        self.incomplete_pdus = 0
        #: Frames with a value outside its DBC range (or not finite), and the last such signal.
        self.out_of_range = 0
        self.last_out_of_range: str | None = None
        self._senders = {m.frame_id: E2ESender(m.frame_id) for m in self.db.messages}

    def _attribute(self, message, name: str):
        attr = message.dbc.attributes.get(name) if message.dbc else None
        if attr is None:
            definition = self.db.dbc.attribute_definitions.get(name)
            return definition.default_value if definition else None
        if attr.definition.type_name == "ENUM" and isinstance(attr.value, int):
            return attr.definition.choices[attr.value]
        return attr.value

    def _link_extension(self, message) -> None:
        ext_id = int(self._attribute(message, EXTENSION_ATTR))
        head, ext = self.fast.get(message.frame_id), self.fast.get(ext_id)
        if head is None or ext is None or ext.has_header or not head.has_header:
            raise ConfigError(self.dbc_path.name, f"{message.name}.{EXTENSION_ATTR}",
                              f"{ext_id} is not a compiled frame without E2E header",
                              "the ID of a frame without crc/counter")
        head.extend(ext)
        self._extension_of[ext_id] = head

    def layout_of(self, frame_name: str) -> str:
        """"any", "classic" or "fd": the bus layout a frame belongs to (DBC ``HilLayout``)."""
        return str(self._attribute(self.frame(frame_name), LAYOUT_ATTR) or "any")

    def cycle_frames(self) -> tuple[str, ...]:
        """Frames sent once per cycle on this codec's layout, in send order: the plant's
        (a PDU's extension before its head), then the controller's."""
        frames = [m for m in self.db.messages if self._attribute(m, CYCLE_ATTR)
                  and self.layout_of(m.name) in ("any", self.layout)]
        order = {PLANT: 0, CONTROLLER: 1}
        frames.sort(key=lambda m: (min(order.get(s, 2) for s in m.senders), m.frame_id))
        return tuple(m.name for m in frames)

    @property
    def measurement_pdu(self) -> str:
        """The head frame of the plant's per-cycle measurement PDU on this layout."""
        return next(n for n in self.cycle_frames()
                    if PLANT in self.frame(n).senders and self._fast_by_name[n].has_header)

    def pdu_frames(self, head: str) -> tuple[str, ...]:
        """The frames of the PDU of ``head`` in send order (extension first)."""
        ext = self._fast_by_name[head].extension
        return (ext.name, head) if ext is not None else (head,)

    def _pdu_signals(self, frame_name: str) -> set[str]:
        return {s.name for n in self.pdu_frames(frame_name) for s in self.frame(n).signals}

    # -- lookup ----------------------------------------------------------------------------
    def frame(self, name: str) -> cantools.database.Message:
        """The DBC message called ``name``."""
        return self.db.get_message_by_name(name)

    def data_frames(self, sender: str, names: Iterable[str]) -> tuple[str, ...]:
        """Head frames of the per-cycle PDUs ``sender`` sends on this layout that carry at least
        one of ``names`` (a PDU: the head and its extension; the plant's echo carries the
        command names by identity).

        Raises ConfigError if a name is carried by no frame of that sender.
        """
        names = set(names)
        frames, carried = [], set()
        for name in self.cycle_frames():
            if sender not in self.frame(name).senders or name in self._extension_names():
                continue
            signals = self._pdu_signals(name)
            if ECHO_CODE in signals:
                signals |= set(self.payload_names(COMMAND))
            if names & signals:
                frames.append(name)
                carried |= signals
        missing = names - carried
        if missing:
            raise ConfigError(self.dbc_path.name, sender, f"no frame carries {sorted(missing)}",
                              "signals of the DBC")
        return tuple(frames)

    def _extension_names(self) -> set[str]:
        return {self.fast[i].name for i in self._extension_of}

    def payload_names(self, frame_name: str) -> tuple[str, ...]:
        """Signal names of a frame's PDU (with its extension) without the E2E header."""
        return tuple(s.name for n in self.pdu_frames(frame_name)
                     for s in self.frame(n).signals if s.name not in HEADER)

    def echo_name(self, code: int) -> str:
        """Name of an ``echo_code`` value (COMMAND, INITIAL, SAFE_ZERO, SAFE_HOLD)."""
        head = self.frame(self.measurement_pdu)
        return str(head.get_signal_by_name(ECHO_CODE).choices[int(code)])

    def echo_code(self, name: str) -> int:
        """Value of the ``echo_code`` choice ``name``."""
        choices = self.frame(self.measurement_pdu).get_signal_by_name(ECHO_CODE).choices
        return next(int(c) for c, text in choices.items() if str(text) == name)

    def state_code(self, frame_name: str, state: str) -> int:
        """Numeric value of a ``state`` choice of a status frame (VAL_ table of the DBC)."""
        choices = self.frame(frame_name).get_signal_by_name("state").choices
        return next(int(code) for code, text in choices.items() if str(text) == state)

    def state_name(self, frame_name: str, code: int) -> str:
        """Name of a ``state`` value of a status frame."""
        return str(self.frame(frame_name).get_signal_by_name("state").choices[int(code)])

    # -- encode ----------------------------------------------------------------------------
    def clamp(self, frame_name: str, values: Mapping[str, float], count: bool = True) -> dict:
        """Clamp each payload signal to its DBC range; missing signals are 0 (counted clamps)."""
        out = {}
        for sig in self.frame(frame_name).signals:
            if sig.name in HEADER:
                continue
            value = float(values.get(sig.name, 0.0))
            lo, hi = sig.minimum, sig.maximum
            clamped = min(max(value, lo), hi) if math.isfinite(value) else 0.0
            if count and clamped != value:
                self.clamps[f"{frame_name}.{sig.name}"] += 1
            out[sig.name] = int(clamped) if sig.scale == 1 and sig.offset == 0 else clamped
        return out

    def encode(self, frame_name: str, values: Mapping[str, float],
               counter: int | None = None) -> can.Message:
        """Clamp, strictly encode and E2E-protect one frame; ``counter`` None = running counter.

        A new Message each call (callers may keep it); the loops use :meth:`encode_into`,
        whose reused Message this also refreshes.
        """
        fc = self._fast_by_name.get(frame_name)
        if fc is None:
            return self.reference_encode(frame_name, values, counter)
        msg = self.encode_into(frame_name, values, counter)
        return can.Message(arbitration_id=msg.arbitration_id, data=bytearray(msg.data),
                           is_extended_id=False, is_fd=self.fd, bitrate_switch=self.fd)

    def encode_into(self, frame_name: str, values: Mapping[str, float],
                    counter: int | None = None) -> can.Message:
        """As :meth:`encode`, into the one Message kept for this frame ID (no allocation of a
        Message or buffer): send it before encoding this frame again."""
        fc = self._fast_by_name[frame_name]
        if fc.has_header:
            counter = self._senders[fc.frame_id].counter(counter)
        return fc.encode_into(values, counter if fc.has_header else None, self.clamps)

    def encode_pdu(self, head: str, values: Mapping[str, float],
                   counter: int | None = None) -> tuple[can.Message, ...]:
        """The frames of the PDU of ``head`` (:meth:`encode_into`, reused), in send order."""
        msg = self.encode_into(head, values, counter)
        ext = self._fast_by_name[head].extension
        return (ext.message, msg) if ext is not None else (msg,)

    def reference_encode(self, frame_name: str, values: Mapping[str, float],
                         counter: int | None = None) -> can.Message:
        """:meth:`encode` through cantools (the reference the fast path is tested against);
        a head's CRC covers its extension's bytes, encoded here from the same ``values``."""
        fc = self._fast_by_name.get(frame_name)
        if fc is not None and fc.extension is not None:
            return self.reference_encode_pdu(frame_name, values, counter)[-1]
        msg = self.frame(frame_name)
        data = self._cantools_encode(frame_name, values, count=True)
        if "counter" in {s.name for s in msg.signals}:
            data = self._senders[msg.frame_id].protect(data, counter)
        return self._message(msg.frame_id, data)

    def reference_encode_pdu(self, head: str, values: Mapping[str, float],
                             counter: int | None = None) -> tuple[can.Message, ...]:
        """:meth:`encode_pdu` through cantools (each frame encoded once)."""
        frames = self.pdu_frames(head)
        if len(frames) == 1:
            return (self.reference_encode(head, values, counter),)
        ext = self._cantools_encode(frames[0], values, count=True)
        data = self._cantools_encode(head, values, count=True)
        msg = self.frame(head)
        data = self._senders[msg.frame_id].protect(data + ext, counter)[:msg.length]
        return self._message(self.frame(frames[0]).frame_id, ext), self._message(msg.frame_id, data)

    def _message(self, frame_id: int, data: bytes) -> can.Message:
        return can.Message(arbitration_id=frame_id, data=bytearray(data), is_extended_id=False,
                           is_fd=self.fd, bitrate_switch=self.fd)

    def _cantools_encode(self, frame_name: str, values: Mapping[str, float],
                         count: bool) -> bytes:
        msg = self.frame(frame_name)
        header = {h: 0 for h in HEADER if h in {s.name for s in msg.signals}}
        return msg.encode({**header, **self.clamp(frame_name, values, count)}, strict=True)

    # -- decode ----------------------------------------------------------------------------
    def decode(self, message: can.Message, expected: int | None = None,
               newest: int | None = None, replace: bool = False) -> tuple[str, dict] | None:
        """Check E2E and the DBC ranges, and decode; None for an unknown, corrupted,
        repeated, masquerading, stale, out-of-sequence, incomplete or out-of-range frame
        (counted: :meth:`rejected`). ``expected``, ``newest`` and ``replace`` as in
        :meth:`bridge.can.e2e.E2EReceiver.check`."""
        values: dict = {}
        name = self.decode_into(message, values, expected, newest, replace)
        return None if name is None else (name, values)

    def decode_into(self, message: can.Message, out: dict, expected: int | None = None,
                    newest: int | None = None, replace: bool = False) -> str | None:
        """As :meth:`decode`, writing the payload values into ``out``; returns the frame name
        (None: rejected and counted, ``out`` untouched)."""
        if message.is_error_frame or message.is_remote_frame:
            return self._decode_slow(message, out, expected, newest, replace)
        return self.decode_raw_into(message.arbitration_id, message.data, out, expected, newest,
                                    replace)

    def decode_raw_into(self, frame_id: int, data, out: dict, expected: int | None = None,
                        newest: int | None = None, replace: bool = False) -> str | None:
        """:meth:`decode_into` of a data frame given as identifier and bytes (the raw-frame
        path, :mod:`bridge.can.raw_frames`): the same checks, counts and values; a Message is
        built only for a frame the compiled codec does not know (cantools decodes it)."""
        fid = frame_id
        fc = self.fast.get(fid)
        if fc is None:
            return self._decode_slow(self._message(fid, bytes(data)), out, expected, newest,
                                     replace)
        if len(data) != fc.length:
            self.receiver.rejected["corrupted"] += 1
            return None
        if fid in self._extension_of:
            self._keep_extension(fid, data)
            return None
        if fc.extension is not None and not fc.extension_fresh:
            self.incomplete_pdus += 1
            return None
        if fc.has_header:
            ok = fc.crc_ok(data)
            if ok and self._refused(fc.out_of_range(data)) or not self.receiver.judge(
                    fid, data[COUNTER_BYTE] if ok else -1, ok, expected, newest,
                    data[0] | (data[1] << 8), replace):
                fc.extension_fresh = False
                return None
        elif self._refused(fc.out_of_range(data)):
            return None
        fc.take_checked(out)  # out_of_range(data) above decoded every value
        fc.extension_fresh = False
        return fc.name

    def _refused(self, signal: str | None) -> bool:
        """Count a frame whose ``signal`` decodes outside its DBC range (None: none does):
        never acted on, and its counter is not consumed (the genuine PDU may still come)."""
        if signal is None:
            return False
        self.out_of_range += 1
        self.last_out_of_range = signal
        return True

    def _keep_extension(self, ext_id: int, data) -> None:
        """An extension frame: its bytes wait for the head frame that covers them."""
        head = self._extension_of[ext_id]
        head.received_extension[:] = data
        head.extension_fresh = True

    def _decode_slow(self, message, out, expected, newest, replace) -> str | None:
        decoded = self.reference_decode(message, expected, newest, replace)
        if decoded is None:
            return None
        out.update(decoded[1])
        return decoded[0]

    def reference_decode(self, message: can.Message, expected: int | None = None,
                         newest: int | None = None,
                         replace: bool = False) -> tuple[str, dict] | None:
        """:meth:`decode` through cantools and :meth:`bridge.can.e2e.E2EReceiver.check`."""
        msg = self._by_id.get(message.arbitration_id)
        if msg is None or message.is_error_frame or message.is_remote_frame:
            self.unknown_frames += 1
            return None
        if len(message.data) != msg.length:
            self.receiver.rejected["corrupted"] += 1
            return None
        if msg.frame_id in self._extension_of:
            self._keep_extension(msg.frame_id, message.data)
            return None
        fc = self._fast_by_name.get(msg.name)
        ext = fc.extension if fc is not None else None
        payload, values = bytes(message.data), {}
        if ext is not None:
            fresh, fc.extension_fresh = fc.extension_fresh, False
            if not fresh:
                self.incomplete_pdus += 1
                return None
            payload += bytes(fc.received_extension)
            values = self.frame(ext.name).decode(bytes(fc.received_extension),
                                                 decode_choices=False)
        values.update(msg.decode(bytes(message.data), decode_choices=False))
        checked = "counter" in {s.name for s in msg.signals}
        crc_ok = checked and profile5_crc(payload, msg.frame_id) == payload[0] | payload[1] << 8
        if (crc_ok or not checked) and self._refused(self._reference_out_of_range(msg, values)):
            return None
        if checked and not self.receiver.check(msg.frame_id, payload, expected, newest, replace):
            return None
        return msg.name, {k: v for k, v in values.items() if k not in HEADER}

    def _reference_out_of_range(self, msg, values: dict) -> str | None:
        """The first signal of ``values`` outside its DBC range or not finite (cantools)."""
        for name in self.pdu_frames(msg.name) if msg.name in self._fast_by_name else (msg.name,):
            for sig in self.frame(name).signals:
                value = values[sig.name]
                if not (math.isfinite(value) and sig.minimum <= value <= sig.maximum):
                    return f"{name}.{sig.name}"
        return None

    def counter_of(self, message: can.Message) -> int:
        """The alive counter of a (not yet checked) frame."""
        return message.data[COUNTER_BYTE] if len(message.data) > COUNTER_BYTE else -1

    def rejected(self) -> dict[str, int]:
        """Rejected frames by reason (``unknown`` = not in the DBC; ``incomplete`` = a PDU's
        head without its extension; ``out_of_range`` = a value outside its DBC range)."""
        return {**self.receiver.rejected, "unknown": self.unknown_frames,
                "incomplete": self.incomplete_pdus, "out_of_range": self.out_of_range}

    # -- quantization hooks ----------------------------------------------------------------
    def quantize(self, frame_name: str, values: Mapping[str, float]) -> dict:
        """The value a receiver decodes for ``values`` (clamp, encode, decode); a clamp here
        is counted in :attr:`quantize_clamps`, apart from the bus's :attr:`clamps`."""
        fc = self._fast_by_name.get(frame_name)
        if fc is None:
            return self.reference_quantize(frame_name, values)
        for name in self.pdu_frames(frame_name):
            self._count_quantize_clamps(name, values)
        return fc.quantize(values)

    def reference_quantize(self, frame_name: str, values: Mapping[str, float]) -> dict:
        """:meth:`quantize` through cantools (the PDU: head and extension)."""
        out: dict = {}
        for name in (self.pdu_frames(frame_name) if frame_name in self._fast_by_name
                     else (frame_name,)):
            self._count_quantize_clamps(name, values)
            raw = self._cantools_encode(name, values, count=False)
            out.update(self.frame(name).decode(raw, decode_choices=False))
        return {k: v for k, v in out.items() if k not in HEADER}

    def _count_quantize_clamps(self, frame_name: str, values: Mapping[str, float]) -> dict:
        clamped = self.clamp(frame_name, values, count=False)
        self.quantize_clamps += sum(clamped[k] != values[k] for k in values if k in clamped)
        return clamped

    def _quantize_named(self, sender: str, values: Mapping[str, float]) -> dict[str, float]:
        out: dict[str, float] = {}
        for frame_name in self.data_frames(sender, values):
            decoded = self.quantize(frame_name, values)
            out.update({k: float(v) for k, v in decoded.items() if k in values})
        return out

    def quantize_measurement(self, meas: Mapping[str, float]) -> dict[str, float]:
        """Measurement as the controller receives it over the bus (names as in ``meas``); a
        measured command (u2 of the adaptive law) comes by identity, so as it was commanded
        (through the command frame)."""
        out = self._quantize_named(PLANT, meas)
        echoed = {k: v for k, v in meas.items() if k not in out}
        if echoed:
            out.update(self.quantize_command(echoed))
        return {k: out[k] for k in meas}

    def quantize_command(self, cmd: Mapping[str, float]) -> dict[str, float]:
        """Command as the plant receives it over the bus (names as in ``cmd``)."""
        return self._quantize_named(CONTROLLER, cmd)


@functools.lru_cache(maxsize=4)
def default_codec(dbc_path: str = str(DEFAULT_DBC)) -> Codec:
    """A shared codec (the DBC parsed once per process) for quantization hooks and tests."""
    return Codec(dbc_path)


def quantize_measurement(meas: Mapping[str, float]) -> dict[str, float]:
    """Module-level hook for ``simulate``: the default DBC's measurement round trip."""
    return default_codec().quantize_measurement(meas)


def quantize_command(cmd: Mapping[str, float]) -> dict[str, float]:
    """Module-level hook for ``simulate``: the default DBC's command round trip."""
    return default_codec().quantize_command(cmd)


# -- bus physics (bridge/can/wire_time.py) --------------------------------------------------------
def frame_bits(length: int, stuffed: bool = True) -> int:
    """Bits on the wire of a classic CAN frame (:func:`bridge.can.wire_time.classic_frame_bits`)."""
    return wire_time.classic_frame_bits(length, stuffed)


def cycle_time_s(codec: Codec, frames: Iterable[str], bitrate: float, data_bitrate: float = 0.0,
                 stuffed: bool = True) -> float:
    """Time [s] ``frames`` hold the bus once: classic frames at ``bitrate`` [bit/s]; on an FD
    codec, FD frames with bit-rate switch to ``data_bitrate`` [bit/s]."""
    return sum(wire_time.frame_time_s(codec.frame(name).length, bitrate, codec.fd, data_bitrate,
                                      stuffed) for name in frames)


def cycle_load(codec: Codec, frames: Iterable[str], rate_hz: float, bitrate: float,
               stuffed: bool = True, data_bitrate: float = 0.0) -> float:
    """Bus load (fraction of the period 1/``rate_hz``) of sending ``frames`` once per cycle."""
    return cycle_time_s(codec, frames, bitrate, data_bitrate, stuffed) * rate_hz
