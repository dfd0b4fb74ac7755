"""`smc-hil monitor`: decoding (scripted frame transcripts and a real run's trace), the shadow
controller's s1/s2 against the controller's own, lateness, bus load, E2E rejects, the cia402
PDOs, the HTTP endpoint, user errors; and the page in headless Chromium against a running
`hil --monitor` (its latest q1 equals the trace's q1 of that cycle, >= 10 updates/s)."""

from __future__ import annotations

import csv
import json
import math
import os
import re
import signal
import subprocess
import sys
import threading
import time
import urllib.request
from pathlib import Path

import can
import pytest
from fixtures_runs import hil_run  # noqa: F401  (fixture)

from bridge.analysis.monitor import Monitor, Store, make_server, monitor_settings, page_html
from bridge.can import codec as cc
from bridge.can import wire_time
from bridge.can.e2e import COUNTER_MOD
from bridge.config.hil_config import load_hil_config, scenario_overrides
from bridge.config.scenario import load_scenario
from bridge.protocols.base import CYCLE_COLUMNS
from bridge.protocols.cia402 import od
from bridge.protocols.cia402.scaling import Allocation, AxisScaling, SensorScaling
from smc_hil import REPO_ROOT
from smc_hil.cli import main

#: timing-sensitive (wall-clock waits, kills mid-run): `make test` runs it after the parallel
#: phase, alone (pyproject.toml markers)
pytestmark = pytest.mark.serial

PERIOD_S = 1e-3
#: Half a step of the DBC's resolutions: a decoded value is the plant's within this.
HALF_STEP = {"q1": 0.5e-9, "lambda": 1e-7, "u1": 0.5e-4, "u2": 0.5e-4}


def monitor_for(config: str | None = None, overrides=()) -> Monitor:
    cfg = load_hil_config(config, list(overrides))
    m = Monitor(cfg, load_scenario(cfg["run"]["scenario"], scenario_overrides(cfg)))
    m.store.cycles = type(m.store.cycles)(maxlen=100_000)  # keep every row of a test
    return m


def rows_of(m: Monitor) -> list[dict]:
    return [dict(zip(CYCLE_COLUMNS, r)) for r in m.store.cycles]


def meas(k: int) -> dict[str, float]:
    return {"q1": 1e-3 * k, "q1_dot": 0.01, "lambda": 6.0 + 1e-3 * k,
            "echo_code": 0, "echo_counter": (k - 1) % COUNTER_MOD}


def cycle_frames(codec: cc.Codec, k: int, t0: float = 0.0, late_s: float = 0.0,
                 resp_s: float = 2e-4) -> list[can.Message]:
    """The frames of cycle k as a plant and controller send them, stamped on the grid."""
    stamp = t0 + k * PERIOD_S + late_s
    frames = list(codec.reference_encode_pdu(codec.measurement_pdu, meas(k), counter=k))
    frames.append(codec.encode(cc.COMMAND, {"u1": 0.5 + 1e-3 * k, "u2": -0.25}, counter=k))
    for msg, dt in zip(frames, (-1e-5, 0.0, resp_s)):  # the head frame on the grid
        msg.timestamp = stamp + dt
    return frames


def transcript(n: int, **kw) -> list[can.Message]:
    """n cycles from the start, after the plant's RUNNING status at cycle 0 (as hil sends it)."""
    codec = cc.Codec()
    return [running_status(codec)] + [f for k in range(n) for f in cycle_frames(codec, k, **kw)]


def running_status(codec: cc.Codec) -> can.Message:
    return codec.encode(cc.PLANT_STATUS, {"state": codec.state_code(cc.PLANT_STATUS, "RUNNING"),
                                          "cycle_index": 0})


# -- smc-dbc decoding --------------------------------------------------------------------------
def test_cycle_index_unwraps_past_the_counter():
    m = monitor_for()
    m.feed_all(transcript(600))
    rows = rows_of(m)
    assert [r["k"] for r in rows] == list(range(600))
    assert rows[513]["t"] == pytest.approx(0.513, abs=1e-12)
    assert rows[513]["q1"] == pytest.approx(0.513, abs=HALF_STEP["q1"])
    assert rows[513]["u1"] == pytest.approx(1.013, abs=HALF_STEP["u1"])


