"""Sweep specs, the fault channel and the per-run rows, in this process (no cluster; the Dask
tests are in test_sweep.py)."""

from __future__ import annotations

import json
import tempfile
from pathlib import Path

import numpy as np
import pytest
from sweep_specs import CRITERIA, FAULTS, faults_table

from bridge.can import codec as cc
from bridge.can.fault_channel import FaultChannel, Faults
from bridge.config.scenario import SCENARIO_DIR, load_scenario
from bridge.plant.fmu_plant import FmuPlant, unzip_prefix
from bridge.sim.simulate import ClosedLoop
from bridge.sweep import runner
from bridge.sweep.engine import payload_of, tasks_of
from bridge.sweep.spec import load_spec
from smc_hil.cli import main

pytestmark = pytest.mark.usefixtures("no_open_fmu_plants")

MC = """
[sweep]
scenario = "cartesian"
seed = {seed}
draws = 5
[fixed.scenario]
duration_s = 0.2
rate_hz = 1000.0
[axes."plant.m1"]
uniform = [0.9, 2.1]
[axes."plant.mu"]
uniform = [0.05, 0.3]
also = ["plant.mu_s"]
[axes."suboptimal.V_M1"]
values = [40.0, 80.0]
""" + CRITERIA


def write(tmp_path: Path, text: str, name: str = "spec.toml") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


# -- draws -----------------------------------------------------------------------------------
def test_same_spec_gives_the_same_runs_and_another_seed_other_draws(tmp_path):
    a = list(load_spec(write(tmp_path, MC.format(seed=7), "a.toml")).runs())
    b = list(load_spec(write(tmp_path, MC.format(seed=7), "b.toml")).runs())
    c = list(load_spec(write(tmp_path, MC.format(seed=8), "c.toml")).runs())
    assert a == b
    assert len(a) == 10 and [r.run_id for r in a] == list(range(10))
    assert [r.values["plant.m1"] for r in a] != [r.values["plant.m1"] for r in c]
    # common random numbers: draw d is the same plant at every grid point, with one seed
    assert [(r.values["plant.m1"], r.seed) for r in a[:5]] == \
           [(r.values["plant.m1"], r.seed) for r in a[5:]]
    assert all(0.9 <= r.values["plant.m1"] <= 2.1 for r in a)


def test_also_sets_the_same_value_on_the_second_key(tmp_path):
    spec = load_spec(write(tmp_path, MC.format(seed=7)))
    run = next(spec.runs())
    items = spec.overrides(run)
    mu = run.values["plant.mu"]
    assert f"plant.mu={mu!r}" in items and f"plant.mu_s={mu!r}" in items


# -- bad specs: one line, exit 2, nothing started --------------------------------------------
BASE = """
[sweep]
scenario = "cartesian"
seed = 1
draws = 1
[fixed.scenario]
duration_s = 0.2
""" + CRITERIA


