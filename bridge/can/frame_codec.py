"""The codec's fast path: one DBC message compiled once into shifts and masks.

cantools stays the reference (``tests/unit/test_frame_codec.py`` proves the fast path byte-identical
to it over every signal's full range); this module only makes the per-cycle work small:

- encode: clamp each payload signal to its DBC ``[min, max]`` exactly as
  :meth:`bridge.can.codec.Codec.clamp` does (non-finite -> 0, every clamp counted), convert to raw
  exactly as cantools' conversions do (``round((v - offset) / scale)``), OR the raw values into
  one integer, write it into a buffer reused for every frame, then the E2E profile 5 counter and
  CRC (:mod:`bridge.can.e2e`) into the same buffer;
- decode: one ``int.from_bytes``, then per signal a shift, a mask, a sign extension and
  ``raw * scale + offset`` (cantools' expression, so the float is the same bit for bit).

The CRC is ``binascii.crc_hqx`` (C, driven by its static precomputed CRC-16/CCITT table) over a
view of bytes 2.. that exists for the life of the frame, then over the frame's data ID bytes,
precomputed here: a Python loop over a precomputed table took 17 us for a 16-byte PDU and its
data ID, ``crc_hqx`` 0.75 us (measured side by side with timeit on this shared machine).

Only little-endian integer signals are compiled (every signal of ``smc_hil.dbc``); a message with
another kind of signal (big-endian, IEEE float, multiplexed) is not compiled and
:func:`compile_message` returns None, so the codec keeps cantools for it.
"""

from __future__ import annotations

import binascii
import math
import struct
from collections.abc import Mapping
from dataclasses import dataclass

import can
import cantools
from cantools.database.conversion import LinearIntegerConversion

from bridge.can.e2e import COUNTER_BYTE, CRC_INIT, data_id_bytes
from smc_hil.errors import ConfigError

#: Signals of the E2E header and where :mod:`bridge.can.e2e` puts them: (start bit, length).
HEADER_LAYOUT = {"crc": (0, 16), "counter": (8 * COUNTER_BYTE, 8)}
_U64 = struct.Struct("<Q")
#: Conversion kinds of :class:`SignalCodec`, by the code the hot loop tests.
_KINDS = ("identity", "linear", "integer")


@dataclass(frozen=True)
class SignalCodec:
    """One little-endian integer signal: bits ``start .. start+length-1`` of the payload."""

    name: str
    start: int
    length: int
    signed: bool
    scale: float
    offset: float
    minimum: float
    maximum: float
    #: "identity" (scale 1, offset 0: clamped to int), "integer" (cantools'
    #: LinearIntegerConversion) or "linear".
    kind: str

    @property
    def mask(self) -> int:
        return (1 << self.length) - 1

    def clamp(self, value: float) -> tuple[float, bool]:
        """The value cantools may encode, and whether it differs from ``value`` (a clamp)."""
        value = float(value)
        clamped = min(max(value, self.minimum), self.maximum) if math.isfinite(value) else 0.0
        changed = clamped != value
        return (int(clamped) if self.kind == "identity" else clamped), changed

    def to_raw(self, value: float) -> int:
        """cantools' ``numeric_scaled_to_raw`` of the conversion this signal has."""
        if self.kind == "identity":
            return round(value)
        if self.kind == "integer":
            raw = value - self.offset
            quotient, remainder = divmod(raw, self.scale)
            return round(quotient if remainder == 0 else raw / self.scale)
        return round((value - self.offset) / self.scale)


def _signal_codec(source: str, message_name: str, sig) -> SignalCodec | None:
    if sig.byte_order != "little_endian" or sig.is_float or sig.is_multiplexer \
            or sig.multiplexer_ids:
        return None
    conv = getattr(sig.conversion, "_conversion", sig.conversion)  # named signals wrap one
    kind = ("identity" if sig.scale == 1 and sig.offset == 0
            else "integer" if isinstance(conv, LinearIntegerConversion) else "linear")
    codec = SignalCodec(sig.name, sig.start, sig.length, sig.is_signed, sig.scale, sig.offset,
                        sig.minimum, sig.maximum, kind)
    lo, hi = codec.to_raw(codec.clamp(sig.minimum)[0]), codec.to_raw(codec.clamp(sig.maximum)[0])
    first, last = (-(1 << (sig.length - 1)), (1 << (sig.length - 1)) - 1) if sig.is_signed \
        else (0, codec.mask)
    if not first <= lo <= hi <= last:
        raise ConfigError(source, f"{message_name}.{sig.name}",
                          f"range [{sig.minimum}, {sig.maximum}] needs raw {lo}..{hi}",
                          f"raw {first}..{last} of {sig.length} bits")
    return codec


