"""The smc-dbc plant's loops at an actuation phase (bridge/core/cycle.py, "Actuation phase"):
the realtime loop on a simulated clock with a scripted controller -- which command acts over
which part of each cycle, a command later than its instant counted and acting from the next
one at best, and the run's deadline accounting and exit status from that count."""

from __future__ import annotations

import heapq
import json
from pathlib import Path

import can
import pytest

from bridge.can import codec as cc
from bridge.config.hil_config import load_hil_config
from bridge.config.run_config import RunConfig, Timing
from bridge.core import cycle as cy
from bridge.core.cycle_engine import RowRing
from bridge.core.outcome import Deadlines, judge
from bridge.protocols.smc_dbc import plant_process as pp
from bridge.protocols.smc_dbc.run_view import DbcRunView
from smc_hil import exit_codes

RATE_HZ, PHASE, N = 1000.0, 0.5, 40
PERIOD_NS = round(1e9 / RATE_HZ)
MEAS, CMDS = ("q1", "q1_dot", "lambda"), ("u1", "u2")


class Clock:
    """The simulated monotonic clock [ns] both fakes share."""

    def __init__(self) -> None:
        self.now_ns = 0


class FakeEngine:
    """The CycleEngine's pacing on the simulated clock: waits jump to their instant."""

    def __init__(self, clock: Clock) -> None:
        self.clock, self.start_ns, self.missed = clock, 0, 0

    def start(self, start_ns=None) -> None:
        self.clock.now_ns = self.start_ns = 10 * PERIOD_NS

    def stop(self) -> None:
        pass

    def deadline_ns(self, k: int, phase: float = 0.0) -> int:
        return self.start_ns + k * PERIOD_NS + round(phase * PERIOD_NS)

    def remaining_s(self, k: int, phase: float = 0.0) -> float:
        return max(self.deadline_ns(k, phase) - self.clock.now_ns, 0) / 1e9

    def sleep_until(self, target: int, poll=None) -> int:
        self.clock.now_ns = max(self.clock.now_ns, target)
        return 0

    def wait(self, k: int, poll=None) -> int:
        self.sleep_until(self.deadline_ns(k))
        return 0

    def slack(self, rows=None) -> None:
        pass

    def lateness_ns(self):
        return []

    def stats(self) -> dict:
        return {}


class ScriptedController:
    """A bus whose other node answers y(t_k) with u1 = k / 100 N after ``delay_ns(k)`` (None:
    never), on the simulated clock."""

    def __init__(self, clock: Clock, cfg: dict, delay_ns) -> None:
        self.clock, self.delay_ns = clock, delay_ns
        run = RunConfig.of(cfg)
        self.codec = cc.Codec(run.dbc_path, fd=run.bus.fd)
        self.head = self.codec.frame(self.codec.measurement_pdu).frame_id
        self.queue: list[tuple[int, int, can.Message]] = []

    def send(self, msg: can.Message, timeout=None) -> None:
        if msg.arbitration_id != self.head:
            return
        k = cy.unwrap_latest(self.codec.counter_of(msg), N)
        delay = self.delay_ns(k)
        if delay is not None:
            cmd = self.codec.encode_into(cc.COMMAND, {"u1": k / 100, "u2": 1.0}, counter=k)
            copy = can.Message(arbitration_id=cmd.arbitration_id, data=bytes(cmd.data),
                               is_extended_id=cmd.is_extended_id, is_fd=cmd.is_fd)
            heapq.heappush(self.queue, (self.clock.now_ns + delay, k, copy))

    def recv(self, timeout: float | None = None):
        horizon = self.clock.now_ns + round((timeout or 0.0) * 1e9)
        if self.queue and self.queue[0][0] <= horizon:
            at, _k, msg = heapq.heappop(self.queue)
            self.clock.now_ns = max(self.clock.now_ns, at)
            return msg
        self.clock.now_ns = horizon
        return None


class RecordingPlant:
    """Records every step (t [s], h [s], u1 [N]); q1 = the time reached."""

    def __init__(self) -> None:
        self.steps: list[tuple[float, float, float]] = []

    def step(self, t: float, h: float, inputs) -> dict[str, float]:
        self.steps.append((t, h, inputs["u1"]))
        return {"q1": t + h, "q1_dot": 0.0, "lambda": 0.0}


