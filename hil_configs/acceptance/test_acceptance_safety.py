"""Acceptance: safety (a limit crossed -> safe stop, exit 4, no command beyond it on the bus) and
fault tolerance (frame loss within what the fault campaign showed; README "Bus faults").
"""

from smc_hil.acceptance import assert_no_safety_stop, assert_tracking, assert_went_safe

#: A [safety] table whose force limits the cartesian run crosses at once (u1(0) = g*/k = 1.9 N).
LIMIT_N = 0.5
SAFETY = {"safety.max_abs_u1_N": LIMIT_N, "safety.max_abs_u2_N": LIMIT_N,
          "safety.max_rate_u1_N_per_s": 1e6, "safety.max_rate_u2_N_per_s": 1e6,
          "safety.q1_min_m": -10.0, "safety.q1_max_m": 10.0}
#: Frame loss on both directions, each PDU: the campaign (benchmarks/bench_fault_campaign.py)
#: found lockstep with default.toml's 5-cycle watchdog safe below 10 % and going safe from 10 %.
LOSS = 0.05
#: Loss stops before the goals' last window (a lost sample there counts as not converged).
LOSSY_CYCLES = 1000
DURATION_S = 1.5


def test_safety_limit_crossed_goes_safe_and_exits_4(hil):
    run = hil.run(set=SAFETY, duration=0.3)
    assert_went_safe(run, reason_contains="safety: |u1|")
    commands = [f.signals for f in run.trace if f.name == "HIL_CMD"]
    beyond = [c for c in commands if abs(c["u1"]) > LIMIT_N or abs(c["u2"]) > LIMIT_N]
    assert not beyond, f"{run.name}: {len(beyond)} commands on the bus beyond {LIMIT_N} N"


def test_frame_loss_within_the_campaigns_figure_is_tolerated(hil):
    run = hil.run(set={"faults.seed": 1, "faults.sides": "both", "faults.drop_rate": LOSS,
                       "faults.until_cycle": LOSSY_CYCLES,
                       "timing.lockstep_timeout_s": 0.05},   # the wall time one lost cycle costs
                  duration=DURATION_S)
    dropped = {k: v for k, v in run.timing["faults"].items() if k.endswith(".drop")}
    assert all(v > 0 for v in dropped.values()), f"{run.name}: no loss injected: {dropped}"
    assert_no_safety_stop(run)
    assert_tracking(run)
