"""``smc-hil report DIR``: one self-contained HTML file about a ``simulate`` or ``hil`` run.

``DIR/report.html`` (or ``--out FILE``) holds everything inline -- figures as base64 PNG, no
script, no link to anything outside the file -- so it can be mailed or archived as is:

- the verdict against the scenario's ``[goals]`` (:func:`bridge.core.goals.evaluate`) and why;
- the run's metrics (final values, V_M conditions) and the paper's figures (``DIR/figures``);
- the resolved scenario and HIL config (resolved again from the files named in metrics.json,
  with the run's overrides);
- HIL runs: cycle-timing statistics and histograms of the cycle period and of the time from
  each cycle's start to the controller's command (from the CAN trace; the cycle starts with the
  measurement PDU on smc-dbc, with the SYNC on cia402), the bus load measured per window
  against the bit rate, rejected frames, clamps, and the plant's and controller's state
  changes (``plant_events.jsonl``, ``controller_events.jsonl``).

Every figure has a sentence under it saying what it shows; every metric its unit and meaning
(:mod:`bridge.core.channels`, the one table of names and units).
"""

from __future__ import annotations

import argparse
import base64
import html
import io
import json
from collections.abc import Iterable, Sequence
from pathlib import Path

import numpy as np

from bridge.analysis.export import read_frames, read_series, run_dir, trace_path
from bridge.can import codec as cc
from bridge.config.hil_config import SCHEMA, load_hil_config, load_run_scenario
from bridge.config.protocols import PROTOCOLS, part
from bridge.config.run_config import RUN_CONFIG, RunConfig
from bridge.config.scenario import load_scenario
from bridge.core.channels import QUANTITIES
from bridge.core.goals import evaluate
from smc_hil import REPO_ROOT
from smc_hil.config import describe
from smc_hil.errors import UserError

#: Window of the measured bus load [s].
BUS_LOAD_WINDOW_S = 0.01
#: Histogram bins of the timing figures.
HIST_BINS = 50
EVENT_FILES = ("plant_events.jsonl", "controller_events.jsonl")
#: The sentence under each of a run's own figures (DIR/figures/<stem>.png).
FIGURE_CAPTIONS = {
    "q1_lambda": "Position q1 against its reference q1d, and the normal force lambda against "
                 "lambda_d, over the run (the paper's Figure 1 / 4).",
    "controls": "The commands u1 (tangential) and u2 (normal) the controller sent, over the run "
                "(the paper's Figure 2 / 5).",
    "sliding": "The sliding outputs s1 and s2, which the second-order sliding mode drives to "
               "zero in finite time (the paper's Figure 3 / 6).",
}
CSS = """
body{font-family:sans-serif;margin:1.5em auto;max-width:1000px;color:#222}
h1{font-size:1.5em}h2{font-size:1.2em;border-bottom:1px solid #ccc;margin-top:1.6em}
table{border-collapse:collapse;margin:.5em 0}td,th{border:1px solid #ccc;padding:2px 8px;
text-align:left;font-size:.9em}pre{background:#f6f6f6;padding:.6em;font-size:.8em;
overflow-x:auto}img{max-width:100%}.ok{color:#060;font-weight:bold}.fail{color:#b00;
font-weight:bold}.verdict{font-size:1.3em;padding:.4em .8em;display:inline-block;
border:2px solid}
"""


