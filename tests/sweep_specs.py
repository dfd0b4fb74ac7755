"""TOML pieces of the sweep tests' specs (test_sweep.py, test_sweep_spec.py)."""

CRITERIA = """
[criteria]
position_tol_m = 1e-3
force_tol_N = 0.1
reach_tol = [1e-2, 1e-2]
divergence_abs = 100.0
"""

FAULTS = dict(loss_probability=0.0, corrupt_probability=0.0, delay_cycles=0, command_jitter=0.0,
              command_cycles=5, safe_action="hold", measurement_cycles=5, command_max_age_cycles=1)


def faults_table(**values) -> str:
    """A [faults] table: FAULTS with ``values`` changed."""
    lines = [f"{k} = {v!r}".replace("'", '"') for k, v in {**FAULTS, **values}.items()]
    return "\n[faults]\n" + "\n".join(lines) + "\n"