def test_joining_late_shows_k_t_references_and_s_as_unknown_never_wrong():
    """Issue 22: a monitor joined at cycle 290 knows k modulo 256 only; it once showed k = 34,
    t = 0.034 and the references of that t. Now k and what needs t_k are null, t counts from the
    join, and the measured values are still shown."""
    late = monitor_for()
    late.feed_all(transcript(300)[1 + 3 * 290:])
    rows = rows_of(late)
    assert late.decoder.k_exact is False
    assert [r["k"] for r in rows] == [None] * 10
    assert [round(r["t"], 9) for r in rows[:3]] == [0.0, 0.001, 0.002]  # since the join
    assert {r["q1_ref"] for r in rows} == {r["lambda_ref"] for r in rows} == {None}
    assert {r["s1"] for r in rows} == {r["s2"] for r in rows} == {None}
    assert rows[0]["q1"] == pytest.approx(0.290, abs=HALF_STEP["q1"])  # measured: shown
    assert rows[0]["u1"] == pytest.approx(0.790, abs=HALF_STEP["u1"])  # its command: shown
    start = monitor_for()
    start.feed_all(transcript(3))
    assert start.decoder.k_exact is True and [r["k"] for r in rows_of(start)] == [0, 1, 2]
    assert rows_of(start)[1]["q1_ref"] is not None


def test_corrupted_pdu_is_rejected_counted_and_missing():
    frames = transcript(300)
    frames[1 + 3 * 7 + 1].data[4] ^= 0x10  # cycle 7's head frame (after the status, its extension)
    m = monitor_for()
    m.feed_all(frames)
    ks = [r["k"] for r in rows_of(m)]
    assert 7 not in ks and ks[:7] == list(range(7)) and ks[7:9] == [8, 9]
    assert m.decoder.rejected()["corrupted"] == 1
    assert m.store.windows[-1][2] == 1  # the rejects plot's running total


def test_lateness_against_the_grid_and_command_response():
    frames = transcript(50, resp_s=3e-4)
    for msg in frames[1 + 3 * 20:1 + 3 * 21]:  # after the status frame
        msg.timestamp += 150e-6  # cycle 20 arrives 150 us late
    m = monitor_for("hil_configs/realtime.toml")
    m.feed_all(frames)
    rows = rows_of(m)
    late = [r["late_us"] for r in rows]
    assert late[20] == pytest.approx(150.0, abs=1e-3)
    assert max(abs(v) for i, v in enumerate(late) if i != 20) < 1e-3
    assert all(r["resp_us"] == pytest.approx(300.0, abs=1e-3) for r in rows)


def test_lockstep_has_no_lateness():
    m = monitor_for()
    m.feed_all(transcript(5))
    assert {r["late_us"] for r in rows_of(m)} == {None}


def test_bus_load_is_wire_time_over_elapsed_time():
    m = monitor_for()
    m.feed_all(transcript(400))  # 0.4 s, 3 classic 8-byte frames per 1 ms
    loads = [w[1] for w in m.store.windows]
    expected = 3 * wire_time.frame_time_s(8, 1_000_000) / PERIOD_S
    assert len(loads) == 3  # windows of 0.1 s closed by the frames after them
    assert loads == pytest.approx([expected] * 3, rel=0.02)
    assert m.store.status["rates"]["0x182"] == pytest.approx(1000.0, rel=0.02)


def test_row_waits_for_the_command_of_its_cycle():
    m = monitor_for()
    codec = cc.Codec()
    frames = cycle_frames(codec, 0)
    for msg in frames[:2]:
        m.feed(msg)
    assert rows_of(m) == []  # cycle 0's command not seen yet
    m.feed(frames[2])
    m.idle()
    assert rows_of(m)[0]["u1"] == pytest.approx(0.5, abs=HALF_STEP["u1"])


def test_monitor_decodes_a_hil_trace_and_its_shadow_equals_the_controller(hil_run):
    """The real run's trace.blf: q1, lambda within half a codec step of the plant's outputs
    (result.csv), u1 and s1, s2, q1_ref, lambda_ref as the controller logged them."""
    m = monitor_for(None, ["run.duration_s=0.5"])
    m.feed_all(can.BLFReader(str(hil_run / "trace.blf")))
    rows = {r["k"]: r for r in rows_of(m)}
    with (hil_run / "result.csv").open() as fh:
        result = {round(float(r["time"]) / PERIOD_S): r for r in csv.DictReader(fh)}
    with (hil_run / "controller.csv").open() as fh:
        ctrl = {int(float(r["k"])): r for r in csv.DictReader(fh)}
    assert len(rows) >= 500 and set(rows) <= set(ctrl)
    for k in (0, 1, 137, 256, 499):
        r = rows[k]
        assert r["q1"] == pytest.approx(float(result[k]["q1"]), abs=HALF_STEP["q1"])
        assert r["lambda"] == pytest.approx(float(result[k]["lambda"]), abs=HALF_STEP["lambda"])
        assert r["u1"] == pytest.approx(float(ctrl[k]["u1_cmd"]), abs=HALF_STEP["u1"])
        for name in ("s1", "s2", "q1_ref", "lambda_ref"):
            assert r[name] == float(ctrl[k][name]), (k, name)


