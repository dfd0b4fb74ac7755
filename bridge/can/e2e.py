"""End-to-end protection of every frame: AUTOSAR E2E profile 5 (CRC-16 + 8-bit alive counter).

Layout (all frames of ``hil_configs/smc_hil.dbc``): bytes 0-1 ``crc`` (CRC-16/AUTOSAR, little
endian, over bytes 2.. and the data ID, low byte first), byte 2 ``counter``. The data ID is the
frame ID, so a payload copied into another frame fails the check. The CRC is the one of cantools'
``cantools.autosar.end_to_end`` profile 5 (a test asserts they agree on every frame ID), computed
with ``binascii.crc_hqx`` (CRC-16/CCITT-FALSE = CRC-16/AUTOSAR, in C): 0.3 us per frame against
8 us for cantools' (crccheck, pure Python), about 80 us of CPU per 1 kHz cycle saved over the
encodes and decodes of the five frames of one cycle in both processes.

Receiver policy (never act on a rejected frame): ``corrupted`` -- CRC mismatch (or frame too
short); the last accepted counter again is ``repeated`` with the same CRC, ``masquerade`` with
other content; otherwise the sequence rules of :mod:`bridge.core.cycle` (``stale``,
``out_of_sequence``): lockstep with ``expected`` (re-synchronising on a frame ahead), windowed
with ``newest`` (the realtime receivers).

>>> tx, rx = E2ESender(0x100), E2EReceiver()
>>> payload = tx.protect(bytes(8), counter=5)
>>> rx.check(0x100, payload)
True
>>> rx.check(0x100, payload), rx.last_reason, rx.rejected["repeated"]
(False, 'repeated', 1)
"""

from __future__ import annotations

import binascii
from collections import Counter

# The counter's modulus and window are the cycle contract's (re-exported: COUNTER_MOD).
from bridge.core.cycle import COUNTER_MOD, OUT_OF_SEQUENCE, counter_of, next_counter, sequence_verdict, window_verdict

#: Every reason a frame can be rejected for (keys of :attr:`E2EReceiver.rejected`).
REASONS = ("corrupted", "repeated", "masquerade", "stale", "out_of_sequence")
COUNTER_BYTE = 2
#: CRC-16/AUTOSAR start value (profile 5).
CRC_INIT = 0xFFFF


def data_id_bytes(data_id: int) -> bytes:
    """The data ID as the CRC sees it after the payload: low byte, high byte."""
    return bytes((data_id & 0xFF, (data_id >> 8) & 0xFF))


def profile5_crc(payload: bytes, data_id: int) -> int:
    """CRC-16/AUTOSAR of ``payload[2:]`` then the data ID (low byte, high byte)."""
    crc = binascii.crc_hqx(payload[COUNTER_BYTE:], CRC_INIT)
    return binascii.crc_hqx(data_id_bytes(data_id), crc)


def _crc_ok(payload: bytes, data_id: int) -> bool:
    return payload[0] | (payload[1] << 8) == profile5_crc(payload, data_id)


class E2ESender:
    """Writes counter and CRC into an encoded payload of frame ``frame_id``."""

    def __init__(self, frame_id: int) -> None:
        self.frame_id = frame_id
        self._next = 0

    def counter(self, counter: int | None = None) -> int:
        """``counter`` mod 256, or (None) the running counter, which then advances."""
        if counter is None:
            counter, self._next = self._next, next_counter(self._next)
        return counter_of(counter)

    def protect(self, payload: bytes, counter: int | None = None) -> bytearray:
        """Return ``payload`` with byte 2 = counter (given, or running) and bytes 0-1 = CRC."""
        data = bytearray(payload)
        data[COUNTER_BYTE] = self.counter(counter)
        crc = profile5_crc(data, self.frame_id)
        data[0], data[1] = crc & 0xFF, crc >> 8
        return data


