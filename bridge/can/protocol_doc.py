"""The tables of docs/protocol.md, generated from the DBC (the single source of the protocol).

``python -m bridge.can.protocol_doc --write docs/protocol.md`` rewrites the block between the
markers :data:`BEGIN` and :data:`END`; ``tests/unit/test_protocol_doc.py`` fails when the document's
block differs from what this module generates, so the spec cannot drift from the DBC.

The worked E2E example is generated the same way: a command frame encoded by the codec, its CRC
input written out byte by byte (the test recomputes the CRC from the document's bytes with
cantools' own profile 5 and with :mod:`bridge.can.e2e`).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import cantools

from bridge.can import codec as cc
from bridge.can.e2e import COUNTER_BYTE, data_id_bytes, profile5_crc
from bridge.core.cycle import counter_of

BEGIN = "<!-- BEGIN GENERATED from hil_configs/smc_hil.dbc by bridge/can/protocol_doc.py -->"
END = "<!-- END GENERATED -->"
#: The command of the worked example: u1, u2 [N] and the cycle k it answers.
EXAMPLE_COMMAND = {"u1": 2.5, "u2": -1.25}
EXAMPLE_K = 300


def _hex(data: bytes) -> str:
    return " ".join(f"{b:02X}" for b in data)


def frame_table(codec: cc.Codec) -> list[str]:
    lines = ["| ID | frame | bytes | sender | layout | per cycle | E2E header | CRC also covers |",
             "|---|---|---|---|---|---|---|---|"]
    for m in sorted(codec.db.messages, key=lambda m: m.frame_id):
        names = {s.name for s in m.signals}
        header = "crc, counter" if set(cc.HEADER) <= names else "none"
        ext = codec._attribute(m, cc.EXTENSION_ATTR)
        covers = f"0x{int(ext):03X} bytes 0-7" if ext else ""
        cyclic = "yes" if codec._attribute(m, cc.CYCLE_ATTR) else "on change"
        fd = " (FD frame)" if m.is_fd else ""
        lines.append(f"| 0x{m.frame_id:03X} ({m.frame_id}) | `{m.name}` | {m.length}{fd} | "
                     f"{', '.join(m.senders)} | {codec.layout_of(m.name)} | {cyclic} | "
                     f"{header} | {covers} |")
    return lines


def signal_table(message) -> list[str]:
    lines = [f"`{message.name}` (0x{message.frame_id:03X}, {message.length} bytes):", "",
             "| signal | start bit | bits | signed | scale | offset | min | max | unit |",
             "|---|---|---|---|---|---|---|---|---|"]
    for s in sorted(message.signals, key=lambda s: s.start):
        lines.append(f"| `{s.name}` | {s.start} | {s.length} | {'yes' if s.is_signed else 'no'} | "
                     f"{s.scale:g} | {s.offset:g} | {s.minimum:.10g} | {s.maximum:.10g} | {s.unit} |")
    return lines


def choice_tables(db) -> list[str]:
    tables: dict[tuple, list[str]] = {}  # one table per distinct choice list, with its users
    for m in db.messages:
        for s in m.signals:
            if s.choices:
                key = (s.name, tuple((int(v), str(n)) for v, n in sorted(s.choices.items())))
                tables.setdefault(key, []).append(m.name)
    lines = []
    for (name, choices), users in tables.items():
        lines += [f"`{name}` of {', '.join(f'`{u}`' for u in users)}:", "",
                  "| value | name |", "|---|---|"]
        lines += [f"| {v} | `{n}` |" for v, n in choices] + [""]
    return lines


def worked_example(codec: cc.Codec) -> list[str]:
    msg = codec.encode(cc.COMMAND, EXAMPLE_COMMAND, counter=EXAMPLE_K)
    data = bytes(msg.data)
    crc_input = data[COUNTER_BYTE:] + data_id_bytes(msg.arbitration_id)
    crc = profile5_crc(data, msg.arbitration_id)
    u = ", ".join(f"{k} = {v} N" for k, v in EXAMPLE_COMMAND.items())
    return [
        f"`HIL_CMD` answering cycle k = {EXAMPLE_K} ({u}): counter = {EXAMPLE_K} mod 256 = "
        f"{counter_of(EXAMPLE_K)} (0x{counter_of(EXAMPLE_K):02X}); u1 raw = {round(EXAMPLE_COMMAND['u1'] / 1e-4)}, "
        f"u2 raw = {round(EXAMPLE_COMMAND['u2'] / 1e-4)} (20-bit two's complement).",
        "",
        "```text",
        f"frame bytes 2..7        : {_hex(data[COUNTER_BYTE:])}",
        f"data ID 0x{msg.arbitration_id:03X}, low first: {_hex(data_id_bytes(msg.arbitration_id))}",
        f"CRC input               : {_hex(crc_input)}",
        f"CRC-16 (init FFFF)      : 0x{crc:04X}",
        f"bytes 0-1 (low first)   : {_hex(data[:2])}",
        f"whole frame             : {_hex(data)}",
        "```",
    ]


#: The measurement of the second worked example (classic layout: HIL_MEAS_EXT + HIL_MEAS).
EXAMPLE_MEASUREMENT = {"q1": 0.125, "q1_dot": -0.002, "lambda": 6.5, "echo_code": 0,
                       "echo_counter": counter_of(EXAMPLE_K - 1)}


def worked_pdu_example(codec: cc.Codec) -> list[str]:
    ext, head = codec.encode_pdu(codec.measurement_pdu, EXAMPLE_MEASUREMENT, counter=EXAMPLE_K)
    e, h = bytes(ext.data), bytes(head.data)
    crc_input = h[COUNTER_BYTE:] + e + data_id_bytes(head.arbitration_id)
    crc = profile5_crc(h + e, head.arbitration_id)
    values = ", ".join(f"{k} = {v}" for k, v in EXAMPLE_MEASUREMENT.items())
    return [
        f"The classic measurement PDU of cycle k = {EXAMPLE_K} ({values}; units of the signal "
        f"table): `HIL_MEAS_EXT` (0x{ext.arbitration_id:03X}) is sent first, then `HIL_MEAS` "
        f"(0x{head.arbitration_id:03X}) whose CRC covers its own bytes 2..7, then all 8 bytes of "
        "`HIL_MEAS_EXT`, then its data ID.",
        "",
        "```text",
        f"HIL_MEAS_EXT            : {_hex(e)}",
        f"HIL_MEAS bytes 2..7     : {_hex(h[COUNTER_BYTE:])}",
        f"data ID 0x{head.arbitration_id:03X}, low first: {_hex(data_id_bytes(head.arbitration_id))}",
        f"CRC input               : {_hex(crc_input)}",
        f"CRC-16 (init FFFF)      : 0x{crc:04X}",
        f"HIL_MEAS                : {_hex(h)}",
        "```",
        "",
        "On CAN FD, `HIL_MEAS_FD` (0x190) carries the same 16 bytes in one frame (`HIL_MEAS` then "
        "`HIL_MEAS_EXT`), its CRC over bytes 2..15 and the data ID 0x190 (90 01).",
    ]


def generate(dbc_path: str | Path = cc.DEFAULT_DBC) -> str:
    """The generated block of docs/protocol.md (markers included)."""
    codec = cc.Codec(dbc_path)
    db = cantools.database.load_file(str(dbc_path))
    lines = [BEGIN, "", "### Frames", ""] + frame_table(codec) + ["", "### Signals", ""]
    for m in sorted(db.messages, key=lambda m: m.frame_id):
        lines += signal_table(m) + [""]
    lines += ["### Codes", ""] + choice_tables(db)
    lines += ["### Worked examples of the E2E CRC", ""] + worked_example(codec) + [""]
    lines += worked_pdu_example(codec) + ["", END]
    return "\n".join(lines)


def block_of(text: str) -> str:
    """The generated block of a document (markers included); '' if it has none."""
    start, end = text.find(BEGIN), text.find(END)
    return text[start:end + len(END)] if 0 <= start < end else ""


def write(doc: Path, dbc_path: str | Path = cc.DEFAULT_DBC) -> None:
    text = doc.read_text()
    old = block_of(text)
    if not old:
        raise SystemExit(f"{doc}: no generated block ({BEGIN!r} ... {END!r})")
    doc.write_text(text.replace(old, generate(dbc_path)))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--write", type=Path, metavar="DOC", help="rewrite DOC's generated block")
    args = parser.parse_args(argv)
    if args.write:
        write(args.write)
    else:
        sys.stdout.write(generate() + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