@pytest.mark.parametrize("extra, expected", [
    ('[axes."suboptimal.V_M9"]\nvalues = [1.0]', "suboptimal.V_M9: unknown key"),
    ('[axes."plant.m1"]\nvalues = [1.0, -2.0]', "axes.plant.m1 (values value 1): value -2.0 is below 0.0"),
    ('[axes."plant.m1"]\nlinspace = [1.0, 2.0, 0]', "num = 0.0 is not a whole number"),
    ('[axes."plant.m1"]\nuniform = [2.0, 1.0]', "low 2.0 is not below high 1.0"),
    ('[axes."reference.kind"]\nlinspace = [1.0, 2.0, 3]', "ranges and draws need a float key"),
    ('[axes."faults.loss_probability"]\nvalues = [0.1]', "a fault axis needs a [faults] table"),
    ('[axes."controller"]\nvalues = ["bang-bang"]', "'bang-bang' is not allowed"),
    ('[axes."plant.m1"]\nvalues = [1.0]\nsteps = 3', "axes.plant.m1.steps: unknown key"),
    ('[plots]\nx = 1', "plots: unknown key"),
    ('[engine]\nmin_tasks_per_worker = 4', "engine.min_tasks_per_worker: this key was replaced by "
                                           "engine.guided_split and engine.max_task_s"),
])
def test_bad_spec_is_one_line_exit_2_nothing_written(tmp_path, capsys, extra, expected):
    spec = write(tmp_path, BASE + extra)
    out = tmp_path / "out"
    assert main(["sweep", "--spec", str(spec), "--out", str(out), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("smc-hil: ") and str(spec) in err, err
    assert expected in err
    assert not out.exists()


def test_a_draw_out_of_range_is_refused_naming_the_draw(tmp_path, capsys):
    spec = write(tmp_path, BASE.replace("draws = 1", "draws = 50") + '[axes."plant.m1"]\nnormal = [1.5, 1.0]')
    assert main(["sweep", "--spec", str(spec), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "axes.plant.m1 (normal value " in err and "is below 0.0" in err


def test_draws_without_anything_random_is_refused(tmp_path, capsys):
    spec = write(tmp_path, BASE.replace("draws = 1", "draws = 3"))
    assert main(["sweep", "--spec", str(spec), "--out", str(tmp_path / "o")]) == 2
    assert "sweep.draws: value 3: without random axes or [faults]" in capsys.readouterr().err


def test_faults_on_a_drive_scenario_is_refused(tmp_path, capsys):
    text = BASE.replace('"cartesian"', '"friction-1dof"').replace("[1e-2, 1e-2]", "[1e-2]")
    spec = write(tmp_path, text + faults_table())
    assert main(["sweep", "--spec", str(spec), "--out", str(tmp_path / "o")]) == 2
    assert "faults: the DBC carries the robot's frames only" in capsys.readouterr().err


# -- the fault channel -----------------------------------------------------------------------
def faults(**kw) -> Faults:
    return Faults(**{**FAULTS, **kw})


def channel_run(scenario_name: str, seed: int = 3, **kw):
    sc = load_scenario(scenario_name, ["scenario.duration_s=0.3", "scenario.rate_hz=1000.0"])
    loop = ClosedLoop(sc)
    loop.channel = FaultChannel(faults(**kw), loop.controller, np.random.default_rng(seed))
    loop.run()
    return loop.valid_series(), loop.channel.stats()


@pytest.mark.parametrize("scenario_name", ["cartesian", "cartesian-adaptive"])
def test_channel_without_faults_equals_simulate_with_codec_quantization(scenario_name):
    series, stats = channel_run(scenario_name)
    sc = load_scenario(scenario_name, ["scenario.duration_s=0.3", "scenario.rate_hz=1000.0"])
    loop = ClosedLoop(sc, quantize_meas=cc.quantize_measurement, quantize_cmd=cc.quantize_command)
    loop.run()
    reference = loop.valid_series()
    assert {k: v.tolist() for k, v in series.items()} == {k: v.tolist() for k, v in reference.items()}
    assert stats["frames_lost"] == stats["frames_corrupted"] == 0
    assert stats["commands_on_time"] == 301


def test_corrupted_frames_are_all_caught_by_the_e2e_check():
    series, stats = channel_run("cartesian", corrupt_probability=0.05)
    rejected = stats["rejected_controller_corrupted"] + stats["rejected_plant_corrupted"]
    assert stats["frames_corrupted"] > 10 and rejected == stats["messages_corrupted"]
    assert stats["cycles_without_measurement"] > 0
    clean, _ = channel_run("cartesian")
    assert not np.array_equal(series["u1"], clean["u1"])


def test_lost_frames_leave_cycles_without_measurement_or_command():
    _, stats = channel_run("cartesian", loss_probability=0.05)
    assert stats["frames_lost"] > 10
    assert stats["rejected_controller_incomplete"] > 0      # a head without its extension
    assert stats["cycles_without_measurement"] > 0 and stats["cycles_without_command"] > 0


def test_same_seed_same_faults_other_seed_other_faults():
    a, sa = channel_run("cartesian", seed=11, loss_probability=0.1)
    b, sb = channel_run("cartesian", seed=11, loss_probability=0.1)
    c, sc_ = channel_run("cartesian", seed=12, loss_probability=0.1)
    assert sa == sb and np.array_equal(a["u1"], b["u1"])
    assert sa["frames_lost"] != sc_["frames_lost"] or not np.array_equal(a["u1"], c["u1"])


def test_delay_shifts_the_measurement_and_jitter_goes_through_the_sync_policy():
    _, delayed = channel_run("cartesian", delay_cycles=2)
    assert delayed["cycles_without_measurement"] == 2          # the first two cycles
    assert delayed["rejected_controller_stale"] == 0           # E2E expects k - d
    _, jit = channel_run("cartesian", command_jitter=0.3)
    assert jit["commands_late"] > 30
    sent = 301
    outcomes = ("on_time", "late_applied", "dropped_stale", "in_flight")
    assert sum(jit[f"commands_{o}"] for o in outcomes) == sent


def test_zero_safe_action_latches_after_command_cycles_without_command():
    series, stats = channel_run("cartesian", loss_probability=0.6, command_cycles=2,
                                safe_action="zero")
    k = stats["safe_since_k"]
    assert k is not None and np.all(series["u1"][k:] == 0.0) and np.all(series["u2"][k:] == 0.0)


# -- rows of the runner ----------------------------------------------------------------------
def batch_rows(tmp_path, text: str) -> list[dict]:
    spec = load_spec(write(tmp_path, text))
    return runner.run_batch(payload_of(spec), tasks_of(spec, set()), spec.criteria)


def test_a_failing_run_is_a_row_with_its_error(tmp_path):
    text = BASE + '[axes."plant.mu"]\nvalues = [0.1, 0.3]\n'   # mu > mu_s: the FMU refuses
    ok, refused = batch_rows(tmp_path, text)
    assert ok["error"] is None and ok["final_q1"] is not None
    assert refused["error"].startswith("PlantError") and "mu" in refused["error"]
    assert refused["converged"] is False and refused["plant.mu"] == 0.3
    assert refused["wall_s"] > 0


def test_a_diverged_run_is_a_row_with_its_error(tmp_path):
    text = BASE.replace("divergence_abs = 100.0", "divergence_abs = 0.01")
    (row,) = batch_rows(tmp_path, text)
    assert row["error"].startswith("Diverged: |q1| = ") and "criteria.divergence_abs = 0.01" in row["error"]
    assert row["converged"] is False and row["final_q1"] > 0.01   # the metrics are kept


def test_reaching_time_and_chattering_on_known_series():
    t = np.arange(0, 2.0001, 0.01)
    s = np.where(t < 0.5, 1.0, 1e-4)
    u = np.where(np.arange(t.size) % 2 == 0, 1.0, -1.0)       # switches every step: 2 N / 0.01 s
    series = {"time": t, "s": s, "u": u}
    assert runner.reaching_time(series, [1e-3]) == pytest.approx(0.5)
    assert runner.reaching_time({**series, "s": np.where(t < 1.99, 0.0, 1.0)}, [1e-3]) is None
    assert runner.chattering(series)["chattering_N_per_s"] == pytest.approx(200.0)


def test_a_worker_unzips_each_fmu_once_and_every_run_loads_it_in_place(tmp_path):
    spec = load_spec(write(tmp_path, BASE))
    scenario_file, fmus = runner._materialize(payload_of(spec))
    assert runner._materialize(payload_of(spec)) == (scenario_file, fmus)   # once per process
    unzipped = fmus["ConstrainedRobot/2.0"]
    assert (unzipped / "modelDescription.xml").is_file()
    before = set(Path(tempfile.gettempdir()).glob(unzip_prefix() + "*"))
    with FmuPlant("ConstrainedRobot", "2.0", {}, unzipped) as plant:
        plant.initialize(0.0)
        assert plant.step(0.0, 1e-2, {"u1": 20.0, "u2": 0.0})["q1"] > 0
    assert set(Path(tempfile.gettempdir()).glob(unzip_prefix() + "*")) == before   # no new copy
    assert (unzipped / "modelDescription.xml").is_file()                         # and kept


def test_a_worker_parses_the_base_scenario_once_and_again_when_it_changes(tmp_path):
    path = tmp_path / "cartesian.toml"
    text = (SCENARIO_DIR / "cartesian.toml").read_text()
    path.write_text(text)
    raw = runner._base_raw(path)
    assert runner._base_raw(path) is raw                              # parsed once
    items = ["suboptimal.V_M1=77.0", "scenario.rate_hz=2000.0"]
    copy = json.loads(json.dumps(raw))
    assert load_scenario(path, items, raw=raw) == load_scenario(path, items)
    assert raw == copy                                                # read, never changed
    path.write_text(text.replace("V_M1 = ", "V_M1 = 1") + "\n# edited\n")
    assert runner._base_raw(path) is not raw                          # a changed file: again
    assert load_scenario(path, raw=runner._base_raw(path)) == load_scenario(path)
