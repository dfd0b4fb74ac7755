"""docs/protocol.md against its sources: the generated tables are the DBC's, and the worked E2E
examples give the CRC that bridge/can/e2e.py, cantools' profile 5 and a bitwise CRC written from
the document's own parameter table all compute from the document's bytes."""

from __future__ import annotations

import re
from pathlib import Path

import pytest
from cantools.autosar.end_to_end import compute_profile5_crc

from bridge.can import codec as cc
from bridge.can import protocol_doc
from bridge.can.codec import Codec
from bridge.can.e2e import profile5_crc

DOC = Path(__file__).resolve().parents[2] / "docs" / "protocol.md"
TEXT = DOC.read_text()


def _crc16_from_the_table(data: bytes) -> int:
    """CRC-16 with the document's parameters: polynomial 0x1021, init 0xFFFF, no reflection,
    no final XOR -- bit by bit, nothing shared with the project's code."""
    crc = 0xFFFF
    for byte in data:
        crc ^= byte << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1021) & 0xFFFF if crc & 0x8000 else (crc << 1) & 0xFFFF
    return crc


def _bytes(line: str) -> bytes:
    return bytes(int(x, 16) for x in line.split(":", 1)[1].split())


def _examples() -> list[dict[str, str]]:
    """Each ``` block of the worked examples as {label: value}."""
    block = protocol_doc.block_of(TEXT)
    out = []
    for body in re.findall(r"```(?:text)?\n(.*?)```", block, re.S):
        out.append({line.split(":", 1)[0].strip(): line for line in body.strip().splitlines()})
    return out


def test_the_generated_block_is_what_the_dbc_gives():
    assert protocol_doc.block_of(TEXT), "docs/protocol.md lost its generated block"
    assert protocol_doc.block_of(TEXT) == protocol_doc.generate(), \
        "docs/protocol.md is stale: python -m bridge.can.protocol_doc --write docs/protocol.md"


def test_the_crc_parameters_give_the_standard_check_value():
    assert "0x29B1" in TEXT
    assert _crc16_from_the_table(b"123456789") == 0x29B1


@pytest.mark.parametrize("example", range(2))
def test_each_worked_example_gives_its_crc_three_ways(example):
    ex = _examples()[example]
    crc_input = _bytes(ex["CRC input"])
    crc = int(ex["CRC-16 (init FFFF)"].split(":", 1)[1].strip(), 16)
    data_id_line = next(v for k, v in ex.items() if k.startswith("data ID"))
    data_id = int(re.search(r"data ID 0x([0-9A-F]+)", data_id_line).group(1), 16)
    assert crc_input[-2:] == bytes((data_id & 0xFF, data_id >> 8))  # low byte first
    assert _crc16_from_the_table(crc_input) == crc
    payload = b"\0\0" + crc_input[:-2]  # the PDU as profile 5 sees it: CRC bytes, then 2..
    assert profile5_crc(payload, data_id) == crc
    assert compute_profile5_crc(payload, data_id) == crc


def test_the_crc_lands_low_byte_first_in_bytes_0_and_1():
    ex = _examples()[0]
    crc = int(ex["CRC-16 (init FFFF)"].split(":", 1)[1].strip(), 16)
    frame = _bytes(ex["whole frame"])
    assert frame[0] == crc & 0xFF and frame[1] == crc >> 8
    assert frame[2:] == _bytes(ex["CRC input"])[:-2]


def test_every_reject_kind_the_receivers_count_is_specified():
    kinds = set(Codec().rejected())
    table = TEXT[TEXT.index("## Receivers"):TEXT.index("## Limits")]
    assert kinds == set(re.findall(r"^\| `(\w+)` \|", table, re.M))


def test_every_state_and_echo_code_has_a_row():
    codec = cc.Codec()
    for frame in (cc.PLANT_STATUS, cc.CTRL_STATUS):
        for code, name in codec.frame(frame).get_signal_by_name("state").choices.items():
            assert f"| {name} ({int(code)}) |" in TEXT, (frame, name)
    for code, name in codec.frame("HIL_MEAS").get_signal_by_name("echo_code").choices.items():
        assert f"| {name} ({int(code)}) |" in TEXT, name