def run_realtime(tmp_path: Path, monkeypatch, delay_ns, *sets: str):
    cfg = load_hil_config(None, ["bus.transport=virtual", "bus.fd=true", "timing.mode=realtime",
                                 f"timing.actuation_phase={PHASE}", "timing.spin_s=0",
                                 "timing.command_max_age_cycles=2", *sets], N / RATE_HZ)
    clock = Clock()
    monkeypatch.setattr(Timing, "cycle_engine", lambda timing, n: FakeEngine(clock))
    monkeypatch.setattr(pp, "apply_settings", lambda settings, event: {})
    plant, bus = RecordingPlant(), ScriptedController(clock, cfg, delay_ns)
    loop = pp.PlantLoop(RunConfig.of(cfg), plant, bus, tmp_path, MEAS, CMDS, {"u1": -1.0, "u2": 0.0}, N)
    loop.state.to(pp.PlantState.RUNNING, k=0)
    loop.rows = RowRing(tmp_path / "plant.csv", ["k", "t", *MEAS, "u1_applied", "u2_applied",
                                                 "safe", "cmd_k"])
    loop._realtime({"q1": 0.0, "q1_dot": 0.0, "lambda": 0.0})
    loop.finish()
    return cfg, plant.steps, json.loads((tmp_path / "plant_stats.json").read_text())


def in_time(k: int) -> int:
    return round(0.2 * PERIOD_NS)  # well before a_k = t_k + 0.5 T


def test_each_cycle_steps_the_held_command_then_its_own_from_a_k(tmp_path, monkeypatch):
    _cfg, steps, stats = run_realtime(tmp_path, monkeypatch, in_time)
    assert len(steps) == 2 * N
    period = cy.period_s(RATE_HZ)
    for k in range(N):
        first, rest = cy.sub_steps(k, period, PHASE)
        assert steps[2 * k][:2] == (first.t_s, first.h_s)
        assert steps[2 * k + 1][:2] == (rest.t_s, rest.h_s)
        held = -1.0 if k == 0 else (k - 1) / 100
        assert steps[2 * k][2] == pytest.approx(held, abs=1e-4)      # [t_k, a_k): u_k-1
        assert steps[2 * k + 1][2] == pytest.approx(k / 100, abs=1e-4)  # [a_k, t_k+1): u_k
    assert stats["late_commands"] == 0 and stats["commands"]["on_time"] == N
    assert stats["actuation_phase"] == PHASE


LATE, LOST = {7, 20}, {21}  # CMD(20) late and CMD(21) never sent: CMD(20) acts from a_21


def late_and_lost(k: int) -> int | None:
    if k in LOST:
        return None
    return round(0.8 * PERIOD_NS) if k in LATE else in_time(k)


def test_a_late_command_is_counted_and_acts_from_the_next_instant_at_best(tmp_path, monkeypatch):
    _cfg, steps, stats = run_realtime(tmp_path, monkeypatch, late_and_lost)
    acting = [u for _t, _h, u in steps[1::2]]  # the command over [a_k, t_k+1)
    assert acting[7] == pytest.approx(6 / 100, abs=1e-4)   # CMD(7) missed a_7: CMD(6) held
    assert acting[8] == pytest.approx(8 / 100, abs=1e-4)   # CMD(8) in time: CMD(7) superseded
    assert acting[20] == pytest.approx(19 / 100, abs=1e-4)
    assert acting[21] == pytest.approx(20 / 100, abs=1e-4)  # no CMD(21): the late CMD(20)
    assert stats["late_commands"] == len(LATE)
    assert stats["commands"] == {"on_time": N - 3, "late_applied": 1, "dropped_stale": 1,
                                 "ignored_safe": 0}


@pytest.mark.parametrize("allowed, code", [(0.1, exit_codes.NOT_CONVERGED),
                                           (0.04, exit_codes.DEADLINES)])
def test_late_commands_are_a_deadline_side_of_the_run(tmp_path, monkeypatch, allowed, code):
    """2 late of 40 cycles (5 %): within 10 % the run is judged on (no samples here: exit 6),
    beyond 4 % it exits 5 and names the commands side."""
    cfg, _steps, stats = run_realtime(tmp_path, monkeypatch, late_and_lost,
                                      f"timing.max_miss_fraction={allowed}")
    stats = {**stats, "deadline_misses": 0}
    misses, cycles = DbcRunView(cfg).deadline_sides(stats, {})
    assert misses == {"plant": 0, "commands": 2} and cycles == {"plant": N, "commands": N}
    outcome = judge({}, None, deadlines=[Deadlines(s, n, cycles[s]) for s, n in misses.items()],
                    max_miss_fraction=allowed)
    assert outcome.code == code
    if code == exit_codes.DEADLINES:
        assert outcome.reasons[0].startswith("commands: 2 of 40 cycles")


def test_at_phase_1_late_commands_are_counted_but_are_no_deadline_side(tmp_path):
    cfg = load_hil_config(None, ["timing.mode=realtime"])
    stats = {"deadline_misses": 1, "cycles": 10, "late_commands": 4, "actuation_phase": 1.0}
    assert DbcRunView(cfg).deadline_sides(stats, {}) == ({"plant": 1}, {"plant": 10})
