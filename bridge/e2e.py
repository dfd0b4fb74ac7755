"""End-to-end protection of every frame: AUTOSAR E2E profile 5 (CRC-16 + 8-bit alive counter).

Layout (all frames of ``hil_configs/smc_hil.dbc``): bytes 0-1 ``crc`` (CRC-16/AUTOSAR, little
endian, over bytes 2.. and the data ID), byte 2 ``counter``. The data ID is the frame ID, so a
payload copied into another frame fails the check. The CRC itself is cantools'
``cantools.autosar.end_to_end`` profile 5; what a receiver does with the counter is here.

Receiver policy (never act on a rejected frame):

- ``corrupted`` -- CRC mismatch (or frame too short);
- ``repeated`` -- counter equal to the last accepted one (a duplicate);
- ``stale`` -- counter behind the expected one (a late frame of an older cycle);
- ``out_of_sequence`` -- counter ahead of the expected one (frames were lost). The receiver
  re-synchronises on it, so the next frame in sequence is accepted again.

>>> tx, rx = E2ESender(0x100), E2EReceiver()
>>> payload = tx.protect(bytes(8), counter=5)
>>> rx.check(0x100, payload)
True
>>> rx.check(0x100, payload), rx.last_reason, rx.rejected["repeated"]
(False, 'repeated', 1)
"""

from __future__ import annotations

from collections import Counter

from cantools.autosar.end_to_end import apply_profile5_crc, check_profile5_crc

#: Counter modulus of profile 5 (one byte).
COUNTER_MOD = 256
#: Counter deltas at or beyond this are "behind" (stale), below it "ahead" (frames lost).
HALF_WINDOW = COUNTER_MOD // 2
#: Every reason a frame can be rejected for (keys of :attr:`E2EReceiver.rejected`).
REASONS = ("corrupted", "repeated", "stale", "out_of_sequence")
COUNTER_BYTE = 2


class E2ESender:
    """Writes counter and CRC into an encoded payload of frame ``frame_id``."""

    def __init__(self, frame_id: int) -> None:
        self.frame_id = frame_id
        self._next = 0

    def protect(self, payload: bytes, counter: int | None = None) -> bytearray:
        """Return ``payload`` with byte 2 = counter (given, or running) and bytes 0-1 = CRC."""
        if counter is None:
            counter, self._next = self._next, (self._next + 1) % COUNTER_MOD
        data = bytearray(payload)
        data[COUNTER_BYTE] = counter % COUNTER_MOD
        return apply_profile5_crc(bytes(data), self.frame_id)


class E2EReceiver:
    """Checks frames of any number of frame IDs; keeps the last counter per ID and counts rejects.

    ``expected`` (optional) is the counter the caller knows must come next (lockstep: the cycle
    index mod 256); otherwise the last accepted counter + 1 is expected.
    """

    def __init__(self) -> None:
        self.last: dict[int, int] = {}
        self.rejected: Counter[str] = Counter({r: 0 for r in REASONS})
        self.last_reason: str | None = None

    def check(self, frame_id: int, payload: bytes, expected: int | None = None) -> bool:
        """True if the frame may be acted on; otherwise count and remember the reason."""
        reason = self._classify(frame_id, bytes(payload), expected)
        self.last_reason = reason
        if reason is not None:
            self.rejected[reason] += 1
            return False
        self.last[frame_id] = payload[COUNTER_BYTE]
        return True

    def _classify(self, frame_id: int, payload: bytes, expected: int | None) -> str | None:
        if len(payload) <= COUNTER_BYTE or not check_profile5_crc(payload, frame_id):
            return "corrupted"
        counter, last = payload[COUNTER_BYTE], self.last.get(frame_id)
        if counter == last:
            return "repeated"
        if expected is None:
            if last is None:
                return None
            expected = (last + 1) % COUNTER_MOD
        delta = (counter - expected % COUNTER_MOD) % COUNTER_MOD
        if delta == 0:
            return None
        if delta >= HALF_WINDOW:
            return "stale"
        # Frames were lost: reject this one but re-synchronise on it.
        self.last[frame_id] = counter
        return "out_of_sequence"

    def reset(self, frame_id: int | None = None) -> None:
        """Forget the last counter (of one ID, or all): the next frame is accepted as a start."""
        if frame_id is None:
            self.last.clear()
        else:
            self.last.pop(frame_id, None)
