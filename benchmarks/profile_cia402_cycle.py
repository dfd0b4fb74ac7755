"""Where the CiA 402 master's cycle spends its CPU (issue 21: master cycle CPU; a measurement
tool, not a test).

Runs ``smc-hil hil`` with hil_configs/cia402-sim.toml in realtime on the unix bus, ``--duration``
s, on source tree ``--tree`` (default this one), with a ``sitecustomize`` on ``PYTHONPATH`` that
wraps the parts of the master's cycle in the controller process (and of the simulated cell in
the cia402-sim process) in thread-CPU brackets (``time.thread_time_ns``): each bracket's calls
and its inclusive CPU per call and per control cycle. Brackets nest (``collect`` holds
``_dispatch``, which holds ``notify``); a bracket costs two ``thread_time_ns`` calls of its own
(``bracket_cost_ns`` in the output: measured in the process, subtract it per nested bracket).
``--cprofile ROLE``: cProfile over that process (``controller`` or ``cia402-sim``) instead
(function totals, top 40; it slows the cycle several-fold, so only the proportions mean
anything).

Run: .venv/bin/python benchmarks/profile_cia402_cycle.py [--duration S] [--tree DIR] [--cprofile controller|cia402-sim]
     [--set KEY=VALUE ...]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from cycle_brackets import print_brackets, run_and_report, run_hil

from smc_hil import CONFIG_DIR, REPO_ROOT

#: Brackets per process: (module, class, method) -> label. A missing one is reported and skipped
#: (a tree without it).
MASTER = {
    ("bridge.protocols.cia402.link", "Cia402PlantLink", "_pace"): "pacing wait (excluded)",
    ("bridge.protocols.cia402.link", "Cia402PlantLink", "wait_cycle"): "wait_cycle (all)",
    ("bridge.protocols.cia402.link", "Cia402PlantLink", "_wait_read_point"): "read-point wait (excluded)",
    ("bridge.protocols.cia402.cyclic", "CyclicMaster", "sync"): "SYNC send",
    ("bridge.protocols.cia402.cyclic", "CyclicMaster", "collect"): "TPDO receive+decode",
    ("bridge.protocols.cia402.cyclic", "CyclicMaster", "_dispatch"): "  _dispatch per frame",
    ("canopen.network", "Network", "notify"): "  canopen notify (non-cycle)",
    ("bridge.protocols.cia402.master", "Cia402Link", "problem"): "supervision",
    ("bridge.protocols.cia402.master", "Cia402Link", "measurement"): "measurement scaling",
    ("bridge.protocols.cia402.link", "Cia402PlantLink", "_checked"): "safety on measurement",
    ("bridge.hil.controller_process", "ControllerLoop", "serve"): "serve (law..rows)",
    ("controller.cartesian", "CartesianController", "step"): "  control law step",
    ("controller.cartesian", "CartesianController", "signals"): "  law signals (rows)",
    ("bridge.protocols.cia402.link", "Cia402PlantLink", "send_command"): "  send_command",
    ("bridge.core.safety", "SafetyMonitor", "check_command"): "    safety on command",
    ("bridge.protocols.cia402.master", "Cia402Link", "axis_commands"): "    allocation+scaling",
    ("bridge.protocols.cia402.master", "Cia402Link", "send_rpdos"): "    RPDO encode+send",
    ("bridge.protocols.cia402.master", "Cia402Link", "command"): "    RPDOs encode+send (cycle)",
    ("bridge.core.cycle_engine", "RowRing", "row"): "  row into ring",
    ("bridge.core.cycle_engine", "CycleEngine", "slack"): "  slack (rows, gc)",
    ("bridge.can.unix_bus", "UnixDatagramBus", "send_raw"): "bus send_raw (each frame)",
    ("bridge.can.unix_bus", "UnixDatagramBus", "send_raw_frames"): "bus send_raw_frames (each batch)",
    ("bridge.can.unix_bus", "UnixDatagramBus", "recv_raw"): "bus recv_raw (each call)",
    ("bridge.can.unix_bus", "UnixDatagramBus", "recv_raw_batch"): "bus recv_raw_batch (each call)",
}
CELL = {
    ("bridge.protocols.cia402.sim_drive", "SimCell", "poll"): "cell poll (all)",
    ("bridge.protocols.cia402.sim_drive", "SimCell", "_on_sync"): "  on SYNC",
    ("bridge.protocols.cia402.sim_drive", "SimCell", "_step"): "    plant step",
    ("bridge.protocols.cia402.sim_drive", "SimCell", "_publish"): "    publish+send TPDOs",
    ("bridge.protocols.cia402.sim_drive", "SimCell", "_newer_sync_waiting"): "      newer SYNC?",
    ("bridge.protocols.cia402.sim_drive", "SimDrive", "store_rpdo"): "  RPDO store",
    ("canopen.network", "Network", "notify"): "  canopen notify (non-cycle)",
    ("bridge.can.unix_bus", "UnixDatagramBus", "send_raw"): "bus send_raw (each frame)",
    ("bridge.can.unix_bus", "UnixDatagramBus", "send_raw_frames"): "bus send_raw_frames (each batch)",
    ("bridge.can.unix_bus", "UnixDatagramBus", "recv_raw"): "bus recv_raw (each call)",
    ("bridge.can.unix_bus", "UnixDatagramBus", "recv_raw_batch"): "bus recv_raw_batch (each call)",
    ("bridge.protocols.cia402.sim_process", "PlantRows", "drain"): "plant rows drain",
}

def run(tree: Path, duration_s: float, cprofile: str | None, out: Path, sets: list[str]) -> int:
    extra = [a for value in sets for a in ("--set", value)]
    return run_hil(tree, tree / CONFIG_DIR.relative_to(REPO_ROOT) / "cia402-sim.toml",
                   {"controller": MASTER, "cia402-sim": CELL}, out, duration_s,
                   ["--set", "timing.mode=realtime", "--set", "bus.embedded_server=unix",
                    "--set", "bus.channel=", *extra], cprofile).returncode


def report(out: Path) -> None:
    metrics = json.loads((out / "run" / "metrics.json").read_text())
    sync = metrics["timing"].get("cia402_sync") or {}
    cycles = max(1, (metrics["timing"].get("cycles_by_side") or {}).get("controller") or 1)
    print(f"control cycles {cycles}; master cycle CPU p50 "
          f"{(sync.get('master_cycle_cpu_us') or {}).get('p50_us')} us; misses "
          f"{sync.get('deadline_misses')}")
    print_brackets(out, ("controller", "cia402-sim"), cycles)


def main() -> int:
    parser = argparse.ArgumentParser()
    parser.add_argument("--duration", type=float, default=10.0, help="seconds of the run")
    parser.add_argument("--tree", type=Path, default=REPO_ROOT, help="source tree to run")
    parser.add_argument("--cprofile", choices=("controller", "cia402-sim"),
                        help="cProfile this process instead of the brackets")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="more --set values for the run (e.g. cia402.tpdo_read=before_sync)")
    args = parser.parse_args()
    return run_and_report(lambda out: run(args.tree.resolve(), args.duration, args.cprofile, out, args.set), report)


if __name__ == "__main__":
    sys.exit(main())
