"""The README figure of "The closed loop in other tools": a scenario's SSP run in libcosim and
FMPy beside ``simulate --coupling parallel`` and the default sequential loop.

    .venv/bin/python -m bridge.sim.ssp_figure docs/img/ssp_closed_loop.png [--scenario cartesian] [--rate 1000]
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np

from bridge.config.scenario import load_scenario
from bridge.sim import ssp
from bridge.sim.simulate import ClosedLoop


def runs(scenario_name: str, rate: float) -> dict[str, dict]:
    """Series in simulate's layout: libcosim, FMPy (SSP), simulate parallel (both starts) and
    sequential."""
    sc = load_scenario(scenario_name, [f"scenario.rate_hz={rate}"])
    with tempfile.TemporaryDirectory(prefix="smc_fig_") as tmp:
        path = ssp.write_ssp(ssp.system_of(sc), Path(tmp) / "loop.ssp")
        cosim = ssp.aligned(ssp.run_libcosim(path), sc.family)
        fmpy = ssp.aligned(ssp.run_fmpy(path), sc.family)
    return {"libcosim": cosim, "fmpy": fmpy,
            "parallel": ClosedLoop(sc, coupling="parallel").run(),
            "parallel_zero": ClosedLoop(sc, coupling="parallel", first_exchange="zero").run(),
            "sequential": ClosedLoop(sc).run()}


def draw(series: dict[str, dict], out: str | Path, title: str) -> Path:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    cos, par, seq = series["libcosim"], series["parallel"], series["sequential"]
    n = len(cos["time"])
    t = cos["time"]
    fig, ax = plt.subplots(2, 2, figsize=(11, 6.5), sharex=True)
    ax[0, 0].plot(seq["time"], seq["lambda"], lw=0.8, label="simulate (sequential)")
    ax[0, 0].plot(t, cos["lambda"], lw=0.8, label="SSP in libcosim")
    ax[0, 0].plot(par["time"], par["lambda_ref"], "k--", lw=0.6, label="lambda_d")
    ax[0, 0].set(ylabel="lambda [N]", ylim=(3.0, 10.5))
    ax[0, 1].plot(seq["time"], seq["u1"], lw=0.8, label="u1 simulate (sequential)")
    ax[0, 1].plot(t, cos["u1"], lw=0.8, label="u1 SSP in libcosim")
    ax[0, 1].plot(t, cos["u2"], lw=0.8, label="u2 SSP in libcosim")
    ax[0, 1].set(ylabel="command [N]")
    ax[1, 0].semilogy(seq["time"], np.abs(seq["s1"]) + 1e-12, lw=0.6, label="simulate (sequential)")
    ax[1, 0].semilogy(t[:-1], np.abs(cos["s1"][:-1]) + 1e-12, lw=0.6, label="SSP in libcosim")
    ax[1, 0].set(ylabel="|s1| [m/s]", xlabel="t [s]")
    for key, label in (("libcosim", "libcosim - simulate --coupling parallel"),
                       ("fmpy", "FMPy simulate_ssp - ... --first-exchange zero")):
        ref = series["parallel" if key == "libcosim" else "parallel_zero"]
        diff = np.maximum.reduce([np.abs(series[key][c] - ref[c][1:n + 1])
                                  for c in ("q1", "lambda", "u1", "u2")])
        ax[1, 1].semilogy(t, diff + 1e-18, lw=0.6, label=label)
    ax[1, 1].set(ylabel="max |diff| of q1, lambda, u1, u2", xlabel="t [s]", ylim=(1e-18, 1e-6))
    ax[1, 1].axhline(1e-9, color="k", lw=0.6, ls=":")
    for a in ax.flat:
        a.grid(alpha=0.3)
        a.legend(fontsize=7, loc="best")
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("out")
    parser.add_argument("--scenario", default="cartesian")
    parser.add_argument("--rate", type=float, default=1000.0)
    args = parser.parse_args()
    series = runs(args.scenario, args.rate)
    title = (f"{args.scenario} at {args.rate:g} Hz: the SSP (plant + SmcController FMU) in "
             "libcosim and FMPy beside smc-hil simulate")
    print(draw(series, args.out, title))


if __name__ == "__main__":
    main()