# -- cia402 ---------------------------------------------------------------------------------------
def test_cia402_pdos_scaled_by_the_config():
    m = monitor_for("hil_configs/cia402-sim.toml")
    cfg = load_hil_config("hil_configs/cia402-sim.toml")
    c = cfg["cia402"]
    axes = {n: AxisScaling.from_config(c["drives"][n]) for n in ("x", "y")}
    alloc, sensor = Allocation(c["allocation"]["gamma"]), SensorScaling(
        c["sensor"]["counts_per_N"], c["sensor"]["direction"])
    x, v = 0.0123, 0.004
    tau = alloc.forces(1.5, -0.7)

    def frame(cob, data, stamp):
        return can.Message(arbitration_id=cob, data=data, timestamp=stamp, is_extended_id=False)

    frames = []
    for k in range(3):
        stamp = k * PERIOD_S
        frames.append(frame(od.SYNC_COB_ID, bytes([k + 1]), stamp))
        for name, pos in (("x", x), ("y", 0.2 * x)):
            nid = c["drives"][name]["node_id"]
            torque, _ = axes[name].force_to_permille(tau[name])
            frames.append(frame(od.TPDO1_BASE + nid, (0x27).to_bytes(2, "little") +
                                torque.to_bytes(2, "little", signed=True), stamp + 1e-4))
            frames.append(frame(od.TPDO1_BASE + 0x100 + nid,
                                axes[name].position_to_counts(pos).to_bytes(4, "little", signed=True)
                                + axes[name].velocity_to_units(v).to_bytes(4, "little", signed=True),
                                stamp + 1e-4))
            frames.append(frame(od.RPDO1_BASE + nid, (0x0F).to_bytes(2, "little") +
                                torque.to_bytes(2, "little", signed=True), stamp + 4e-4))
        frames.append(frame(od.TPDO1_BASE + c["sensor"]["node_id"],
                            sensor.force_to_counts(6.0).to_bytes(4, "little", signed=True),
                            stamp + 1e-4))
    frames.append(frame(od.TPDO1_BASE + 1, b"\x27", 3e-3))  # a short PDO
    m.feed_all(frames)
    rows = rows_of(m)
    assert [r["k"] for r in rows] == [0, 1]  # row k is complete at SYNC k+1; SYNC 0 releases
    r = rows[1]
    assert r["q1"] == pytest.approx(x, abs=2 * axes["x"].m_per_count)
    assert r["lambda"] == pytest.approx(6.0, abs=1 / c["sensor"]["counts_per_N"])
    assert (r["u1"], r["u2"]) == pytest.approx((1.5, -0.7), abs=0.02)  # per mille of 10 N
    assert r["resp_us"] == pytest.approx(400.0, abs=1e-3)
    assert m.decoder.rejected() == {"short_pdo": 1}


@pytest.fixture(scope="module")
def cia402_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("cia402")
    with pytest.MonkeyPatch.context() as mp:
        mp.chdir(REPO_ROOT)
        main(["hil", "--config", "hil_configs/cia402-sim.toml", "--duration", "0.3",
              "--out", str(out)])  # too short to judge convergence: only its trace is used
    return out


@pytest.mark.slow
def test_cia402_trace_decodes_to_what_master_and_drives_logged(cia402_run):
    """A simulated CiA 402 run's trace: the measurements exactly as the master scaled them
    (controller.csv), u1 of cycle k as the drives applied it over the next period (plant.csv
    row k+1: cyclic synchronous, docs/protocol-cia402.md), s1/s2 as the controller's."""
    m = monitor_for("hil_configs/cia402-sim.toml", ["run.duration_s=0.3"])
    m.feed_all(can.BLFReader(str(cia402_run / "trace.blf")))
    rows = {r["k"]: r for r in rows_of(m)}
    with (cia402_run / "controller.csv").open() as fh:
        ctrl = {int(float(r["k"])): r for r in csv.DictReader(fh)}
    with (cia402_run / "plant.csv").open() as fh:
        plant = {int(float(r["k"])): r for r in csv.DictReader(fh)}
    assert set(ctrl) <= set(rows)
    for k in (1, 150, 298):
        r = rows[k]
        assert (r["q1"], r["lambda"]) == (float(ctrl[k]["q1_meas"]), float(ctrl[k]["lambda_meas"]))
        assert r["u1"] == pytest.approx(float(plant[k + 1]["u1_applied"]), rel=1e-12)
        assert (r["s1"], r["s2"]) == (float(ctrl[k]["s1"]), float(ctrl[k]["s2"]))


