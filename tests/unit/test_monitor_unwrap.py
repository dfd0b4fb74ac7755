"""The monitor's cycle index after frames it lost (issue 21 item 1): the E2E counter repeats
every 256 cycles, so a monitor stalled for 256 cycles or more took cycle k + 256 n for k and
showed q1 of another cycle (the page said 2.676 where the trace had 2.362). In realtime the
bus time says which turn it is; in lockstep, 256 lost frames make k unknown (null), never
wrong. Scripted frames, no bus."""

from __future__ import annotations

import can
import pytest

from bridge.analysis.monitor import Monitor
from bridge.can import codec as cc
from bridge.config.hil_config import load_hil_config, scenario_overrides
from bridge.config.scenario import load_scenario
from bridge.core.cycle import COUNTER_MOD

PERIOD_S = 1e-3
T0 = 1.7e9  # epoch seconds, as the unix bus stamps


def monitor(config: str | None) -> Monitor:
    cfg = load_hil_config(config)
    m = Monitor(cfg, load_scenario(cfg["run"]["scenario"], scenario_overrides(cfg)))
    m.store.cycles = type(m.store.cycles)(maxlen=100_000)
    return m


def q1_of(k: int) -> float:
    return 1e-4 * k


def frames(codec: cc.Codec, k: int, late_s: float = 0.0) -> list[can.Message]:
    """Cycle k's measurement PDU and command, stamped on the 1 ms grid (+ ``late_s``)."""
    meas = {"q1": q1_of(k), "q1_dot": 0.0, "lambda": 6.0, "echo_code": 0,
            "echo_counter": (k - 1) % COUNTER_MOD}
    out = list(codec.reference_encode_pdu(codec.measurement_pdu, meas, counter=k))
    out.append(codec.encode(cc.COMMAND, {"u1": 0.5, "u2": -0.25}, counter=k))
    for msg in out:
        msg.timestamp = T0 + k * PERIOD_S + late_s
    return out


def run(m: Monitor, cycles, late=lambda k: 0.0) -> dict[int, float]:
    codec = cc.Codec()
    status = codec.encode(cc.PLANT_STATUS, {"state": codec.state_code(cc.PLANT_STATUS, "RUNNING"),
                                            "cycle_index": 0})
    status.timestamp = T0
    m.feed(status)
    for k in cycles:
        for msg in frames(codec, k, late(k)):
            m.feed(msg)
    m.idle()
    return {r[0]: r[2] for r in m.store.cycles}  # k -> q1


@pytest.mark.parametrize("gap", [1, 255, 256, 300, 512, 1000])
def test_realtime_k_after_a_gap_is_the_cycle_that_was_sent(gap):
    """Every row shown has its own cycle's q1; after the gap the rows resume (the E2E check
    first refuses the PDUs whose counter reads as stale: up to 128 cycles, never shown)."""
    after = range(10 + gap, 300 + gap)
    cycles = [*range(0, 10), *after]  # cycles 10 .. 9 + gap lost
    shown = run(monitor("hil_configs/realtime.toml"), cycles)
    assert set(shown) <= set(cycles) and set(range(0, 10)) | set(after[150:]) <= set(shown)
    assert all(shown[k] == pytest.approx(q1_of(k), abs=1e-9) for k in shown)


def test_realtime_late_and_skipped_cycles_keep_their_k():
    """Lateness of up to 100 periods (a stalled plant) does not move k off its counter."""
    cycles = [*range(0, 50), *range(53, 80)]  # the plant skipped 50..52
    late = {k: 0.1 if 60 <= k < 65 else 0.0 for k in cycles}  # 100 ms late
    shown = run(monitor("hil_configs/realtime.toml"), cycles, late.get)
    assert sorted(shown) == cycles


def test_lockstep_k_after_256_lost_frames_is_unknown_never_wrong():
    m = monitor(None)
    codec = cc.Codec()
    run(m, range(0, 10))
    m.decoder.lost_frames(3 * 300)  # what the bus counted before the next frame
    for k in range(310, 315):
        for msg in frames(codec, k):
            m.feed(msg)
    m.idle()
    ks = [r[0] for r in m.store.cycles]
    assert ks[:10] == list(range(10)) and ks[10:] == [None] * 5


def test_lockstep_fewer_lost_frames_than_a_counter_turn_keep_k():
    m = monitor(None)
    codec = cc.Codec()
    run(m, range(0, 10))
    m.decoder.lost_frames(3 * 80)
    for k in range(90, 95):
        for msg in frames(codec, k):
            m.feed(msg)
    m.idle()
    assert [r[0] for r in m.store.cycles][10:] == list(range(90, 95))