# -- what the run was ------------------------------------------------------------------------
class Run:
    """A run folder: metrics, series, and its scenario and HIL config resolved again."""

    def __init__(self, d: Path) -> None:
        self.dir = run_dir(d)
        self.metrics = _json(self.dir / "metrics.json")
        self.series = read_series(self.dir / "result.csv")
        self.trace = trace_path(self.dir)
        self.cfg, self.scenario, self.resolve_error = None, None, None
        self.config: RunConfig | None = None  # the typed view of cfg (a HIL run)
        try:
            self._resolve()
        except UserError as exc:  # a file changed or vanished since the run: say so, go on
            self.resolve_error = str(exc)

    @property
    def is_hil(self) -> bool:
        return "config" in self.metrics

    def _resolve(self) -> None:
        m = self.metrics
        if self.is_hil and (self.dir / RUN_CONFIG).is_file():  # the run's exact config
            self.cfg = load_hil_config(self.dir / RUN_CONFIG)
            self.scenario = load_run_scenario(self.cfg)
        elif self.is_hil:  # a run folder from before run.toml: resolved again from metrics.json
            self.cfg = load_hil_config(_existing(m["config"]), m.get("config_overrides", []),
                                       m.get("duration_s"))
            self.scenario = load_run_scenario(self.cfg)
        elif "scenario_file" in m:
            self.scenario = load_scenario(_existing(m["scenario_file"]), m.get("overrides", []))
        else:
            raise UserError(f"{self.dir / 'metrics.json'}: names no scenario_file")
        if self.cfg is not None:
            self.config = RunConfig.of(self.cfg)


def _existing(path: str) -> str:
    """``path`` as written at run time: relative to the run's working directory, usually the
    repository; try it as is, then under the repository."""
    p = Path(path)
    return str(p if p.is_absolute() or p.exists() else REPO_ROOT / p)


def _json(path: Path) -> dict:
    return json.loads(path.read_text()) if path.is_file() else {}


def read_events(path: Path) -> list[dict]:
    """The JSON lines of an event log (a torn last line, from a crash, is skipped)."""
    if not path.is_file():
        return []
    out = []
    for line in path.read_text().splitlines():
        try:
            out.append(json.loads(line))
        except json.JSONDecodeError:
            continue
    return out


# -- trace analysis --------------------------------------------------------------------------
def protocol_ids(cfg: RunConfig | dict) -> tuple[int, set[int]]:
    """(the frame ID that starts a cycle, IDs of the controller's command frames) of
    ``bus.protocol``: its decoder knows (bridge/config/protocols.py)."""
    run = RunConfig.of(cfg)
    return part(run.protocol, "decoder").cycle_ids(run)


def cycle_times_us(times: np.ndarray, ids: np.ndarray, sync_id: int,
                   command_ids: set[int]) -> tuple[np.ndarray, np.ndarray]:
    """(SYNC-to-SYNC periods, SYNC-to-first-command delays) [us] from a trace's frame times
    [s] and IDs; a cycle without a command before the next SYNC has no delay."""
    sync_t = times[ids == sync_id]
    cmd_t = times[np.isin(ids, list(command_ids))]
    periods = np.diff(sync_t) * 1e6
    nxt = np.searchsorted(cmd_t, sync_t)
    has = nxt < cmd_t.size
    delay = cmd_t[nxt[has]] - sync_t[has]
    bound = np.r_[sync_t[1:], np.inf][has]
    return periods, delay[cmd_t[nxt[has]] < bound] * 1e6


def bus_load(times: np.ndarray, lengths: np.ndarray, bitrate: float,
             window_s: float = BUS_LOAD_WINDOW_S) -> tuple[np.ndarray, np.ndarray]:
    """(window start [s], load as a fraction of ``bitrate`` [bit/s]) per window, classic-frame
    bits with worst-case stuffing (:func:`bridge.can.codec.frame_bits`)."""
    if times.size == 0:
        return np.zeros(0), np.zeros(0)
    bits = np.array([cc.frame_bits(int(n)) for n in lengths], dtype=float)
    t = times - times[0]
    edges = np.arange(0.0, t[-1] + window_s, window_s)
    per, _ = np.histogram(t, bins=np.r_[edges, edges[-1] + window_s], weights=bits)
    return edges, per / (bitrate * window_s)


# -- HTML pieces -----------------------------------------------------------------------------
def esc(x) -> str:
    return html.escape(str(x))