# -- the page and its endpoint ------------------------------------------------------------------
def get(url: str) -> tuple[int, str, bytes]:
    with urllib.request.urlopen(url, timeout=5) as r:
        return r.status, r.headers["Content-Type"], r.read()


@pytest.fixture
def served():
    m = monitor_for()
    m.feed_all(transcript(30))
    stop = threading.Event()
    server = make_server(m.store, page_html(monitor_settings({})), 0, 50.0, stop)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    yield m, f"http://127.0.0.1:{server.server_address[1]}"
    stop.set()
    server.shutdown()
    server.server_close()


def test_endpoint_returns_only_new_rows(served):
    m, url = served
    assert server_host(url) == "127.0.0.1"
    status, kind, body = get(url + "/data?c=0&w=0")
    d = json.loads(body)
    assert (status, kind) == (200, "application/json")
    assert d["c"] == 30 and [r[0] for r in d["cycles"]] == list(range(30))
    assert d["latest"]["k"] == 29 and d["latest"]["q1"] == m.store.cycles[-1][2]
    assert json.loads(get(url + "/data?c=25&w=0")[2])["cycles"][0][0] == 25
    assert json.loads(get(url + "/data?c=30&w=0")[2])["cycles"] == []


def events(response, n: int) -> list[tuple[str, dict]]:
    """The first ``n`` server-sent events of a stream: (id, data)."""
    out, fields = [], {}
    for line in response:
        line = line.decode().rstrip("\n")
        if not line:
            out.append((fields["id"], json.loads(fields["data"])))
            fields = {}
            if len(out) == n:
                return out
        else:
            key, _, value = line.partition(": ")
            fields[key] = value
    return out


def test_event_stream_sends_new_rows_and_resumes_after_the_last_event(served):
    m, url = served
    with urllib.request.urlopen(url + "/events?c=0&w=0", timeout=5) as r:
        assert r.headers["Content-Type"] == "text/event-stream"
        first, second = events(r, 2)
        m.store.add_cycle((30, 0.03) + (None,) * 10)
        third = events(r, 1)[0]
        while not third[1]["cycles"]:
            third = events(r, 1)[0]
    assert first[0] == "30,0" and len(first[1]["cycles"]) == 30
    assert second[1]["cycles"] == []  # nothing new
    assert [row[0] for row in third[1]["cycles"]] == [30]
    request = urllib.request.Request(url + "/events?c=0&w=0", headers={"Last-Event-ID": "29,0"})
    with urllib.request.urlopen(request, timeout=5) as r:
        resumed = events(r, 1)[0]
    assert [row[0] for row in resumed[1]["cycles"]] == [29, 30]


def server_host(url: str) -> str:
    return url.split("//")[1].split(":")[0]


def test_page_is_served_and_references_nothing_outside(served):
    _, url = served
    status, kind, body = get(url + "/")
    text = body.decode()
    assert status == 200 and kind.startswith("text/html")
    assert '"refresh_hz": 20.0' in text  # settings inlined
    assert not re.search(r"""(src|href)=["'](?!data:)""", text)
    assert "http://" not in text and "https://" not in text
    with pytest.raises(urllib.error.HTTPError, match="404"):
        get(url + "/other")


def test_store_keeps_the_window():
    store = Store(max_cycles=3, max_windows=2, info={})
    for k in range(5):
        store.add_cycle((k,))
    d = store.since(0, 0)
    assert d["c"] == 5 and d["cycles"] == [[2], [3], [4]]


# -- user errors ----------------------------------------------------------------------------------
@pytest.mark.parametrize("argv, message", [
    (["--port", "70000"], "--port 70000: allowed 0 (pick one) to 65535"),
    ([], "embedded bus channel is empty"),  # the default config's unix bus: hil makes it
    (["--set", "bus.embedded_server=hub"], "embedded bus port is 0"),
    (["--set", "monitor.refresh_hz=5"], "monitor.refresh_hz"),
])
def test_user_errors_are_one_line(argv, message, capsys):
    assert main(["monitor", "--config", "hil_configs/default.toml", *argv]) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1


# -- in a browser, against a running hil --------------------------------------------------------


