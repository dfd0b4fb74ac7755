"""Helpers of the CiA 402 tests: a simulated cell and a master on one in-process virtual bus."""

from __future__ import annotations

import itertools
from contextlib import contextmanager
from pathlib import Path

import can
import canopen

from bridge.can.bus_config import BusConfig
from bridge.can.transport import open_transport
from bridge.config.hil_config import load_hil_config
from bridge.config.run_config import RunConfig
from bridge.core.link import PlantFinished
from bridge.protocols.cia402.link import Cia402PlantLink
from bridge.protocols.cia402.master import Cia402Link
from bridge.protocols.cia402.network import close_network, open_network
from bridge.protocols.cia402.sim_process import build_cell

ROOT = Path(__file__).resolve().parents[1]
SIM_CONFIG = ROOT / "hil_configs" / "cia402-sim.toml"
_channels = itertools.count()


class MassOnLine:
    """Test double of the plant (not the physics under test): a mass m [kg] moving along the
    line q2 = gamma q1 under u1 [N], with lambda = u2 - w [N]. Exact integration of a constant
    force over each step, so the expected state is known in closed form."""

    def __init__(self, m: float = 2.0, gamma: float = 0.2, w: float = 1.0) -> None:
        self.m, self.gamma, self.w = m, gamma, w
        self.q1 = self.v = 0.0
        self.u2 = 0.0
        self.steps = []

    def step(self, t, h, inputs):
        a = inputs["u1"] / self.m
        self.q1 += self.v * h + 0.5 * a * h * h
        self.v += a * h
        self.u2 = inputs["u2"]
        self.steps.append((t, dict(inputs)))
        return self.outputs()

    def outputs(self):
        return {"q1": self.q1, "q2": self.gamma * self.q1, "q1_dot": self.v,
                "lambda": self.u2 - self.w}


def make_network(channel: str, notifier: bool = True) -> canopen.Network:
    return open_network(can.Bus(interface="virtual", channel=channel), notifier)


def sim_cell(network, cfg, plant):
    """The simulated cell as `smc-hil cia402-sim` builds it (the master's allocation gamma),
    its loop running in a thread (the network has no notifier: the loop reads the bus)."""
    run = RunConfig.of(cfg)
    cell = build_cell(network, run, plant, run.protocol_settings.gamma)
    cell.start()
    return cell


def new_channel() -> str:
    return f"cia402-test-{next(_channels)}"


@contextmanager
def master_and_cell(cfg, plant=None, period_s=None, master_bus=lambda bus: bus,
                    cell_bus=lambda bus: bus, channel=None):
    """A simulated cell and a bare Cia402Link master on a fresh in-process virtual bus (or
    ``channel``; the master's seen through ``master_bus``, e.g. a test's delaying proxy, the
    cell's through ``cell_bus``); yields (cell, link, plant) and tears both down, networks last."""
    channel = channel or new_channel()
    sim_net = open_network(cell_bus(can.Bus(interface="virtual", channel=channel)), False)
    master_net = open_network(master_bus(can.Bus(interface="virtual", channel=channel)))
    plant = plant or MassOnLine(gamma=cfg["cia402"]["allocation"]["gamma"])
    cell = sim_cell(sim_net, cfg, plant)
    link = Cia402Link(master_net, RunConfig.of(cfg).protocol_settings, period_s)
    try:
        yield cell, link, plant
    finally:
        link.stop_heartbeat()
        cell.close()
        close_network(master_net)
        close_network(sim_net)


def hil_cfg(overrides=(), transport=("virtual", None)) -> dict:
    """The resolved cia402-sim config on an in-process virtual bus (or a given socketcan channel)."""
    kind, channel = transport
    items = [f"bus.transport={kind}", f"bus.channel={channel or new_channel()}", *overrides]
    return load_hil_config(SIM_CONFIG, items)


def run_link(cfg, command=lambda k: {"u1": 2.0, "u2": 3.0}, plant=None, cycles=None):
    """Sim cell + Cia402PlantLink on cfg's bus; drive it like the controller process does.
    Returns (link stats, cell, plant, number of cycles served)."""
    plant = plant or MassOnLine(gamma=cfg["cia402"]["allocation"]["gamma"])
    sim_transport = open_transport(BusConfig.from_table(cfg["bus"]))  # kept: its bus lives as long as it does
    sim_net = open_network(sim_transport.bus, notifier=False)
    cell = sim_cell(sim_net, cfg, plant)
    link = Cia402PlantLink(cfg, ("q1", "q1_dot", "lambda", "u2"), ("u1", "u2"))
    if cycles is not None:
        link.n_cycles = cycles
    served = 0
    link.open()
    try:
        while True:
            try:
                cycle = link.wait_cycle(5.0)
            except PlantFinished:
                break
            if cycle is not None:
                link.send_command(cycle.k, command(cycle.k))
                served += 1
    finally:
        link.close()
        stats = link.stats()["cia402"]
        cell.close()
        close_network(sim_net)
        sim_transport.closed = True  # its bus was shut down with the network
    return stats, cell, plant, served