def table(rows: Iterable[Sequence], header: Sequence[str] | None = None) -> str:
    head = "<tr>" + "".join(f"<th>{esc(h)}</th>" for h in header) + "</tr>" if header else ""
    body = "".join("<tr>" + "".join(f"<td>{esc(_fmt(c))}</td>" for c in r) + "</tr>" for r in rows)
    return f"<table>{head}{body}</table>"


def _fmt(x) -> str:
    if isinstance(x, float):
        return f"{x:.6g}"
    if isinstance(x, (list, tuple)):  # each number formatted: no 5.17875000000014
        return "[" + ", ".join(_fmt(v) for v in x) + "]"
    if isinstance(x, dict):
        return ", ".join(f"{k}: {_fmt(v)}" for k, v in x.items())
    return "" if x is None else str(x)


def png(data: bytes, alt: str) -> str:
    return f'<img alt="{esc(alt)}" src="data:image/png;base64,{base64.b64encode(data).decode()}">'


def figure_png(draw, alt: str, size=(8, 2.8)) -> str:
    """``draw(ax)`` on a new matplotlib figure, embedded as base64 PNG."""
    from bridge.analysis.figures import plt  # here: matplotlib only for a report with figures
    fig, ax = plt.subplots(figsize=size)
    draw(ax)
    ax.grid(True, alpha=0.3)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90)
    plt.close(fig)
    return png(buf.getvalue(), alt)


def section(title: str, body: str, anchor: str) -> str:
    return f'<section id="{anchor}"><h2>{esc(title)}</h2>{body}</section>'


# -- sections --------------------------------------------------------------------------------
def verdict_section(run: Run) -> str:
    if run.scenario is None:
        return section("Goals", f'<p class="fail">not judged: {esc(run.resolve_error)}</p>', "goals")
    out = evaluate(run.series, run.scenario)
    cls, word = ("ok", "CONVERGED") if out.converged else ("fail", "NOT CONVERGED")
    rows = [(c.name, c.value, c.limit, c.unit, "ok" if c.ok else "FAIL") for c in out.checks]
    body = (f'<p class="verdict {cls}" id="verdict">{word}</p><ul>'
            + "".join(f"<li>{esc(r)}</li>" for r in out.reasons) + "</ul>"
            + table(rows, ("goal", "worst over window", "tolerance", "unit", "")))
    return section("Goals of the scenario", body, "goals")


def metrics_section(run: Run) -> str:
    # a protocol's own table (its run view's report, e.g. "cia402") is shown apart, below
    skip = {"timing", "overrides", "config_overrides", "outcome", *PROTOCOLS}
    rows = []
    for key, value in _flat(run.metrics, skip):
        known = QUANTITIES.get(key)
        rows.append((key, value, known.unit if known else "", known.comment if known else ""))
    outcome = run.metrics.get("outcome") or {}
    said = (f"<p>outcome: <b>{esc(outcome.get('status', '?'))}</b> (exit "
            f"{esc(outcome.get('exit_code', '?'))})" + "".join(
                f"<br>{esc(r)}" for r in outcome.get("reasons") or []) + "</p>") if outcome else ""
    extra = "".join(f"<h3>{esc(k)}</h3>" + table(_flat(v)) for k, v in run.metrics.items()
                    if k in PROTOCOLS and isinstance(v, dict))
    return section("Metrics", said + table(rows, ("key", "value", "unit", "meaning")) + extra,
                   "metrics")


def _flat(d: dict, skip: set = frozenset(), prefix: str = "") -> list[tuple[str, object]]:
    """Nested dicts as dotted keys, so that every number gets _fmt (no raw JSON)."""
    rows: list[tuple[str, object]] = []
    for k, v in d.items():
        if k in skip:
            continue
        if isinstance(v, dict):
            rows += _flat(v, prefix=f"{prefix}{k}.")
        else:
            rows.append((f"{prefix}{k}", v))
    return rows


def figures_section(run: Run) -> str:
    imgs = [captioned(png(p.read_bytes(), p.stem), FIGURE_CAPTIONS.get(p.stem, p.stem))
            for p in sorted((run.dir / "figures").glob("*.png"))]
    return section("Figures", "".join(imgs) or "<p>no figures in this run</p>", "figures")


