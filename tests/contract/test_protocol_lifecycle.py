"""The smc-dbc start and end (issue 20): the controller announces READY until its first
measurement, the plant waits for it; the controller honours the plant's safe states (HOLD, exit
4, one line) and ends at its own duration when no FINISHED comes.

The controller runs for real (ControllerLoop over DbcPlantLink) in a worker thread; the plant is
a script in the test on the same virtual bus, so every frame is placed by hand."""

from __future__ import annotations

import json
import threading
import time

import pytest

from bridge.can import codec as cc
from bridge.can.bus_config import BusConfig
from bridge.can.transport import open_transport
from bridge.config.hil_config import load_hil_config, scenario_overrides
from bridge.config.run_config import RunConfig
from bridge.config.scenario import load_scenario, make_controller
from bridge.hil.controller_process import ControllerLoop
from bridge.plant.plant_map import make_plant
from bridge.protocols.smc_dbc.link import READY_REPEAT_S, DbcPlantLink
from bridge.protocols.smc_dbc.plant_process import PlantLoop, PlantState
from smc_hil import exit_codes

pytestmark = pytest.mark.usefixtures("bridge_leak_check")
MEAS = {"q1": 0.0, "q1_dot": 0.0, "lambda": 6.0, "echo_code": 1, "echo_counter": 0}


def _cfg(channel: str, *items: str, duration_s: float = 0.01) -> dict:
    return load_hil_config(None, ["bus.transport=virtual", f"bus.channel={channel}",
                                  "timing.lockstep_timeout_s=0.2", *items], duration_s)


class Controller:
    """ControllerLoop + DbcPlantLink in a worker thread; ``status`` once it ended."""

    def __init__(self, cfg: dict, out) -> None:
        scenario = load_scenario(cfg["run"]["scenario"], scenario_overrides(cfg))
        ctrl = make_controller(scenario)
        self.link = DbcPlantLink(RunConfig.of(cfg), ctrl.measurement_names, ctrl.command_names)
        self.link.open()
        self.loop = ControllerLoop(cfg, ctrl, self.link, out)
        self.status: int | None = None
        self.thread = threading.Thread(target=self._run)
        self.thread.start()

    def _run(self) -> None:
        self.status = self.loop.run()

    def join(self, timeout_s: float = 30.0) -> int:
        self.thread.join(timeout_s)
        assert not self.thread.is_alive()
        self.link.close()  # idempotent
        return self.status


class ScriptedPlant:
    """The plant side by hand: its own transport and codec on the controller's channel."""

    def __init__(self, channel: str) -> None:
        self.bus = open_transport(BusConfig("virtual", channel))
        self.codec = cc.Codec()

    def frames(self, timeout_s: float, name: str | None = None):
        """Decoded frames until ``timeout_s`` [s] passes (of ``name`` only, if given)."""
        deadline, got = time.monotonic() + timeout_s, []
        while (left := deadline - time.monotonic()) > 0:
            msg = self.bus.recv(left)
            decoded = None if msg is None else self.codec.decode(msg)
            if decoded and (name is None or decoded[0] == name):
                got.append(decoded)
        return got

    def wait_for(self, name: str, timeout_s: float = 10.0):
        deadline = time.monotonic() + timeout_s
        while (left := deadline - time.monotonic()) > 0:
            msg = self.bus.recv(left)
            decoded = None if msg is None else self.codec.decode(msg)
            if decoded and decoded[0] == name:
                return decoded[1]
        raise AssertionError(f"no {name} within {timeout_s} s")

    def measurement(self, k: int) -> None:
        for msg in self.codec.encode_pdu(self.codec.measurement_pdu, MEAS, counter=k):
            self.bus.send(msg)

    def status(self, state: str, k: int) -> None:
        self.bus.send(self.codec.encode(cc.PLANT_STATUS, {
            "state": self.codec.state_code(cc.PLANT_STATUS, state), "cycle_index": k}))

    def close(self) -> None:
        self.bus.close()


@pytest.fixture
def pair(virtual_bus_cfg, tmp_path):
    made = []

    def start(*items: str, duration_s: float = 0.01):
        plant = ScriptedPlant(virtual_bus_cfg.channel)
        ctrl = Controller(_cfg(virtual_bus_cfg.channel, *items, duration_s=duration_s),
                          tmp_path)
        made.append((plant, ctrl))
        return plant, ctrl

    yield start
    for plant, ctrl in made:
        plant.close()
        if ctrl.thread.is_alive():
            ctrl.loop.stop.reason = "test over"  # a failed test: end the loop, then close
        ctrl.join()


def test_the_controller_repeats_ready_until_its_first_measurement(pair):
    plant, ctrl = pair(duration_s=0.003)
    statuses = plant.frames(3.5 * READY_REPEAT_S, cc.CTRL_STATUS)
    ready = plant.codec.state_code(cc.CTRL_STATUS, "READY")
    assert len(statuses) >= 3 and all(v["state"] == ready for _, v in statuses)
    for k in range(4):
        plant.measurement(k)
        plant.wait_for(cc.COMMAND)
    plant.status("FINISHED", 3)
    assert ctrl.join() == exit_codes.OK
    after = plant.frames(2 * READY_REPEAT_S, cc.CTRL_STATUS)
    assert all(v["state"] != ready for _, v in after)  # no READY once it ran


