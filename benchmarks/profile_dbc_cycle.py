"""Where the smc-dbc controller's and plant's realtime cycles spend their CPU (issue 21: the
controller cycle's CPU; a measurement tool, not a test).

Runs ``smc-hil hil`` with hil_configs/realtime.toml (``--set`` more) for ``--duration`` s on
source tree ``--tree`` (default this one), with a ``sitecustomize`` on ``PYTHONPATH`` that wraps
the parts of the controller process's cycle (and of the plant process's) in thread-CPU brackets
(``time.thread_time_ns``): each bracket's calls, its inclusive CPU per call and per control
cycle. Brackets nest (``serve`` holds ``send_command``, which holds the bus send); each costs
two ``thread_time_ns`` calls and a Python call of its own (``bracket_cost_ns`` in the output,
measured in the process: subtract it once per nested bracket call). ``--group`` picks a set:
``coarse`` (the loop's parts only: least distortion), ``fine`` (everything), ``bus`` (the unix
bus only). ``--cprofile ROLE``: cProfile over that process instead (function totals, top 40;
it slows the cycle several-fold, so only the proportions mean anything).

Run: .venv/bin/python benchmarks/profile_dbc_cycle.py [--duration S] [--tree DIR] [--group G]
     [--set KEY=VALUE ...] [--cprofile controller|plant]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from cycle_brackets import print_brackets, run_and_report, run_hil

from smc_hil import CONFIG_DIR, REPO_ROOT

UB, LINK = "bridge.can.unix_bus", "bridge.protocols.smc_dbc.link"
CK = "bridge.protocols.smc_dbc.cycle_kernel"
CP, PP, CE = "bridge.hil.controller_process", "bridge.protocols.smc_dbc.plant_process", \
    "bridge.core.cycle_engine"
#: Brackets per group and process: (module, class or "" for a module function, name) -> label.
#: A missing one is reported and skipped (a tree without it).
CONTROLLER = {
    "coarse": {
        (CP, "ControllerLoop", "run"): "run (whole loop, set-up included)",
        (LINK, "DbcPlantLink", "wait_cycle"): "wait_cycle (all)",
        (CP, "ControllerLoop", "serve"): "serve (law..slack)",
    },
    "fine": {
        (CP, "ControllerLoop", "run"): "run (whole loop, set-up included)",
        (LINK, "DbcPlantLink", "wait_cycle"): "wait_cycle (all)",
        (UB, "UnixDatagramBus", "recv_raw"): "  bus recv_raw (each call)",
        (UB, "UnixDatagramBus", "recv_datagram"): "    recv_datagram",
        (UB, "UnixDatagramBus", "recv_raw_batch"): "  bus recv_raw_batch (each datagram)",
        ("select", "", "select"): "      select() (the wait)",
        (LINK, "DbcPlantLink", "_on_frame"): "  _on_frame (each frame)",
        ("bridge.can.codec", "Codec", "decode_raw_into"): "    decode_raw_into",
        (LINK, "DbcPlantLink", "_on_measurement"): "    _on_measurement",
        (CP, "ControllerLoop", "serve"): "serve (law..slack)",
        ("controller.cartesian", "CartesianController", "step"): "  law step",
        (LINK, "DbcPlantLink", "send_command"): "  send_command",
        ("bridge.can.codec", "Codec", "encode_into"): "    encode_into",
        (UB, "UnixDatagramBus", "send_datagram"): "    bus send_datagram",
        (CP, "ControllerLoop", "log_row"): "  log_row",
        ("controller.cartesian", "CartesianController", "signals"): "    law signals",
        (CE, "RowRing", "row_values"): "    RowRing.row_values",
        (CE, "CycleEngine", "slack"): "  slack (gc, rows)",
        (CE, "RowRing", "drain"): "    RowRing.drain",
        # the compiled cycle (issue 21): the kernel's C call is wait_cycle less these
        (LINK, "DbcPlantLink", "_slow"): "  compiled: the Python path's datagrams",
        (CK, "CycleKernel", "send"): "  compiled: send (in wait_cycle)",
        (CP, "ControllerLoop", "serve_compiled"): "  compiled: serve (row)",
    },
    "bus": {
        (UB, "UnixDatagramBus", "recv_raw"): "bus recv_raw (each call)",
        (UB, "UnixDatagramBus", "recv_datagram"): "  recv_datagram",
        (UB, "UnixDatagramBus", "recv_raw_batch"): "bus recv_raw_batch (each datagram)",
        ("select", "", "select"): "    select() (the wait)",
        (UB, "UnixDatagramBus", "send_datagram"): "bus send_datagram",
    },
}
PLANT = {
    "coarse": {
        (PP, "PlantLoop", "_realtime"): "_realtime (whole loop)",
        (PP, "PlantLoop", "receive_until"): "receive_until (select wait)",
        (CE, "CycleEngine", "sleep_until"): "sleep_until (sleep + spin)",
        (PP, "PlantLoop", "poll"): "  poll (each spin poll)",
        (PP, "PlantLoop", "publish"): "publish",
        (PP, "PlantLoop", "step_before_phase"): "step [t_k, a_k)",
        (PP, "PlantLoop", "step"): "step [a_k, t_k+1) + row",
        (CE, "CycleEngine", "slack"): "slack (gc, rows)",
    },
    "fine": {
        (PP, "PlantLoop", "_realtime"): "_realtime (whole loop)",
        (PP, "PlantLoop", "receive_until"): "receive_until (select wait)",
        (CE, "CycleEngine", "sleep_until"): "sleep_until (sleep + spin)",
        (PP, "PlantLoop", "poll"): "  poll (each spin poll)",
        (PP, "PlantLoop", "_on_frame_realtime"): "  _on_frame_realtime",
        (PP, "PlantLoop", "publish"): "publish",
        ("bridge.can.codec", "Codec", "encode_pdu"): "  encode_pdu",
        (UB, "UnixDatagramBus", "send_datagram"): "  bus send_datagram",
        (PP, "PlantLoop", "step_before_phase"): "step [t_k, a_k)",
        (PP, "PlantLoop", "step"): "step [a_k, t_k+1) + row",
        ("bridge.plant.fmu_plant", "FmuPlant", "step"): "  FMU step",
        (CE, "RowRing", "row"): "  RowRing.row",
        (CE, "CycleEngine", "slack"): "slack (gc, rows)",
        (CE, "RowRing", "drain"): "  RowRing.drain",
    },
    "bus": {
        (UB, "UnixDatagramBus", "recv_raw"): "bus recv_raw (each call)",
        (UB, "UnixDatagramBus", "recv_datagram"): "  recv_datagram",
        ("select", "", "select"): "    select() (the wait)",
        (UB, "UnixDatagramBus", "send_datagram"): "bus send_datagram",
    },
}

def run(tree: Path, duration_s: float, group: str, sets: list[str], cprofile: str | None,
        out: Path) -> int:
    brackets = {"controller": CONTROLLER[group], "plant": PLANT[group]}
    args = [a for s in sets for a in ("--set", s)]
    proc = run_hil(tree, tree / CONFIG_DIR.relative_to(REPO_ROOT) / "realtime.toml", brackets, out,
                   duration_s, args, cprofile)
    if proc.returncode:
        print(proc.stderr.strip()[-2000:])
    return proc.returncode


def report(out: Path) -> None:
    timing = json.loads((out / "run" / "metrics.json").read_text())["timing"]
    cycles = (timing.get("cycles_by_side") or {}).get("controller") or timing.get("cycles") or 1
    pct = lambda d: "-" if not d else f"{d.get('p50_us'):.0f}/{d.get('p99_us'):.0f}"  # noqa: E731
    print(f"control cycles {cycles}; controller cycle CPU p50/p99 "
          f"{pct(timing.get('controller_cycle_cpu_us'))} us; round trip p50/p99 "
          f"{pct(timing.get('round_trip_us'))} us; misses {timing.get('deadline_misses_by_side')}")
    print_brackets(out, ("controller", "plant"), cycles)


def main() -> int:
    parser = argparse.ArgumentParser()
    parser.add_argument("--duration", type=float, default=10.0, help="seconds of the run")
    parser.add_argument("--tree", type=Path, default=REPO_ROOT, help="source tree to run")
    parser.add_argument("--group", choices=sorted(CONTROLLER), default="fine",
                        help="which brackets (coarse: least distortion)")
    parser.add_argument("--set", dest="sets", action="append", default=[],
                        help="KEY=VALUE passed to hil (e.g. timing.rate_hz=2000)")
    parser.add_argument("--cprofile", choices=("controller", "plant"),
                        help="cProfile this process instead of the brackets")
    args = parser.parse_args()
    tree = args.tree.resolve()
    return run_and_report(lambda out: run(tree, args.duration, args.group, args.sets, args.cprofile, out),
                          report)


if __name__ == "__main__":
    sys.exit(main())