def wait_for_url(err: Path, proc: subprocess.Popen, timeout_s: float = 120.0) -> str:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        found = re.search(r"live monitor at (http://127\.0\.0\.1:\d+/)", err.read_text())
        if found:
            return found.group(1)
        assert proc.poll() is None, err.read_text()
        time.sleep(0.1)
    raise AssertionError("hil --monitor printed no URL")


def trace_values(trace: Path, k_wanted: int) -> dict:
    """q1 of cycle ``k_wanted`` and u1 of its command, decoded from the trace (k unwrapped)."""
    codec = cc.Codec()
    head, cmd = codec.frame(codec.measurement_pdu).frame_id, codec.frame(cc.COMMAND).frame_id
    k, out = -1, {}
    for msg in can.BLFReader(str(trace)):
        decoded = codec.decode(msg, newest=codec.counter_of(msg))
        if decoded and msg.arbitration_id == head:
            k = k + 1 + (codec.counter_of(msg) - k - 1) % COUNTER_MOD
            if k == k_wanted:
                out["q1"] = decoded[1]["q1"]
        elif decoded and msg.arbitration_id == cmd and "q1" in out and "u1" not in out \
                and codec.counter_of(msg) == k_wanted % COUNTER_MOD:
            out["u1"] = decoded[1]["u1"]
        if len(out) == 2:
            return out
    return out


def assert_stream_resumed(stream_log: list, monitor_log: Path) -> None:
    """The event stream broke at most once, the server logged no exception, and the browser was
    reconnecting (readyState 0, CONNECTING), not given up (2, CLOSED): the page's contract is
    that it reconnects on its own and resumes after the last message it got (Last-Event-ID)."""
    if not stream_log:
        return
    served = monitor_log.read_text(errors="replace")
    assert "Traceback" not in served and "Exception" not in served, served[-4000:]
    assert len(stream_log) == 1 and stream_log[0]["ready_state"] == 0, (stream_log, served[-2000:])


@pytest.mark.slow
def test_page_shows_the_running_hil(browser, tmp_path, bridge_leak_check):
    out, err = tmp_path / "run", tmp_path / "hil.err"
    with err.open("wb") as fh:
        proc = subprocess.Popen([sys.executable, "-m", "smc_hil.cli", "hil", "--monitor",
                                 "--config", "hil_configs/realtime.toml", "--duration", "60",
                                 "--out", str(out)], cwd=REPO_ROOT,
                                stdout=subprocess.DEVNULL, stderr=fh, stdin=subprocess.DEVNULL)
    try:
        url = wait_for_url(err, proc)
        page = browser.new_page(viewport={"width": 1140, "height": 1100})
        errors, requests = [], []
        page.on("console", lambda msg: errors.append(msg.text) if msg.type == "error" else None)
        page.on("pageerror", lambda e: errors.append(str(e)))
        page.on("request", lambda r: requests.append(r.url))
        page.goto(url, wait_until="load")
        page.wait_for_function("document.getElementById('v-u1').dataset.value",
                               timeout=90_000)
        before = page.evaluate("window.monitorUpdates")
        page.wait_for_timeout(2000)
        updates = page.evaluate("window.monitorUpdates") - before
        stream_log = page.evaluate("window.monitorStreamLog")
        page_ks = page.evaluate("cycles.map(r => r[0]).filter(k => k !== null)")
        shown = page.evaluate("Object.fromEntries(['k', 'q1', 'u1'].map(n => [n,"
                              " document.getElementById('v-' + n).dataset.value || null]))")
        page.screenshot(path=str(tmp_path / "monitor.png"), full_page=True)
        page.close()
        assert errors == []
        assert_stream_resumed(stream_log, out / "monitor.log")
        assert all(a < b for a, b in zip(page_ks, page_ks[1:])), "a cycle shown twice or out of order"
        assert {r.split("/events")[0].rstrip("/") for r in requests} == {url.rstrip("/")}
        assert updates >= 20, f"{updates} page updates in 2 s"  # >= 10 Hz
    finally:
        proc.send_signal(signal.SIGTERM)
        proc.wait(120)
    assert (tmp_path / "monitor.png").stat().st_size > 20_000
    decoded = trace_values(out / "trace.blf", int(shown["k"]))
    assert float(shown["q1"]) == pytest.approx(decoded["q1"], abs=HALF_STEP["q1"])
    if shown["u1"] is not None:  # realtime: a command that came after the next cycle is not shown
        assert float(shown["u1"]) == pytest.approx(decoded["u1"], abs=HALF_STEP["u1"])