def captioned(img: str, sentence: str) -> str:
    """A figure with the sentence that says what it shows under it."""
    return f"<figure>{img}<figcaption>{esc(sentence)}</figcaption></figure>"


def config_section(run: Run) -> str:
    if run.resolve_error:
        return section("Resolved configuration", f"<p class='fail'>{esc(run.resolve_error)}</p>",
                       "config")
    parts = []
    if run.config is not None:
        parts.append(f"<h3>HIL config {esc(run.config.source)}</h3><pre>"
                     + esc("\n".join(describe(run.cfg, SCHEMA))) + "</pre>")
    sc = run.scenario
    parts.append(f"<h3>scenario {esc(sc.source)}</h3><pre>"
                 + esc("\n".join(describe(sc.data, sc.schema))) + "</pre>")
    note = "<p>resolved again from these files with the run's overrides</p>"
    return section("Resolved configuration", note + "".join(parts), "config")


def timing_section(run: Run) -> str:
    t = run.metrics.get("timing")
    if not t:
        return section("Timing and bus", "<p>simulate: one process, no bus, no cycle timing "
                       f"(wall time {esc(run.metrics.get('wall_time_s'))} s)</p>", "timing")
    stats = [(k, v.get("p50_us"), v.get("p99_us"), v.get("max_us"))
             for k, v in t.items() if isinstance(v, dict) and "p50_us" in v]
    counts = [(k, t.get(k)) for k in ("mode", "transport", "rate_hz", "cycles", "cycles_planned",
                                      "bus_cycles", "deadline_misses", "late_commands",
                                      "commands", "stopped_by", "plant_final_state",
                                      "controller_final_state")]
    body = (table(counts, ("key", "value")) + table(stats, ("[us]", "p50", "p99", "max"))
            + _trace_figures(run))
    return section("Timing and bus", body, "timing")


def _trace_figures(run: Run) -> str:
    if run.trace is None or run.config is None:
        return "<p>no CAN trace</p>"
    frames = read_frames(run.trace)
    times = np.array([m.timestamp for m in frames])
    ids = np.array([m.arbitration_id for m in frames])
    periods, delays = cycle_times_us(times, ids, *protocol_ids(run.config))
    bitrate = run.config.bus.bitrate
    edges, load = bus_load(times, np.array([len(m.data) for m in frames]), bitrate)
    start, what = part(run.config.protocol, "decoder").CYCLE_START
    lockstep = not run.config.timing.realtime
    summary = table([("frames in trace", len(frames)),
                     ("bus load mean [%]", 100 * float(load.mean()) if load.size else None),
                     ("bus load max per window [%]", 100 * float(load.max()) if load.size else None),
                     ("window [s]", BUS_LOAD_WINDOW_S), ("bit rate [bit/s]", bitrate)])
    pace = ("Lockstep runs at its own pace, as fast as the processes go, not at the bus's: a load "
            "above 100 % means the loop ran faster than a real bus at this bit rate could carry "
            "it (frames time-stamped by the hub, not by a wire)." if lockstep else
            "Realtime: the cycles follow the wall clock, so this is the load a real bus at this "
            "bit rate would carry.")
    return (summary + f"<p>{esc(pace)}</p>"
            + captioned(figure_png(lambda ax: _hist(ax, periods, f"{start} period [us]"),
                                   f"{start} period"),
                        f"Time between the starts of consecutive cycles ({what}), from the trace's "
                        "time stamps" + (": lockstep has no fixed period." if lockstep else
                                         f": ideally {1e6 / run.config.timing.rate_hz:g} us."))
            + captioned(figure_png(lambda ax: _hist(ax, delays, f"{start} to command [us]"),
                                   f"{start} to command"),
                        f"Time from the start of each cycle ({what}) to the controller's first "
                        "command frame after it: transport, decoding and the control law.")
            + captioned(figure_png(lambda ax: _load_plot(ax, edges, load), "bus load"),
                        f"Bus load per {BUS_LOAD_WINDOW_S * 1e3:g} ms window: the frames' bits "
                        f"(worst-case stuffing) over the window at {bitrate / 1e3:g} kbit/s. " + pace))


