"""The actuation phase of the cycle contract (bridge/core/cycle.py, "Actuation phase"): where
u_k starts to act, the plant steps of a cycle, the sync policy's instants at a phase below 1,
and the config and flag that carry the phase. Pure code: no bus, no clock, no process."""

from __future__ import annotations

import pytest

from bridge.config.hil_config import load_hil_config
from bridge.config.run_config import Timing, actuation_phase
from bridge.core import cycle as cy
from bridge.core.sync_policy import SyncCommandPolicy
from bridge.hil.check_config import bus_load_line
from bridge.sim.simulate import check_simulate_phase
from smc_hil import CONFIG_DIR
from smc_hil.errors import ConfigError, UserError

CMD = {"u1": 1.0, "u2": 2.0}


# -- the plant steps of one cycle ---------------------------------------------------------------
@pytest.mark.parametrize("rate_hz", [1000.0, 2000.0, 5000.0])
def test_phase_0_is_one_step_with_the_new_command(rate_hz):
    period = cy.period_s(rate_hz)
    assert cy.sub_steps(7, period, 0.0) == (cy.SubStep(7 * period, period, True),)
    assert cy.actuation_time_s(7, period, 0.0) == cy.cycle_time_s(7, period)


@pytest.mark.parametrize("rate_hz", [1000.0, 2000.0, 5000.0])
def test_phase_1_is_one_step_with_the_held_command_and_acts_at_the_next_boundary(rate_hz):
    period = cy.period_s(rate_hz)
    assert cy.sub_steps(7, period, 1.0) == (cy.SubStep(7 * period, period, False),)
    assert cy.actuation_time_s(7, period, 1.0) == cy.cycle_time_s(8, period)
    assert cy.actuation_delay_cycles(1.0) == cy.TRANSPORT_DELAY_CYCLES == 1


@pytest.mark.parametrize("phase", [0.3, 0.4, 0.5, 0.7])
@pytest.mark.parametrize("rate_hz", [1000.0, 2000.0, 5000.0])
def test_a_phase_splits_the_cycle_at_a_k_first_held_then_new(rate_hz, phase):
    period = cy.period_s(rate_hz)
    s = cy.Schedule.of(rate_hz, 3.0)
    for k in (0, 1, s.last_cycle):  # cycle 0, the next one and the last one of a 3 s run
        first, rest = cy.sub_steps(k, period, phase)
        assert (first.new, rest.new) == (False, True)
        assert first.t_s == s.t_s(k) and first.h_s == phase * period
        a_k = cy.actuation_time_s(k, period, phase)
        assert first.t_s + first.h_s == a_k == rest.t_s  # the FMU's time after step 1 is a_k
        assert rest.t_s + rest.h_s == pytest.approx(s.t_s(k + 1), rel=1e-15, abs=1e-18)
    assert cy.actuation_delay_cycles(phase) == 0


def test_at_5_khz_a_phase_of_0_4_is_80_us():
    first, rest = cy.sub_steps(0, cy.period_s(5000.0), 0.4)
    assert first.h_s == pytest.approx(80e-6, rel=1e-12) and rest.h_s == pytest.approx(120e-6, rel=1e-12)


@pytest.mark.parametrize("phase", [0.0, 0.5, 1.0, 1])
def test_phases_in_the_closed_unit_interval_are_allowed(phase):
    assert cy.check_phase(phase) == float(phase)


@pytest.mark.parametrize("phase", [-0.01, 1.01, float("nan")])
def test_phases_outside_the_unit_interval_are_refused(phase):
    with pytest.raises(ValueError, match="within"):
        cy.check_phase(phase)


# -- the policy at the instants of a phase below 1 ---------------------------------------------
@pytest.fixture
def at_phase():
    return SyncCommandPolicy(max_age_cycles=2, delay_cycles=cy.actuation_delay_cycles(0.4))


def test_below_phase_1_cmd_k_is_on_time_at_instant_k(at_phase):
    at_phase.offer(5, CMD)
    assert at_phase.select(5) == (5, CMD)
    assert at_phase.counts["on_time"] == 1 and at_phase.late_arrivals == 0


def test_a_command_after_its_instant_is_counted_late_and_acts_from_the_next(at_phase):
    assert at_phase.select(5) is None  # a_5 came without CMD(5): the held command goes on
    at_phase.offer(5, CMD)             # CMD(5) arrives after a_5
    assert at_phase.late_arrivals == 1
    assert at_phase.select(6) == (5, CMD)  # the newest at a_6: applied late, age 1
    assert at_phase.counts["late_applied"] == 1


