"""A client ``hil`` did not start joins its embedded bus and sends HIL_CMD frames the E2E check
must refuse (issue 13, "Who may talk to it"): a wrong CRC, a stale counter, a good CRC on a
replayed counter. The plant rejects and counts each kind and never applies their values.

What E2E cannot refuse -- a frame with the right CRC and the counter the plant is waiting for --
is not tested here: profile 5's CRC is no MAC (docs/deploying.md, "What protects a real bus").
"""

from __future__ import annotations

import json
import re
import subprocess
import sys
import time
from pathlib import Path

import can
import pytest

from bridge.can import codec as cc
from bridge.can.e2e import COUNTER_MOD
from bridge.can.transport import free_port
from smc_hil import CONFIG_DIR, REPO_ROOT, exit_codes

#: timing-sensitive (wall-clock waits, kills mid-run): `make test` runs it after the parallel
#: phase, alone (pyproject.toml markers)
pytestmark = pytest.mark.serial

#: Values no controller of the scenario commands: any row applying them is the attack acting.
INJECTED = {"u1": 37.0, "u2": -41.0}
#: Frames of each kind, one per observed cycle, every ``EVERY`` cycles.
PER_KIND, EVERY = 20, 3
START_TIMEOUT_S = 120.0


def _is_injected(values: dict) -> bool:
    """u1 or u2 is an injected value (to the command's resolution, 1e-4 N)."""
    return any(abs(values[n] - v) < 1e-3 for n, v in INJECTED.items())


def _hub_url(out: Path) -> str:
    deadline = time.monotonic() + START_TIMEOUT_S
    while time.monotonic() < deadline:
        log = out / "can_server.log"
        match = re.search(r"ws://127\.0\.0\.1:\d+/", log.read_text()) if log.is_file() else None
        if match:
            return match.group(0)
        time.sleep(0.05)
    raise AssertionError("hil's hub did not start")


def _attack(codec: cc.Codec, kind: str, counter: int) -> can.Message:
    """A HIL_CMD with the injected values for the cycle whose measurement counter is
    ``counter`` (the command the plant waits for has this counter)."""
    if kind == "bad_crc":  # the awaited counter: only the CRC can refuse it
        msg = codec.encode(cc.COMMAND, INJECTED, counter=counter)
        msg.data[0] ^= 0x5A
        return msg
    if kind == "stale":  # a command of an older cycle, correctly protected
        return codec.encode(cc.COMMAND, INJECTED, counter=(counter - 5) % COUNTER_MOD)
    # replay: good CRC on the counter the plant accepted last (the previous cycle's)
    return codec.encode(cc.COMMAND, INJECTED, counter=(counter - 1) % COUNTER_MOD)


def _inject(url: str, codec: cc.Codec) -> dict[str, int]:
    """Join the bus as a raw python-can remote client and send PER_KIND frames of each kind."""
    head = codec.frame(codec.measurement_pdu)
    sent = {"bad_crc": 0, "stale": 0, "replay": 0}
    kinds = list(sent) * PER_KIND
    with can.Bus(interface="remote", channel=url) as bus:
        seen = 0
        while kinds:
            msg = bus.recv(30.0)
            assert msg is not None, "no measurement frames on the bus"
            if msg.arbitration_id != head.frame_id or len(msg.data) != head.length:
                continue
            seen += 1
            if seen % EVERY == 0:
                kind = kinds.pop()
                bus.send(_attack(codec, kind, codec.counter_of(msg)))
                sent[kind] += 1
    return sent


@pytest.mark.parametrize("bus", [
    ["--set", "bus.embedded_server=hub"],  # a client of the hub
    ["--set", f"bus.remote_port={free_port()}"]],  # python-can-remote's server on the unix bus
    ids=["hub", "unix-bus-remote-server"])
def test_foreign_frames_with_wrong_e2e_are_rejected_counted_and_never_applied(tmp_path, bus):
    out = tmp_path / "run"
    hil = subprocess.Popen([sys.executable, "-m", "smc_hil.cli", "hil", "--duration", "2",
                            "--out", str(out), *bus], cwd=REPO_ROOT, stdout=subprocess.DEVNULL,
                           stderr=subprocess.PIPE, text=True)
    try:
        codec = cc.Codec(str(CONFIG_DIR / "smc_hil.dbc"), fd=False)
        sent = _inject(_hub_url(out), codec)
        _, err = hil.communicate(timeout=300)
    finally:
        if hil.poll() is None:
            hil.kill()
            hil.wait()
    assert hil.returncode not in (exit_codes.FAILED, exit_codes.USER_ERROR), err
    # every injected frame was on the bus (the trace has them) ...
    cmd_id = codec.frame(cc.COMMAND).frame_id
    foreign = [m for m in can.BLFReader(str(out / "trace.blf")) if m.arbitration_id == cmd_id
               and _is_injected(codec.db.decode_message(cmd_id, bytes(m.data)))]
    assert len(foreign) == sum(sent.values()) == 3 * PER_KIND
    # ... rejected by the plant, each by its kind (a replayed counter reads as stale once the
    # plant has moved on to the next cycle, as a masquerade while it is the current one: same
    # counter, other content), none acted on. A bad-CRC frame on the command ID is taken as the
    # awaited command, lost (b6c46c4): the genuine one it displaced then arrives stale, one each
    rejected = json.loads((out / "plant_stats.json").read_text())["frames_rejected"]
    assert rejected["corrupted"] == sent["bad_crc"]
    assert rejected["stale"] + rejected["repeated"] + rejected["masquerade"] \
        == sent["stale"] + sent["replay"] + sent["bad_crc"]
    assert rejected["out_of_sequence"] == 0
    applied = [line.split(",") for line in (out / "plant.csv").read_text().splitlines()]
    header = applied[0]
    u1, u2 = header.index("u1_applied"), header.index("u2_applied")
    assert len(applied) > 1000
    assert not any(_is_injected({"u1": float(r[u1]), "u2": float(r[u2])}) for r in applied[1:])
