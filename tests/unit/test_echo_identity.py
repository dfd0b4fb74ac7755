"""The plant's echo names the command that acted over [t_k-1, t_k) by identity; the
controller's link maps it to the values it sent (smc-dbc protocol 2, no SYNC frame)."""

from __future__ import annotations

import pytest

from bridge.can import codec as cc
from bridge.config.hil_config import load_hil_config
from bridge.config.run_config import RunConfig
from bridge.protocols.smc_dbc.link import DbcPlantLink

pytestmark = pytest.mark.usefixtures("bridge_leak_check")
MEAS = ("q1", "q1_dot", "lambda", "u2")  # the adaptive law measures u2


@pytest.fixture
def link(virtual_bus_cfg):
    cfg = load_hil_config(None, ["bus.transport=virtual",
                                 f"bus.channel={virtual_bus_cfg.channel}",
                                 "run.scenario=cartesian-adaptive", "initial.u2=1.23456"], 0.1)
    link = DbcPlantLink(RunConfig.of(cfg), MEAS, ("u1", "u2"))
    link.open()
    yield link
    link.close()


def _cycle(link, plant: cc.Codec, k: int, code: str, counter: int = 0):
    values = {"q1": 0.5, "q1_dot": 0.1, "lambda": 6.0, cc.ECHO_CODE: plant.echo_code(code),
              cc.ECHO_COUNTER: counter}
    cycle = None
    for msg in plant.encode_pdu(plant.measurement_pdu, values, counter=k):
        cycle = link._on_frame(msg)
    return cycle


def test_each_echo_code_gives_the_values_that_acted(link):
    plant = cc.Codec()
    initial = plant.quantize_command({"u2": 1.23456})["u2"]  # through the codec, 1e-4 N
    assert _cycle(link, plant, 0, "INITIAL").meas["u2"] == initial != 1.23456
    link.send_command(0, {"u1": 1.0, "u2": 2.00004})
    link.send_command(1, {"u1": 1.0, "u2": -3.0})
    assert _cycle(link, plant, 1, "COMMAND", 0).meas["u2"] == 2.0  # as the plant decoded it
    assert _cycle(link, plant, 2, "COMMAND", 1).meas["u2"] == -3.0
    assert _cycle(link, plant, 3, "SAFE_ZERO").meas["u2"] == 0.0


def test_held_command_is_latched_while_the_ring_wraps(link):
    plant = cc.Codec()
    link.send_command(0, {"u1": 0.0, "u2": 4.5})
    assert _cycle(link, plant, 0, "SAFE_HOLD", 0).meas["u2"] == 4.5
    for k in range(1, 300):  # the ring of 256 sent commands is overwritten meanwhile
        link.send_command(k, {"u1": 0.0, "u2": -1.0})
    assert _cycle(link, plant, 1, "SAFE_HOLD", 0).meas["u2"] == 4.5


def test_cycle_index_is_unwrapped_from_the_counter(link):
    plant = cc.Codec()
    ks = [_cycle(link, plant, k % 256, "INITIAL").k for k in range(300)]
    assert ks == list(range(300))