def _hist(ax, x: np.ndarray, label: str) -> None:
    if x.size:
        ax.hist(x, bins=HIST_BINS)
        ax.set_title(f"{label}: n = {x.size}, p50 {np.median(x):.0f}, max {x.max():.0f}",
                     fontsize=9)
    ax.set_xlabel(label)
    ax.set_ylabel("cycles")


def _load_plot(ax, edges: np.ndarray, load: np.ndarray) -> None:
    ax.step(edges, 100 * load, where="post")
    ax.set_xlabel("t from the first frame [s]")
    ax.set_ylabel(f"bus load [%] per {BUS_LOAD_WINDOW_S * 1e3:g} ms")


def integrity_section(run: Run) -> str:
    t = run.metrics.get("timing") or {}
    rejected = sorted((t.get("frames_rejected") or {}).items())
    clamps = sorted((t.get("clamps") or {}).items())
    body = ("<h3>rejected frames</h3>" + (table(rejected, ("receiver.reason", "frames"))
                                          if rejected else "<p>none counted</p>")
            + "<h3>clamps</h3>" + (table(clamps, ("signal", "clamps")) if clamps
                                   else "<p>none</p>"))
    return section("Rejected frames and clamps", body, "integrity")


def events_section(run: Run) -> str:
    """Both processes' events on one time line (wall clock, from the first event)."""
    events = sorted(((e.get("t_wall", 0.0), name.split("_")[0], e) for name in EVENT_FILES
                     for e in read_events(run.dir / name)), key=lambda x: x[0])
    if not events:
        return section("State changes", "<p>no event logs (simulate)</p>", "events")
    t0 = events[0][0]
    shown = ("t_wall", "event", "old", "new", "state", "k")
    rows = [(t - t0, who, e.get("event"), e.get("old", ""), e.get("new", e.get("state", "")),
             e.get("k", ""), json.dumps({k: v for k, v in e.items() if k not in shown}))
            for t, who, e in events]
    return section("State changes", table(rows, ("t [s]", "process", "event", "from", "to",
                                                 "cycle k", "details")), "events")


SECTIONS = (verdict_section, metrics_section, figures_section, timing_section,
            integrity_section, events_section, config_section)


def render(run: Run) -> str:
    """The whole report as one HTML string."""
    m = run.metrics
    kind = "HIL" if run.is_hil else "simulate"
    title = f"smc-hil {kind} run: {m.get('scenario', '?')} / {m.get('controller', '?')}"
    return ("<!DOCTYPE html><html lang='en'><head><meta charset='utf-8'>"
            f"<title>{esc(title)}</title><style>{CSS}</style></head><body>"
            f"<h1>{esc(title)}</h1><p>{esc(run.dir.resolve())}</p>"
            + "".join(s(run) for s in SECTIONS) + "</body></html>\n")


# -- command line ----------------------------------------------------------------------------
EPILOG = """\
examples:
  smc-hil report runs/demo                      # runs/demo/report.html
  smc-hil report runs/sim --out /tmp/sim.html
works for simulate and hil folders (smc-dbc lockstep or realtime, cia402).
"""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.epilog = EPILOG
    parser.add_argument("dir", metavar="DIR", help="a run folder (--out of simulate or hil)")
    parser.add_argument("--out", metavar="FILE", help="HTML file (default DIR/report.html)")


def run(args: argparse.Namespace) -> int:
    report = Run(Path(args.dir))
    out = Path(args.out) if args.out else report.dir / "report.html"
    try:
        out.write_text(render(report))
    except OSError as exc:
        raise UserError(f"--out: cannot write {out}: {exc.strerror or exc}") from None
    print(f"wrote {out}")
    return 0
