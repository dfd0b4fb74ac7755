"""Fixtures of the CAN bridge tests: a leak check (no open transport, no child process left
behind), the default codec, and transport configs for the contract suite."""

from __future__ import annotations

import csv
import itertools
import os
import sys
import threading
from pathlib import Path

import can
import numpy as np
import pytest

from bridge.can import codec as cc
from bridge.can import unix_bus as ub
from bridge.can.bus_config import BusConfig
from bridge.can.bus_faults import open_side
from bridge.can.codec import Codec
from bridge.can.transport import OPEN_TRANSPORTS, EmbeddedServer
from bridge.config.hil_config import cycle_count, load_hil_config, scenario_overrides
from bridge.config.run_config import RunConfig
from bridge.config.scenario import load_scenario, make_controller
from bridge.hil.controller_process import ControllerLoop
from bridge.plant.plant_map import make_plant
from bridge.sim.simulate import simulate

__all__ = ["fine_thread_switching", "bridge_leak_check", "codec", "embedded_server", "child_pids", "virtual_bus_cfg",
           "unix_bus_trio"]

_channel_ids = itertools.count()


def child_pids() -> set[int]:
    """PIDs of live (non-zombie) child processes of this test process (from /proc)."""
    me, found = os.getpid(), set()
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / "stat").read_text()
        except OSError:
            continue
        fields = stat.rpartition(")")[2].split()
        if int(fields[1]) == me and fields[0] != "Z":
            found.add(int(entry.name))
    return found


@pytest.fixture
def bridge_leak_check():
    """Fail the test if it leaves an open transport or a child process behind."""
    before = child_pids()
    yield
    leaked = [f"{t.kind}:{t.channel}" for t in list(OPEN_TRANSPORTS)]
    for t in list(OPEN_TRANSPORTS):
        t.close()
    assert not leaked, f"test left transports open: {leaked}"
    assert child_pids() <= before, f"test left child processes: {child_pids() - before}"


@pytest.fixture
def fine_thread_switching():
    """Both loops of an in-process realtime run share one interpreter: hand the GIL over every
    0.1 ms, not every 5 ms."""
    old = sys.getswitchinterval()
    sys.setswitchinterval(1e-4)
    yield
    sys.setswitchinterval(old)


@pytest.fixture
def codec() -> Codec:
    """A fresh codec on the default DBC (fresh counters and E2E state)."""
    return Codec()


@pytest.fixture
def virtual_bus_cfg() -> BusConfig:
    """The bus of a fresh in-process virtual channel."""
    return BusConfig("virtual", f"test{next(_channel_ids)}")


@pytest.fixture(scope="module")
def embedded_server():
    """One python-can-remote server per test module (started as a child process)."""
    with EmbeddedServer() as server:
        yield server


# -- a HIL run compared with the in-process loop (not fixtures: plain helpers) -------------
@pytest.fixture(scope="module")
def unix_bus_trio(tmp_path_factory):
    """Three nodes on one fresh unix bus, shared by a test module (each module names their
    roles: a sender and two receivers); shut down after it."""
    channel = str(tmp_path_factory.mktemp("unix-bus") / "bus")
    made = [can.Bus(interface=ub.INTERFACE, channel=channel) for _ in range(3)]
    yield made
    for node in made:
        node.shutdown()


def rows(path: Path) -> list[dict[str, float]]:
    with path.open(newline="") as fh:
        return [{k: float(v) for k, v in r.items() if v != ""} for r in csv.DictReader(fh)]


def simulate_quantized(config: str | None, duration_s: float) -> dict[str, np.ndarray]:
    """``smc-hil simulate`` on the same scenario, rate and duration, with the codec's
    quantization hooks."""
    cfg = load_hil_config(config, (), duration_s)
    scenario = load_scenario(cfg["run"]["scenario"], scenario_overrides(cfg))
    codec = cc.Codec(RunConfig.of(cfg).dbc_path)
    series, _meta = simulate(scenario, quantize_meas=codec.quantize_measurement,
                             quantize_cmd=codec.quantize_command)
    return series


def assert_equals_simulate(out: Path, config: str | None, duration_s: float) -> None:
    """Sample by sample and bit for bit (the children log floats with repr)."""
    plant, ctrl = rows(out / "plant.csv"), rows(out / "controller.csv")
    ref = simulate_quantized(config, duration_s)
    n = round(duration_s * 1000)
    assert len(plant) == len(ctrl) == len(ref["time"]) == n + 1
    for name in ("q1", "q1_dot", "lambda"):
        np.testing.assert_array_equal([r[name] for r in plant], ref[name], name)
    for name in ("u1", "u2"):  # applied by the plant over [t_k, t_k+1), k < N
        np.testing.assert_array_equal([r[f"{name}_applied"] for r in plant[:-1]], ref[name][:-1])
    for name in ("s1", "s2", "q1_ref", "lambda_ref"):
        np.testing.assert_array_equal([r[name] for r in ctrl], ref[name], name)


def run_loops_in_process(tmp_path: Path, cfg: dict, plant_cls, link_cls) -> tuple[int, int]:
    """Both real loops in this process (the bus of ``cfg`` must be ``virtual``): the plant loop
    (``plant_cls``, e.g. PlantLoop) in this -- the main -- thread, the ControllerLoop over a
    ``link_cls`` (e.g. DbcPlantLink) in a worker thread; both StopFlags are made here, because
    only the main thread may install signal handlers. Returns both exit statuses."""
    scenario = load_scenario(cfg["run"]["scenario"], scenario_overrides(cfg))
    ctrl = make_controller(scenario)
    n_cycles = cycle_count(cfg, scenario)
    run = RunConfig.of(cfg)
    link = link_cls(run, ctrl.measurement_names, ctrl.command_names)
    link.open()
    result: dict = {}
    try:
        controller = ControllerLoop(run, ctrl, link, tmp_path)

        def serve():
            try:
                result["controller"] = controller.run()
            except BaseException as exc:  # re-raised in the main thread
                result["error"] = exc

        with make_plant(scenario) as plant, open_side(run.bus, run.faults, "plant") as bus:
            plant_loop = plant_cls(run, plant, bus, tmp_path, ctrl.measurement_names,
                                   ctrl.command_names, ctrl.initial_command(), n_cycles)
            worker = threading.Thread(target=serve)
            worker.start()
            try:
                status = plant_loop.run()
            finally:
                worker.join(60)
    finally:
        link.close()
    if "error" in result:
        raise result["error"]
    assert not worker.is_alive()
    return status, result["controller"]
