"""The CAN codec: the DBC loaded once, clamp-then-strict-encode, E2E on every frame.

Callers deal in physical values by signal name (``q1`` [m], ``u1`` [N], ...); nothing outside
this module packs bytes. cantools never saturates, so every value is first clamped to the
signal's ``[min, max]`` of the DBC; each clamp is counted in :attr:`Codec.clamps` (reported in
``metrics.json``), never silent.

Resolutions and ranges (``hil_configs/smc_hil.dbc``): q1 1e-9 m over +-100 m, q1_dot 1e-9 m/s
over +-100 m/s (40 bit each), lambda 1e-8 N over +-1000 N (40 bit), u1/u2 1e-4 N over +-50 N
(20 bit). :meth:`Codec.quantize_measurement` and :meth:`Codec.quantize_command` are the exact
encode/decode round trip, for ``simulate`` to reproduce a lockstep HIL run sample by sample.

Every message is compiled once at start-up (:mod:`bridge.frame_codec`: shifts, masks, a reused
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
from pathlib import Path
from typing import Iterable, Mapping

import can
import cantools

from bridge.e2e import COUNTER_BYTE, E2EReceiver, E2ESender
from bridge.frame_codec import FrameCodec, compile_message
from smc_hil import CONFIG_DIR
from smc_hil.errors import ConfigError

DEFAULT_DBC = CONFIG_DIR / "smc_hil.dbc"
PLANT, CONTROLLER = "PLANT", "CONTROLLER"
SYNC, COMMAND = "HIL_SYNC", "HIL_CMD"
PLANT_STATUS, CTRL_STATUS = "HIL_PLANT_STATUS", "HIL_CTRL_STATUS"
#: Signals of the E2E header, written by :mod:`bridge.e2e`, not by callers.
HEADER = ("crc", "counter")
STATUS_FRAMES = (PLANT_STATUS, CTRL_STATUS)


class Codec:
    """Encoder/decoder of the smc-hil bus protocol.

    Parameters
    ----------
    dbc_path : path of the DBC (default ``hil_configs/smc_hil.dbc``)
    fd : send CAN FD frames (same layout, bit-rate switch on)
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

    def reset(self) -> None:
        """Forget counts, running counters and E2E state (as a new codec, DBC kept)."""
        self.clamps: Counter[str] = Counter()
        self.quantize_clamps = 0
        self.receiver = E2EReceiver()
        self.unknown_frames = 0
        self._senders = {m.frame_id: E2ESender(m.frame_id) for m in self.db.messages}

    # -- lookup ----------------------------------------------------------------------------
    def frame(self, name: str) -> cantools.database.Message:
        """The DBC message called ``name``."""
        return self.db.get_message_by_name(name)

    def data_frames(self, sender: str, names: Iterable[str]) -> tuple[str, ...]:
        """Per-cycle frames sent by ``sender`` that carry at least one of ``names``.

        Raises ConfigError if a name is carried by no frame of that sender.
        """
        names = set(names)
        frames = [m for m in self.db.messages if sender in m.senders
                  and m.name not in STATUS_FRAMES and m.name != SYNC
                  and names & {s.name for s in m.signals}]
        missing = names - {s.name for m in frames for s in m.signals}
        if missing:
            raise ConfigError(self.dbc_path.name, sender, f"no frame carries {sorted(missing)}",
                              "signals of the DBC")
        return tuple(m.name for m in frames)

    def payload_names(self, frame_name: str) -> tuple[str, ...]:
        """Signal names of a frame without the E2E header."""
        return tuple(s.name for s in self.frame(frame_name).signals if s.name not in HEADER)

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

    def reference_encode(self, frame_name: str, values: Mapping[str, float],
                         counter: int | None = None) -> can.Message:
        """:meth:`encode` through cantools (the reference the fast path is tested against)."""
        msg = self.frame(frame_name)
        data = msg.encode({"crc": 0, "counter": 0, **self.clamp(frame_name, values)}, strict=True)
        data = self._senders[msg.frame_id].protect(data, counter)
        return can.Message(arbitration_id=msg.frame_id, data=data, is_extended_id=False,
                           is_fd=self.fd, bitrate_switch=self.fd)

    # -- decode ----------------------------------------------------------------------------
    def decode(self, message: can.Message, expected: int | None = None,
               newest: int | None = None) -> tuple[str, dict] | None:
        """Check E2E and decode; None for an unknown, corrupted, repeated, stale or out-of-
        sequence frame (counted in :attr:`receiver` / :attr:`unknown_frames`). ``expected``
        and ``newest`` as in :meth:`bridge.e2e.E2EReceiver.check`."""
        values: dict = {}
        name = self.decode_into(message, values, expected, newest)
        return None if name is None else (name, values)

    def decode_into(self, message: can.Message, out: dict, expected: int | None = None,
                    newest: int | None = None) -> str | None:
        """As :meth:`decode`, writing the payload values into ``out``; returns the frame name
        (None: rejected and counted, ``out`` untouched)."""
        fid = message.arbitration_id
        fc = self.fast.get(fid)
        if fc is None or message.is_error_frame or message.is_remote_frame:
            return self._decode_slow(message, out, expected, newest)
        data = message.data
        if len(data) != fc.length:
            self.receiver.rejected["corrupted"] += 1
            return None
        if fc.has_header:
            ok = fc.crc_ok(data)
            if not self.receiver.judge(fid, data[COUNTER_BYTE] if ok else -1, ok,
                                       expected, newest):
                return None
        fc.decode_into(data, out)
        return fc.name

    def _decode_slow(self, message, out, expected, newest) -> str | None:
        decoded = self.reference_decode(message, expected, newest)
        if decoded is None:
            return None
        out.update(decoded[1])
        return decoded[0]

    def reference_decode(self, message: can.Message, expected: int | None = None,
                         newest: int | None = None) -> tuple[str, dict] | None:
        """:meth:`decode` through cantools and :meth:`bridge.e2e.E2EReceiver.check`."""
        msg = self._by_id.get(message.arbitration_id)
        if msg is None or message.is_error_frame or message.is_remote_frame:
            self.unknown_frames += 1
            return None
        if len(message.data) != msg.length:
            self.receiver.rejected["corrupted"] += 1
            return None
        if not self.receiver.check(msg.frame_id, message.data, expected, newest):
            return None
        values = msg.decode(bytes(message.data), decode_choices=False)
        return msg.name, {k: v for k, v in values.items() if k not in HEADER}

    def counter_of(self, message: can.Message) -> int:
        """The alive counter of a (not yet checked) frame."""
        return message.data[COUNTER_BYTE] if len(message.data) > COUNTER_BYTE else -1

    def rejected(self) -> dict[str, int]:
        """Rejected frames by reason (``unknown`` = not in the DBC)."""
        return {**self.receiver.rejected, "unknown": self.unknown_frames}

    # -- quantization hooks ----------------------------------------------------------------
    def quantize(self, frame_name: str, values: Mapping[str, float]) -> dict:
        """The value a receiver decodes for ``values`` (clamp, encode, decode); a clamp here
        is counted in :attr:`quantize_clamps`, apart from the bus's :attr:`clamps`."""
        fc = self._fast_by_name.get(frame_name)
        if fc is None:
            return self.reference_quantize(frame_name, values)
        self._count_quantize_clamps(frame_name, values)
        return fc.quantize(values)

    def reference_quantize(self, frame_name: str, values: Mapping[str, float]) -> dict:
        """:meth:`quantize` through cantools."""
        msg = self.frame(frame_name)
        clamped = self._count_quantize_clamps(frame_name, values)
        raw = msg.encode({"crc": 0, "counter": 0, **clamped}, strict=True)
        return {k: v for k, v in msg.decode(raw, decode_choices=False).items() if k not in HEADER}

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
        """Measurement as the controller receives it over the bus (names as in ``meas``)."""
        return self._quantize_named(PLANT, meas)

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


# -- bus physics ---------------------------------------------------------------------------
def frame_bits(length: int, stuffed: bool = True) -> int:
    """Bits on the wire of a classic CAN frame, 11-bit ID, ``length`` data bytes, incl. IFS.

    47 fixed bits + 8 per byte; worst-case stuffing adds one bit per 4 over the 34 + 8n bits
    from SOF to the end of the CRC (8 bytes: 111 unstuffed, 135 stuffed).
    """
    bits = 47 + 8 * length
    return bits + ((34 + 8 * length - 1) // 4 if stuffed else 0)


def cycle_load(codec: Codec, frames: Iterable[str], rate_hz: float, bitrate: float,
               stuffed: bool = True) -> float:
    """Bus load (fraction of ``bitrate`` [bit/s]) of sending ``frames`` once per cycle."""
    bits = sum(frame_bits(codec.frame(name).length, stuffed) for name in frames)
    return bits * rate_hz / bitrate
