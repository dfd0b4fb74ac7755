"""`smc-hil report`: one self-contained HTML file, loaded in a real headless Chromium (Debian's
chromium through Playwright): no console errors, no request but the file itself, the verdict,
figures and key values present; a screenshot is taken."""

import os
import re
import shutil
from pathlib import Path

import pytest
from fixtures_runs import any_run, hil_run, sim_run  # noqa: F401  (fixtures)

from bridge.analysis.export import read_series
from bridge.config.scenario import load_scenario
from bridge.core.goals import evaluate
from smc_hil.cli import main

SECTIONS = ("goals", "metrics", "figures", "timing", "integrity", "events", "config")


def report(run, tmp_path) -> Path:
    out = tmp_path / f"{run.name}.html"
    assert main(["report", str(run), "--out", str(out)]) == 0
    return out




def load(browser, html: Path):
    """Open ``html``; return (page, console errors, page errors, requested URLs)."""
    page = browser.new_page(viewport={"width": 1100, "height": 900})
    errors, requests = [], []
    page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.on("request", lambda r: requests.append(r.url))
    page.goto(html.as_uri(), wait_until="load")
    return page, errors, requests


def test_report_renders_offline_without_errors(browser, any_run, tmp_path):
    html = report(any_run, tmp_path)
    page, errors, requests = load(browser, html)
    assert errors == []
    assert [u for u in requests if not u.startswith("data:")] == [html.as_uri()]
    assert [page.locator(f"section#{s}").count() for s in SECTIONS] == [1] * len(SECTIONS)
    images = page.locator("img")
    assert images.count() >= 3
    widths = page.eval_on_selector_all("img", "els => els.map(e => e.naturalWidth)")
    assert min(widths) > 100  # every embedded PNG decoded
    page.screenshot(path=str(tmp_path / f"{any_run.name}.png"), full_page=True)
    assert (tmp_path / f"{any_run.name}.png").stat().st_size > 10_000
    page.close()


def test_report_has_no_external_reference(any_run, tmp_path):
    text = report(any_run, tmp_path).read_text()
    assert not re.search(r"""(src|href)=["'](?!data:)""", text)
    assert "<script" not in text


def test_verdict_matches_goals_evaluate(browser, any_run, tmp_path):
    page, _, _ = load(browser, report(any_run, tmp_path))
    outcome = evaluate(read_series(any_run / "result.csv"), load_scenario("cartesian"))
    assert page.inner_text("#verdict") == ("CONVERGED" if outcome.converged else "NOT CONVERGED")
    goals = page.inner_text("section#goals")
    assert all(r in goals for r in outcome.reasons)
    page.close()


def test_simulate_report_converged(browser, sim_run, tmp_path):
    page, _, _ = load(browser, report(sim_run, tmp_path))
    assert page.inner_text("#verdict") == "CONVERGED"
    assert "scenario.duration_s = 1.5" in page.inner_text("section#config")
    page.close()


def test_hil_report_shows_timing_bus_and_state_changes(browser, hil_run, tmp_path):
    page, _, _ = load(browser, report(hil_run, tmp_path))
    timing = page.inner_text("section#timing")
    assert re.search(r"frames in trace\s+\d{4}", timing)
    assert [page.locator(f"section#timing img[alt='{a}']").count()
            for a in ("measurement PDU period", "measurement PDU to command", "bus load")] == [1, 1, 1]
    assert "SYNC" not in timing  # smc-dbc has no SYNC (issue 22)
    events = page.inner_text("section#events")
    assert re.search(r"plant\s+state\s+INIT\s+RUNNING", events)
    assert re.search(r"controller\s+state\s+RUNNING\s+FINISHED", events)
    assert "bus.transport = 'embedded'" in page.inner_text("section#config")
    assert "plant.corrupted" in page.inner_text("section#integrity")
    page.close()


def test_readme_screenshot(browser, sim_run, tmp_path):
    """Writes the README's picture of a report (first screen) to tmp; docs/img/report.png is
    a copy of it, refreshed by hand (SMC_HIL_UPDATE_DOCS=1)."""
    page, _, _ = load(browser, report(sim_run, tmp_path))
    shot = tmp_path / "report.png"
    page.screenshot(path=str(shot))
    assert shot.stat().st_size > 10_000
    if os.environ.get("SMC_HIL_UPDATE_DOCS") == "1":
        shutil.copy(shot, Path(__file__).resolve().parents[2] / "docs/img/report.png")
    page.close()


def test_every_figure_has_a_sentence_and_every_metric_a_plain_value(any_run, tmp_path):
    """Issue 22: a sentence under each figure; metrics with unit and meaning, numbers in 6
    significant digits (no 1.6839000000000002), the outcome in words, not raw JSON; lockstep's
    bus load says that the loop is not paced by a bus."""
    text = report(any_run, tmp_path).read_text()
    assert text.count("<img") == text.count("<figcaption>") >= 3
    metrics = text[text.index('<section id="metrics">'):text.index('<section id="figures">')]
    assert "<th>unit</th><th>meaning</th>" in metrics
    assert "<td>final_q1</td><td>" in metrics and "<td>m</td><td>q1 at the end</td>" in metrics
    digits = [re.sub(r"^0+|\.|e.*$", "", re.sub(r"^0\.0*", "", x))
              for x in re.findall(r"\d+\.\d+(?:e[-+]\d+)?", metrics)]
    assert max(map(len, digits)) <= 6, digits  # every float through _fmt: 6 significant digits
    assert "{&quot;" not in metrics and '{"' not in metrics  # no JSON dumped
    assert "outcome: <b>" in metrics
    if "bus load mean" in text:  # the hil run (smc-dbc, lockstep): no SYNC, the pace said
        timing = text[text.index('<section id="timing">'):text.index('<section id="integrity">')]
        assert 'alt="measurement PDU period"' in timing and "SYNC" not in timing
        assert "Lockstep runs at its own pace" in timing