class FrameCodec:
    """The compiled codec of one DBC message (with or without the E2E header).

    The hot loops run over plain tuples built here from the :class:`SignalCodec` objects (an
    attribute lookup per field would cost as much as the packing); the tuples do exactly what
    :meth:`SignalCodec.clamp` and :meth:`~SignalCodec.to_raw` do, and decode as cantools does.
    """

    def __init__(self, message: cantools.database.Message, signals: tuple[SignalCodec, ...],
                 fd: bool) -> None:
        self.name, self.frame_id, self.length = message.name, message.frame_id, message.length
        names = {s.name for s in message.signals}
        self.has_header = set(HEADER_LAYOUT) <= names
        self.signals = tuple(s for s in signals if s.name not in HEADER_LAYOUT)
        self._enc = tuple((s.name, f"{self.name}.{s.name}", s.minimum, s.maximum, s.offset,
                           s.scale, s.mask, s.start, _KINDS.index(s.kind), s)
                          for s in self.signals)
        self._dec = tuple((s.name, s.start, s.mask, (1 << (s.length - 1)) if s.signed else 0,
                           1 << s.length, s.scale, s.offset, s.kind == "identity")
                          for s in self.signals)
        self._ranges = tuple((s.name, s.minimum, s.maximum) for s in self.signals)
        self._scratch: dict = {}
        self.id_bytes = data_id_bytes(self.frame_id)
        #: The one Message :meth:`encode_into` fills and returns for this frame ID.
        self.message = can.Message(arbitration_id=self.frame_id, data=bytearray(self.length),
                                   is_extended_id=False, is_fd=fd, bitrate_switch=fd)
        self._data = self.message.data
        self._tail = memoryview(self._data)[COUNTER_BYTE:]
        self._pack64 = self.length == 8
        #: A frame without header whose bytes this frame's CRC covers after its own (one PDU
        #: in two classic frames, DBC attribute E2EPduExtension); set by the codec.
        self.extension: FrameCodec | None = None
        #: The extension's bytes as last received, and whether they came after the last head.
        self.received_extension = bytearray()
        self.extension_fresh = False

    def extend(self, extension: FrameCodec) -> None:
        """Make ``extension`` (a frame without header) part of this frame's E2E PDU."""
        self.extension = extension
        self.received_extension = bytearray(extension.length)

    # -- encode ----------------------------------------------------------------------------
    def raw_payload(self, values: Mapping[str, float], clamps) -> int:
        """All payload signals clamped and packed into one integer (header bits zero);
        each clamp is counted in the Counter ``clamps`` (None: not counted)."""
        raw = 0
        for name, key, lo, hi, offset, scale, mask, start, kind, sig in self._enc:
            value = float(values.get(name, 0.0))
            if lo <= value <= hi:  # in range (NaN fails): min(max(v, lo), hi) is v itself
                clamped = value
            else:
                clamped = (lo if value < lo else hi) if value - value == 0.0 else 0.0
                if clamps is not None:
                    clamps[key] += 1  # out of range or not finite: always a change
            if kind == 1:
                raw |= (round((clamped - offset) / scale) & mask) << start
            elif kind == 0:
                raw |= (int(clamped) & mask) << start
            else:
                raw |= (sig.to_raw(clamped) & mask) << start
        return raw

    def write(self, raw: int, counter: int | None) -> None:
        """Write ``raw`` into the frame's buffer; with a header, the counter and the profile 5
        CRC too (``counter`` None: a frame without header)."""
        data = self._data
        if counter is not None:
            raw |= (counter & 0xFF) << (8 * COUNTER_BYTE)
        if self._pack64:
            _U64.pack_into(data, 0, raw)
        else:
            data[:] = raw.to_bytes(self.length, "little")
        if counter is not None:
            ext = self.extension._data if self.extension is not None else b""
            crc = binascii.crc_hqx(self.id_bytes, binascii.crc_hqx(
                ext, binascii.crc_hqx(self._tail, CRC_INIT)))
            data[0], data[1] = crc & 0xFF, crc >> 8

    def encode_into(self, values: Mapping[str, float], counter: int | None, clamps) -> can.Message:
        """Fill and return this frame's one reused Message (send it before the next call);
        with an extension, that frame's Message is filled first (its bytes are under the CRC)."""
        if self.extension is not None:
            self.extension.encode_into(values, None, clamps)
        self.write(self.raw_payload(values, clamps), counter)
        return self.message

    # -- decode ----------------------------------------------------------------------------
    def crc_ok(self, data) -> bool:
        """Profile 5 CRC of a received payload of the right length (with an extension: over
        the extension's bytes as last received too; the codec checks they are fresh)."""
        crc = binascii.crc_hqx(memoryview(data)[COUNTER_BYTE:], CRC_INIT)
        if self.extension is not None:
            crc = binascii.crc_hqx(self.received_extension, crc)
        return data[0] | (data[1] << 8) == binascii.crc_hqx(self.id_bytes, crc)

    def decode_into(self, data, out: dict) -> dict:
        """Payload signals of ``data`` (and of the received extension) into ``out`` (by name);
        returns ``out``."""
        if self.extension is not None:
            self.extension.decode_into(self.received_extension, out)
        return self._unpack(int.from_bytes(data, "little"), out)

    def out_of_range(self, data) -> str | None:
        """``frame.signal`` of the first payload signal of ``data`` (then of the received
        extension) whose decoded value lies outside its DBC ``[min, max]`` or is not finite
        (the raw bits of most signals reach beyond the range: q1's 34 bits span +-8.59 m of a
        +-8.5 m range); None if every value is in range."""
        if self.extension is not None:
            bad = self.extension.out_of_range(self.received_extension)
            if bad is not None:
                return bad
        values = self._unpack(int.from_bytes(data, "little"), self._scratch)
        for name, lo, hi in self._ranges:
            if not lo <= values[name] <= hi:  # NaN fails too
                return f"{self.name}.{name}"
        return None

    def take_checked(self, out: dict) -> dict:
        """The values :meth:`out_of_range` just decoded and found in range (the extension's,
        then this frame's) into ``out``: a received frame is unpacked once, not twice."""
        if self.extension is not None:
            out.update(self.extension._scratch)
        out.update(self._scratch)
        return out

    def _unpack(self, whole: int, out: dict) -> dict:
        for name, start, mask, sign_bit, span, scale, offset, identity in self._dec:
            raw = (whole >> start) & mask
            if raw & sign_bit:
                raw -= span
            out[name] = raw if identity else raw * scale + offset
        return out

    def quantize(self, values: Mapping[str, float]) -> dict:
        """What a receiver decodes for ``values`` (clamped, not counted; with the extension)."""
        out = self.extension.quantize(values) if self.extension is not None else {}
        return self._unpack(self.raw_payload(values, None), out)


def compile_message(message: cantools.database.Message, fd: bool,
                    source: str = "DBC") -> FrameCodec | None:
    """The fast codec of ``message``, or None if it has a signal the fast path does not pack.

    Raises ConfigError (naming ``source``, the DBC file) if an E2E header signal is not where
    :mod:`bridge.can.e2e` writes it, or a
    signal's range does not fit its bits.
    """
    signals = []
    for sig in message.signals:
        if sig.name in HEADER_LAYOUT and (sig.start, sig.length) != HEADER_LAYOUT[sig.name]:
            start, length = HEADER_LAYOUT[sig.name]
            raise ConfigError(source, f"{message.name}.{sig.name}",
                              f"at bit {sig.start}, {sig.length} bits",
                              f"bit {start}, {length} bits (AUTOSAR E2E profile 5 header)")
        compiled = _signal_codec(source, message.name, sig)
        if compiled is None:
            return None
        signals.append(compiled)
    return FrameCodec(message, tuple(signals), fd)