class E2EReceiver:
    """Checks frames of any number of frame IDs; keeps the last counter per ID and counts rejects.

    ``expected`` (optional) is the counter the caller knows must come next (lockstep: the cycle
    index mod 256); otherwise the last accepted counter + 1 is expected.
    """

    def __init__(self) -> None:
        self.last: dict[int, int] = {}
        self.rejected: Counter[str] = Counter({r: 0 for r in REASONS})
        self.last_reason: str | None = None
        #: The last :meth:`judge` accepted a genuine PDU in place of a replayed one.
        self.replaced = False
        # Per frame ID, by counter: the CRC last accepted with it, and the one a wrap before.
        self._crc_now: dict[int, list[int]] = {}
        self._crc_before: dict[int, list[int]] = {}

    def check(self, frame_id: int, payload: bytes, expected: int | None = None,
              newest: int | None = None, replace: bool = False) -> bool:
        """True if the frame may be acted on; otherwise count and remember the reason.

        ``newest`` (optional) switches to the windowed check of the module text.
        """
        payload = bytes(payload)
        crc_ok = len(payload) > COUNTER_BYTE and _crc_ok(payload, frame_id)
        return self.judge(frame_id, payload[COUNTER_BYTE] if crc_ok else -1, crc_ok,
                          expected, newest, payload[0] | (payload[1] << 8) if crc_ok else -1,
                          replace)

    def judge(self, frame_id: int, counter: int, crc_ok: bool, expected: int | None = None,
              newest: int | None = None, crc: int = -1, replace: bool = False) -> bool:
        """:meth:`check` of a frame whose CRC was checked by the caller (the codec's fast
        path): ``counter`` is its byte 2, ``crc`` its bytes 0-1 (the content's fingerprint)."""
        self.replaced = False
        if not crc_ok:
            reason = "corrupted"
        elif counter == self.last.get(frame_id):
            reason = self._same_counter(frame_id, counter, crc, replace)
        elif newest is None:
            reason = self._classify(frame_id, counter, expected, crc)
        else:
            reason = self._classify_window(frame_id, counter, newest)
        self.last_reason = reason
        if reason is not None:
            self.rejected[reason] += 1
            return False
        self._remember(frame_id, counter, crc)
        return True

    def _remember(self, frame_id: int, counter: int, crc: int) -> None:
        self.last[frame_id] = counter
        now = self._crc_now.setdefault(frame_id, [-1] * COUNTER_MOD)
        before = self._crc_before.setdefault(frame_id, [-1] * COUNTER_MOD)
        if not self.replaced:
            before[counter] = now[counter]
        now[counter] = crc

    def _same_counter(self, frame_id: int, counter: int, crc: int, replace: bool) -> str | None:
        """A second PDU with the last accepted counter: a duplicate, or a masquerade -- and
        where the accepted one was a copy of the PDU of one wrap earlier, the genuine one."""
        accepted = self._crc_now.get(frame_id, [-1] * COUNTER_MOD)[counter]
        if crc == accepted:
            return "repeated"
        before = self._crc_before.get(frame_id, [-1] * COUNTER_MOD)[counter]
        if replace and accepted == before != -1 and crc != before:
            self.replaced = True  # the accepted one was the replay: counted, this one accepted
            self.rejected["masquerade"] += 1
            return None
        return "masquerade"

    def _classify(self, frame_id: int, counter: int, expected: int | None,
                  crc: int = -1) -> str | None:
        reason = sequence_verdict(counter, self.last.get(frame_id), expected)
        if reason == OUT_OF_SEQUENCE:  # frames were lost: re-synchronise on this one
            self._remember(frame_id, counter, crc)
        return reason

    def _classify_window(self, frame_id: int, counter: int, newest: int) -> str | None:
        return window_verdict(counter, self.last.get(frame_id), newest)

    def reset(self, frame_id: int | None = None) -> None:
        """Forget the last counter (of one ID, or all): the next frame is accepted as a start."""
        if frame_id is None:
            self.last.clear()
        else:
            self.last.pop(frame_id, None)
