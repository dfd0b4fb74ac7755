"""Realtime mode as synchronous drives: CMD(j), computed from y(t_j), is applied from a later
boundary on -- never at or before its own sample -- at most ``command_max_age_cycles`` late,
each command once, exactly as the controller sent it. Both real loops run in this process on a
virtual bus, wall-clock paced; the assertions are on structure, not on how many cycles were on
time (that is the benchmark's business)."""

from __future__ import annotations

import json
import sys

import pytest
from fixtures_bridge import rows, run_loops_in_process

from bridge.can import codec as cc
from bridge.config.hil_config import load_hil_config
from bridge.protocols.smc_dbc.link import DbcPlantLink
from bridge.protocols.smc_dbc.plant_process import PlantLoop

pytestmark = pytest.mark.usefixtures("bridge_leak_check")

MAX_AGE = 2
#: Run length [s]: the assertions need commands that were applied; a loaded machine that
#: stalls this process past MAX_AGE drops every command of a short run (0.2 s: 1 of 4 runs on a loaded
#: machine applied none), so the run gives them 1000 cycles to land in.
DURATION_S = 1.0


@pytest.fixture
def realtime_run(tmp_path, virtual_bus_cfg, fine_thread_switching):
    cfg = load_hil_config(None, [
        "bus.transport=virtual", f"bus.channel={virtual_bus_cfg.channel}",
        "timing.mode=realtime", f"timing.command_max_age_cycles={MAX_AGE}",
        "watchdog.command_cycles=100000", "watchdog.measurement_cycles=100000"], DURATION_S)
    assert run_loops_in_process(tmp_path, cfg, PlantLoop, DbcPlantLink) == (0, 0)
    stats = json.loads((tmp_path / "plant_stats.json").read_text())
    return rows(tmp_path / "plant.csv")[:-1], rows(tmp_path / "controller.csv"), stats


def test_each_command_acts_after_its_sample_and_within_max_age(realtime_run):
    plant, _ctrl, _stats = realtime_run
    applied = [(int(r["k"]), int(r["cmd_k"])) for r in plant]
    assert all(j < k for k, j in applied)  # one cycle of transport delay at least
    started = [i for i, (_k, j) in enumerate(applied) if j >= 0]
    assert started and all(j >= 0 for _k, j in applied[started[0]:])  # held, never reset
    changes = [(k, j) for (k, j), (_, prev) in zip(applied[1:], applied) if j != prev]
    assert all(k - 1 - j <= MAX_AGE for k, j in changes)


def test_applied_values_are_the_commands_sent(realtime_run):
    plant, ctrl, _stats = realtime_run
    sent = {int(r["k"]): cc.default_codec().quantize_command({"u1": r["u1_cmd"], "u2": r["u2_cmd"]})
            for r in ctrl}
    for r in plant:
        if r["cmd_k"] >= 0:
            assert (r["u1_applied"], r["u2_applied"]) == tuple(sent[int(r["cmd_k"])].values())


def test_outcomes_are_counted_once_per_command(realtime_run):
    plant, _ctrl, stats = realtime_run
    counts = stats["commands"]
    distinct = {int(r["cmd_k"]) for r in plant if r["cmd_k"] >= 0}
    assert counts["on_time"] + counts["late_applied"] == len(distinct) > 0
    assert sum(counts.values()) <= len(plant) and counts["ignored_safe"] == 0