def test_a_late_command_superseded_before_the_next_instant_never_acts(at_phase):
    at_phase.select(5)
    at_phase.offer(5, CMD)                      # late
    at_phase.offer(6, {"u1": 9.0, "u2": 9.0})   # CMD(6) in time for a_6
    assert at_phase.select(6) == (6, {"u1": 9.0, "u2": 9.0})
    assert at_phase.late_arrivals == 1
    assert at_phase.counts == {"on_time": 1, "late_applied": 0, "dropped_stale": 1,
                               "ignored_safe": 0}


def test_the_first_instant_cycle_0_counts_nothing_late(at_phase):
    at_phase.offer(0, CMD)
    assert at_phase.select(0) == (0, CMD) and at_phase.late_arrivals == 0


def test_at_phase_1_a_command_is_late_only_after_the_next_boundary():
    policy = SyncCommandPolicy(max_age_cycles=2)
    policy.select(5)
    policy.offer(4, CMD)  # CMD(4) wanted at boundary 5, which has passed
    policy.offer(5, CMD)  # CMD(5) wanted at boundary 6: in time
    assert policy.late_arrivals == 1


def test_commands_while_safe_still_count_late(at_phase):
    at_phase.discard(5)
    at_phase.offer(4, CMD)
    assert at_phase.late_arrivals == 1


# -- where the phase comes from ---------------------------------------------------------------
@pytest.mark.parametrize("mode, phase", [("lockstep", 0.0), ("realtime", 1.0)])
def test_an_absent_phase_is_the_modes_own(mode, phase):
    assert actuation_phase({"mode": mode}) == phase
    cfg = load_hil_config(None, [f"timing.mode={mode}"])
    assert Timing.from_table(cfg["timing"]).phase == phase


@pytest.mark.parametrize("mode", ["lockstep", "realtime"])
def test_a_stated_phase_is_taken(mode):
    cfg = load_hil_config(None, [f"timing.mode={mode}", "timing.actuation_phase=0.4"])
    assert Timing.from_table(cfg["timing"]).phase == 0.4 == actuation_phase(cfg["timing"])


@pytest.mark.parametrize("items, says", [
    (["timing.actuation_phase=1.0"], "not allowed in lockstep"),
    (["timing.actuation_phase=1.5"], "above 1.0"),
    (["timing.actuation_phase=-0.1"], "below 0.0"),
])
def test_a_wrong_phase_is_one_line_naming_key_value_and_range(items, says):
    with pytest.raises(ConfigError) as err:
        load_hil_config(None, items)
    text = str(err.value)
    assert "timing.actuation_phase" in text and says in text and "allowed" in text
    assert "\n" not in text


def test_cia402_takes_no_phase():
    with pytest.raises(ConfigError, match="RPDO at SYNC"):
        load_hil_config(CONFIG_DIR / "cia402-sim.toml", ["timing.actuation_phase=0.5"])


@pytest.mark.parametrize("phase, coupling", [(1.0, "sequential"), (-0.2, "sequential"),
                                             (0.3, "parallel"), ("x", "sequential")])
def test_simulate_refuses_a_phase_it_cannot_run_naming_the_flag(phase, coupling):
    with pytest.raises(UserError, match="--actuation-phase: value"):
        check_simulate_phase(phase, coupling)


def test_simulate_takes_phase_0_with_parallel_and_a_fraction_with_sequential():
    assert check_simulate_phase(0.0, "parallel") == 0.0
    assert check_simulate_phase(0.45, "sequential") == 0.45


@pytest.mark.parametrize("sets, refused", [
    (["timing.actuation_phase=0.3"], True),    # classic 1 kHz: 333-405 us of frames > 300 us
    (["timing.actuation_phase=0.45"], False),
    (["timing.actuation_phase=0.3", "bus.fd=true", "bus.data_bitrate=5000000"], False),  # 128 us
    (["timing.actuation_phase=0.5", "timing.rate_hz=2000", "bus.fd=true"], False),  # 220 <= 250 us
    (["timing.actuation_phase=0.4", "timing.rate_hz=2000", "bus.fd=true"], True),   # 220 > 200 us
])
def test_check_config_refuses_a_phase_shorter_than_the_cycles_frames(sets, refused):
    cfg = load_hil_config(CONFIG_DIR / "realtime.toml", sets)
    if refused:
        with pytest.raises(ConfigError, match=r"timing\.actuation_phase: value .* us from t_k to a_k"):
            bus_load_line(cfg)
    else:
        assert "frames/cycle" in bus_load_line(cfg)
