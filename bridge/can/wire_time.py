"""Bit times of CAN frames on the wire (pure arithmetic, no I/O): classic CAN and CAN FD.

Base format (11-bit identifier) frames, counted from SOF to the end of the 3-bit intermission:

- classic: 47 fixed bits + 8 per data byte; worst-case stuffing adds one bit per 4 of the
  34 + 8n bits from SOF to the end of the CRC (8 bytes: 111 bits, 135 with stuffing);
- CAN FD (ISO 11898-1:2015): arbitration phase SOF, ID, RRS, IDE, FDF, res, BRS (17 bits) and
  ACK, ACK delimiter, EOF, intermission (12 bits) at the nominal bit rate; ESI, DLC, the data,
  the stuff count (4), the CRC (17 bits up to 16 data bytes, 21 above), its fixed stuff bits (one
  before the stuff count and one after every 4 bits: 6 or 7) and the CRC delimiter at the data
  bit rate when the bit-rate switch is on. Dynamic stuffing (worst case one bit per 4 from SOF to
  the end of the data) splits between the phases. 16 data bytes at 1/5 Mbit/s: 61.2-71.8 us.

Extended format (29-bit identifier) adds :data:`EXTENDED_EXTRA_BITS` (all stuffable, at the
nominal rate): 20 in classic CAN (SRR, 18 identifier bits, r1), 19 in FD (SRR, 18 identifier
bits); a remote frame carries no data bits whatever its DLC.

The data length of an FD frame is one of :data:`FD_LENGTHS`; others are padded up.
"""

from __future__ import annotations

#: Data lengths a CAN FD frame can have [bytes].
FD_LENGTHS = (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64)
_FD_ARBITRATION, _FD_TRAILER = 17, 12
#: Bits an extended identifier adds, by FD: classic 20 (SRR, 18 ID bits, r1), FD 19 (SRR and
#: 18 ID bits: IDE, RRS, FDF, res and BRS are in both formats).
EXTENDED_EXTRA_BITS = {False: 20, True: 19}


def classic_frame_bits(length: int, stuffed: bool = True, extended: bool = False) -> int:
    """Bits of a classic frame with ``length`` (0-8) data bytes, incl. the intermission."""
    extra = EXTENDED_EXTRA_BITS[False] if extended else 0
    bits = 47 + extra + 8 * length
    return bits + ((34 + extra + 8 * length - 1) // 4 if stuffed else 0)


def fd_length(length: int) -> int:
    """The FD data length that carries ``length`` bytes (padding up)."""
    return next(n for n in FD_LENGTHS if n >= length)


def fd_frame_bits(length: int, stuffed: bool = True, extended: bool = False) -> tuple[int, int]:
    """(bits at the nominal rate, bits at the data rate) of an FD frame with bit-rate switch."""
    n = fd_length(length)
    crc = 17 if n <= 16 else 21
    fixed_stuff = 1 + (4 + crc) // 4
    arbitration = _FD_ARBITRATION + (EXTENDED_EXTRA_BITS[True] if extended else 0)
    nominal = arbitration + _FD_TRAILER
    data = 5 + 8 * n + 4 + crc + fixed_stuff + 1
    if stuffed:
        dynamic = (arbitration + 5 + 8 * n - 1) // 4
        in_arbitration = (arbitration - 1) // 4
        nominal, data = nominal + in_arbitration, data + dynamic - in_arbitration
    return nominal, data


def frame_time_s(length: int, bitrate: float, fd: bool = False, data_bitrate: float = 0.0,
                 stuffed: bool = True, extended: bool = False) -> float:
    """Time [s] one frame holds the bus: classic at ``bitrate`` [bit/s], or FD with bit-rate
    switch (data phase at ``data_bitrate`` [bit/s]; 0: no switch, all at ``bitrate``)."""
    if not fd:
        return classic_frame_bits(length, stuffed, extended) / bitrate
    nominal, data = fd_frame_bits(length, stuffed, extended)
    return nominal / bitrate + data / (data_bitrate or bitrate)