@pytest.mark.parametrize("state", ["SAFE_ZERO", "SAFE_HOLD", "FAULT"])
def test_the_controller_honours_a_plant_that_went_safe(pair, tmp_path, capsys, state):
    plant, ctrl = pair(duration_s=1.0)
    plant.wait_for(cc.CTRL_STATUS)  # READY
    for k in range(3):
        plant.measurement(k)
        plant.wait_for(cc.COMMAND)
    plant.status(state, 3)
    for k in range(3, 8):  # a safe plant runs on without waiting; nobody commands it
        plant.measurement(k)
    assert ctrl.join() == exit_codes.WENT_SAFE
    stats = json.loads((tmp_path / "controller_stats.json").read_text())
    assert stats["final_state"] == "HOLD" and stats["cycles"] == 3
    assert stats["stop_reason"] == f"the plant reported {state} at cycle 3"
    assert plant.frames(0.3, cc.COMMAND) == []  # no command after the plant's safe state
    assert f"smc-hil: controller: went safe: the plant reported {state} at cycle 3" \
        in capsys.readouterr().err


def test_the_controller_ends_at_its_own_duration_without_finished(pair, tmp_path):
    plant, ctrl = pair(duration_s=0.005)  # N = 5 cycles at 1 kHz
    plant.wait_for(cc.CTRL_STATUS)
    t0 = time.monotonic()
    for k in range(5):  # cycles 0..N-1, then neither y(t_N) nor FINISHED
        plant.measurement(k)
        plant.wait_for(cc.COMMAND)
    assert ctrl.join() == exit_codes.OK
    assert time.monotonic() - t0 < 5.0  # one cycle timeout (0.2 s) and the machine's load
    stats = json.loads((tmp_path / "controller_stats.json").read_text())
    assert stats["final_state"] == "FINISHED" and stats["cycles"] == 5


def test_the_controller_stops_after_the_last_sample(pair, tmp_path):
    plant, ctrl = pair(duration_s=0.004)
    plant.wait_for(cc.CTRL_STATUS)
    for k in range(5):  # y(t_0) .. y(t_N), N = 4: the last sample ends it, no FINISHED needed
        plant.measurement(k)
        plant.wait_for(cc.COMMAND)
    assert ctrl.join() == exit_codes.OK
    assert json.loads((tmp_path / "controller_stats.json").read_text())["last_k"] == 4


# -- the plant side ----------------------------------------------------------------------------
def test_the_plant_publishes_nothing_before_ready_and_ends_incomplete_without_it(
        tmp_path, virtual_bus_cfg):
    cfg = _cfg(virtual_bus_cfg.channel, "timing.ready_timeout_s=0.3")
    scenario = load_scenario(cfg["run"]["scenario"], scenario_overrides(cfg))
    ctrl = make_controller(scenario)
    listener = ScriptedPlant(virtual_bus_cfg.channel)  # here: a passive listener
    try:
        with make_plant(scenario) as plant, \
                open_transport(virtual_bus_cfg) as bus:
            loop = PlantLoop(RunConfig.of(cfg), plant, bus, tmp_path, ctrl.measurement_names,
                             ctrl.command_names, ctrl.initial_command(), 10)
            assert loop.run() == exit_codes.INCOMPLETE
        seen = [name for name, _ in listener.frames(0.05)]
    finally:
        listener.close()
    assert seen and set(seen) == {cc.PLANT_STATUS}  # INIT, then FINISHED: no measurement
    events = [json.loads(x) for x in (tmp_path / "plant_events.jsonl").read_text().splitlines()]
    assert any(e["event"] == "no_ready" for e in events)


def test_the_realtime_plant_swaps_in_the_genuine_command_after_a_replayed_copy(
        tmp_path, virtual_bus_cfg):
    """A command replayed from one wrap (256 cycles) back arrives before the genuine one of the
    same counter: while it is still pending the genuine one takes its place (masquerade
    counted), so the boundary applies the genuine values."""
    cfg = _cfg(virtual_bus_cfg.channel, "timing.mode=realtime",
               "timing.command_max_age_cycles=2")
    loop = PlantLoop(RunConfig.of(cfg), None, None, tmp_path, ("q1", "q1_dot", "lambda", "u2"), ("u1", "u2"),
                     {"u1": 0.0, "u2": 0.0}, 1000)
    loop.state.to(PlantState.RUNNING, k=0)
    controller = cc.Codec()
    sent = {}
    for j in range(257):  # cycles 0..256, each command answered and applied
        loop.published_k = j
        sent[j] = controller.encode(cc.COMMAND, {"u1": 0.001 * j, "u2": 1.0}, counter=j)
        if j < 256:
            loop._on_frame_realtime(sent[j])
            loop.apply_at_boundary(j + 1)
    loop._on_frame_realtime(sent[0])  # cycle 0's command again: counter 0 = 256 mod 256
    assert loop.policy.pending[1]["u1"] == 0.0  # taken as cycle 256's: nothing tells it apart
    loop._on_frame_realtime(sent[256])  # the genuine command of cycle 256
    assert loop.codec.rejected()["masquerade"] == 1
    loop.apply_at_boundary(257)
    assert loop.applied_k == 256 and loop.applied["u1"] == pytest.approx(0.256)
    loop.events.close()
