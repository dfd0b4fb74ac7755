"""Bus faults in real HIL runs (``[faults]``, bridge/can/bus_faults.py): each injected fault is
detected by the receiver's real E2E check as the reason its kind maps to, kind by kind, over
runs with thousands of faults -- both real loops in this process on a virtual bus, realtime
(wall-clock paced) and lockstep; every fault is an event in the side's jsonl and a count in its
stats and in metrics.json's ``timing.faults``; config mistakes are one line.
"""

from __future__ import annotations

import json
import sys
from collections import Counter

import numpy as np
import pytest
from fixtures_bridge import run_loops_in_process

from bridge.can import codec as cc
from bridge.can.bus_faults import PDU_KINDS, FaultPlan, FaultyTransport, flip_bits, pdu_ids_of
from bridge.can.transport import open_transport
from bridge.config.hil_config import load_hil_config
from bridge.hil.run import timing_metrics
from bridge.protocols.smc_dbc.link import DbcPlantLink
from bridge.protocols.smc_dbc.plant_process import PlantLoop
from smc_hil import CONFIG_DIR
from smc_hil.errors import ConfigError

#: serial: timing-sensitive, `make test` runs it after the parallel phase, alone
pytestmark = [pytest.mark.usefixtures("bridge_leak_check"), pytest.mark.serial]

#: Faults on both sides; the window leaves the first and last PDUs clean (the receivers are
#: listening), the guard keeps faults apart (a held PDU is sent after an intact one).
WINDOW = ["faults.seed=7", "faults.from_cycle=20", "faults.guard_cycles=3",
          "faults.delay_cycles=2", "faults.burst_cycles=3", "faults.babble_frames=2"]
REALTIME_RATES = ["faults.drop_rate=0.08", "faults.corrupt_rate=0.08",
                  "faults.duplicate_rate=0.08", "faults.delay_rate=0.05",
                  "faults.reorder_rate=0.05", "faults.burst_rate=0.03", "faults.babble_rate=0.3"]
#: Lockstep: a lost cycle costs a timeout, so few of those, many duplicates and babbles; one
#: side at a time (a late command -- the answer to a reordered measurement -- that is also
#: duplicated would be stale twice: faults of the two sides compound).
LOCKSTEP_RATES = ["faults.drop_rate=0.01", "faults.corrupt_rate=0.01",
                  "faults.duplicate_rate=0.15", "faults.delay_rate=0.01",
                  "faults.reorder_rate=0.01", "faults.burst_rate=0.01",
                  "faults.babble_rate=0.9"]
NO_WATCHDOG = ["watchdog.command_cycles=100000", "watchdog.measurement_cycles=100000"]


def _run(tmp_path, channel: str, mode: str, duration_s: float, rates: list[str],
         sides: str = "both") -> dict:
    n = round(duration_s * 1000)
    cfg = load_hil_config(None, ["bus.transport=virtual", f"bus.channel={channel}",
                                 f"timing.mode={mode}", "timing.lockstep_timeout_s=0.25",
                                 *NO_WATCHDOG, *WINDOW, f"faults.sides={sides}",
                                 f"faults.until_cycle={n - 60}", *rates],
                          duration_s)
    assert run_loops_in_process(tmp_path, cfg, PlantLoop, DbcPlantLink) == (0, 0)
    stats = {side: json.loads((tmp_path / f"{side}_stats.json").read_text())
             for side in ("plant", "controller")}
    events = {side: Counter(e["fault"] for e in map(json.loads, (tmp_path / f"{side}_events.jsonl")
                                                    .read_text().splitlines())
                            if e["event"] == "fault")
              for side in ("plant", "controller")}
    return {"cfg": cfg, "stats": stats, "events": events, "out": tmp_path}


#: Realtime: the sides must stay within this many cycles of each other [ms at 1 kHz], inside
#: the clean tail of 60 cycles and the 8-bit counter's half window (a longer stall of the
#: machine makes in-order frames look stale, and the last ones arrive after the plant ended).
MAX_LAG_MS = 50.0


@pytest.fixture(scope="module", params=[1.0, 0.7], ids=["phase1", "phase0.7"])
def realtime_run(request, tmp_path_factory, fine_switching):
    """Realtime with u_k from t_k+1 and from t_k + 0.7 T (timing.actuation_phase)."""
    run = _run(tmp_path_factory.mktemp("rt"), f"faults_rt{request.param}", "realtime", 3.0,
               [*REALTIME_RATES, f"timing.actuation_phase={request.param}"])
    plant = run["stats"]["plant"]
    lag_ms = max(plant["round_trip"]["max_us"] or 0.0, plant["lateness"]["max_us"] or 0.0) / 1e3
    if lag_ms > MAX_LAG_MS:
        pytest.skip(f"the machine stalled the run for {lag_ms:.0f} ms (> {MAX_LAG_MS} cycles): "
                    "no E2E counter can tell then")
    return run


@pytest.fixture(scope="module", params=["plant", "controller"])
def lockstep_run(request, tmp_path_factory):
    side = request.param
    return _run(tmp_path_factory.mktemp(f"ls_{side}"), f"faults_ls_{side}", "lockstep", 0.7,
                LOCKSTEP_RATES, sides=side)


@pytest.fixture(scope="module")
def fine_switching():
    """Both loops share one interpreter: hand the GIL over every 0.1 ms, not every 5 ms."""
    old = sys.getswitchinterval()
    sys.setswitchinterval(1e-4)
    yield
    sys.setswitchinterval(old)


def _sides(run):
    """(sender's injected counts, sender's fault stats, receiver's rejects) for both
    directions: the plant's faults reach the controller and the other way round (a side
    without faults: None, None, rejects)."""
    st = run["stats"]
    return [((st[tx]["faults"] or {}).get("injected"), st[tx]["faults"], st[rx]["frames_rejected"])
            for tx, rx in (("plant", "controller"), ("controller", "plant"))]


# -- detected == injected, kind by kind -----------------------------------------------------
#: Faults per PDU sent, at the least, with REALTIME_RATES: babble alone is drawn for 0.3 of the
#: PDUs of the window (the window is all but the clean tail); the PDU faults add more.
MIN_FAULTS_PER_PDU = 0.25


def test_realtime_thousands_of_faults_each_detected_as_its_kind(realtime_run):
    """The draws are seeded per PDU, so the count of faults follows the PDUs sent: a loaded
    machine that skipped cycles sent fewer. The claim is per PDU, and thousands of them."""
    total, pdus = 0, 0
    for inj, faults, rej in _sides(realtime_run):
        assert rej["corrupted"] == inj["corrupt"]
        assert rej["repeated"] == inj["duplicate"]
        assert rej["stale"] == inj["delay"] + inj["reorder"] - faults["undelivered"]
        assert rej["unknown"] == faults["babble_frames"] == 2 * inj["babble"]
        assert rej["out_of_sequence"] == rej["incomplete"] == 0  # windowed check, whole PDUs
        assert min(inj.values()) > 0
        total += sum(inj.values())
        pdus += faults["pdus"]
    assert pdus > 2000, f"only {pdus} PDUs sent in a 3 s run at 1 kHz"
    assert total > MIN_FAULTS_PER_PDU * pdus, (total, pdus)


def test_realtime_lost_measurements_are_the_controllers_missing_cycles(realtime_run):
    """Drops and bursts are not E2E-detectable by design: they show as cycles the controller
    never received, with every other PDU that did not arrive intact (and, among its missing
    cycles, those the plant skipped on deadline misses)."""
    st = realtime_run["stats"]
    inj, faults = st["plant"]["faults"]["injected"], st["plant"]["faults"]
    never_intact = faults["pdus_lost"] + inj["corrupt"] + inj["delay"] + inj["reorder"]
    assert faults["pdus_lost"] == inj["drop"] + 3 * inj["burst"]
    assert st["controller"]["cycles"] == faults["pdus"] - never_intact
    assert st["controller"]["cycles_missing"] >= never_intact


def test_lockstep_measurement_faults_each_detected_as_its_kind(lockstep_run):
    """Lockstep, plant side: the controller expects the next cycle, so the first PDU after one
    that never arrived intact is out of sequence (the receiver re-synchronises on it); a
    reordered PDU is still the one it expects (accepted late, between two out-of-sequence ones),
    and the late command answering it is stale at the plant, which expects its own cycle's."""
    if lockstep_run["stats"]["plant"]["faults"] is None:
        pytest.skip("the controller side's run")
    (inj, faults, rej), (_none, _nf, p_rej) = _sides(lockstep_run)
    assert rej["corrupted"] == inj["corrupt"]
    assert rej["repeated"] == inj["duplicate"]
    assert rej["unknown"] == faults["babble_frames"] == 2 * inj["babble"]
    assert rej["stale"] == inj["delay"]
    assert rej["out_of_sequence"] == (inj["drop"] + inj["burst"] + inj["corrupt"]
                                      + inj["delay"] + 2 * inj["reorder"])
    assert {r: n for r, n in p_rej.items() if n} == {"stale": inj["reorder"]}
    assert min(inj.values()) > 0 and sum(inj.values()) > 500


def test_lockstep_command_faults_each_detected_as_its_kind(lockstep_run):
    """Lockstep, controller side: the plant expects its own cycle's counter; a dropped command
    is a cycle without one (not an E2E reject)."""
    if lockstep_run["stats"]["controller"]["faults"] is None:
        pytest.skip("the plant side's run")
    (_none, _nf, c_rej), (inj, faults, rej) = _sides(lockstep_run)
    assert rej["corrupted"] == inj["corrupt"]
    assert rej["repeated"] == inj["duplicate"]
    assert rej["unknown"] == faults["babble_frames"] == 2 * inj["babble"]
    assert rej["stale"] == inj["delay"] + inj["reorder"]
    assert rej["out_of_sequence"] == rej["incomplete"] == 0
    assert not any(c_rej.values())
    assert min(inj.values()) > 0 and sum(inj.values()) > 500


# -- every fault logged and counted ---------------------------------------------------------
def test_every_fault_is_an_event_and_a_count(lockstep_run):
    for side in ("plant", "controller"):
        injected = (lockstep_run["stats"][side]["faults"] or {"injected": {}})["injected"]
        assert lockstep_run["events"][side] == Counter({k: n for k, n in injected.items() if n})


def test_metrics_carry_faults_next_to_frames_rejected(lockstep_run):
    timing = timing_metrics(lockstep_run["out"], lockstep_run["cfg"])["timing"]
    st = lockstep_run["stats"]
    assert timing["faults"] == {f"{side}.{k}": n for side in ("plant", "controller")
                                for k, n in (st[side]["faults"] or {"injected": {}})["injected"]
                                .items()}
    assert timing["faults"] and sum(timing["frames_rejected"].values()) > 500


# -- one kind at a time, scripted -----------------------------------------------------------
#: Fault kind -> what a receiver (windowed check) counts for it, over PDUS command PDUs.
SCRIPTED = {"drop": {}, "burst": {}, "corrupt": {"corrupted": 1}, "duplicate": {"repeated": 1},
            "delay": {"stale": 1}, "reorder": {"stale": 1}}
PDUS = 40


@pytest.mark.parametrize("kind", [*SCRIPTED, "babble"])
def test_one_kind_at_a_time(kind, virtual_bus_cfg):
    rates = tuple(1.0 if k == kind else 0.0 for k in PDU_KINDS)
    plan = FaultPlan(seed=1, sides=("controller",), rates=rates, guard_cycles=3,
                     delay_cycles=2, burst_cycles=2, babble_rate=float(kind == "babble"),
                     babble_frames=3)
    tx_codec, rx_codec = cc.Codec(), cc.Codec()
    with open_transport(virtual_bus_cfg) as rx, \
            FaultyTransport(open_transport(virtual_bus_cfg), plan, "controller",
                            pdu_ids_of(tx_codec, "controller")) as tx:
        for k in range(PDUS):
            tx.send(tx_codec.encode(cc.COMMAND, {"u1": 0.1 * k, "u2": 1.0}, counter=k))
        accepted = []
        while (msg := rx.recv(0.5)) is not None:
            if rx_codec.decode(msg, newest=PDUS - 1) is not None:
                accepted.append(rx_codec.counter_of(msg))
        injected = tx.stats()["injected"]
    n = injected[kind]
    assert n == {"burst": 8, "babble": PDUS}.get(kind, 10)  # a fault, then 3 clean PDUs
    expected = {r: c * n for r, c in SCRIPTED.get(kind, {}).items()}
    if kind == "babble":
        expected = {"unknown": 3 * n}
    assert {r: c for r, c in rx_codec.rejected().items() if c} == expected
    lost = {"burst": 2 * n, "duplicate": 0, "babble": 0}.get(kind, n)  # cycles never intact
    assert len(accepted) == PDUS - lost and tx.stats()["undelivered"] == 0


def test_latency_delays_every_measurement_pdu_in_order(virtual_bus_cfg):
    """``latency_cycles``: a transport delay, not a fault -- PDU j leaves with PDU j + N, in
    order, extension and head together, so the receiver rejects nothing."""
    plan = FaultPlan(seed=1, sides=("plant",), rates=(0.0,) * len(PDU_KINDS), latency_cycles=2)
    tx_codec, rx_codec = cc.Codec(), cc.Codec()
    pdu = tx_codec.measurement_pdu
    with open_transport(virtual_bus_cfg) as rx, \
            FaultyTransport(open_transport(virtual_bus_cfg), plan, "plant",
                            pdu_ids_of(tx_codec, "plant")) as tx:
        arrived = []
        for k in range(10):
            for msg in tx_codec.encode_pdu(pdu, {"q1": 1e-3 * k}, counter=k):
                tx.send(msg)
            while (msg := rx.recv(0.05)) is not None:
                if rx_codec.decode(msg) is not None:
                    arrived.append((k, rx_codec.counter_of(msg)))
        assert tx.stats()["in_transport_delay"] == 2
    assert arrived == [(k, k - 2) for k in range(2, 10)]
    assert not any(rx_codec.rejected().values())


def test_flip_bits_flips_distinct_bits_and_keeps_the_fault_channels_draw():
    rng, data = np.random.default_rng(3), bytearray(16)
    for n in (1, 2, 3):
        bits = flip_bits(data := bytearray(16), rng, n)
        assert len(set(bits)) == n and sum(bin(b).count("1") for b in data) == n
    # the sweep's FaultChannel draws one integer per flipped frame, as before the refactoring
    a, b = np.random.default_rng(5), np.random.default_rng(5)
    flip_bits(bytearray(8), a)
    assert a.integers(1 << 30) == (b.integers(64), b.integers(1 << 30))[1]


# -- configuration mistakes: one line ---------------------------------------------------------
@pytest.mark.parametrize("items, match", [
    (["faults.drop_rate=0.6", "faults.duplicate_rate=0.6"], r"faults: the rates .* add up to 1.2"),
    (["faults.babble_id=0x100"], r"faults.babble_id: value 0x100 is a frame of the DBC"),
    (["faults.delay_cycles=128"], r"faults.delay_cycles: value 128 is above 127"),
    (["faults.corrupt_bits=4"], r"faults.corrupt_bits: value 4 is above 3"),
    (["faults.sides=bus"], r"faults.sides: value 'bus' is not allowed"),
    (["faults.sides=controller", "faults.latency_cycles=1"],
     r"faults.latency_cycles: value 1 with faults.sides = 'controller'"),
])
def test_config_mistakes_are_one_line(items, match):
    with pytest.raises(ConfigError, match=match) as err:
        load_hil_config(None, ["faults.seed=1", "faults.sides=both", *items])
    assert "\n" not in str(err.value)


def test_faults_need_the_smc_dbc_protocol():
    with pytest.raises(ConfigError, match=r"faults: a \[faults\] table with bus.protocol = "
                                          r"'cia402'.*smc-dbc"):
        load_hil_config(CONFIG_DIR / "cia402-sim.toml", ["faults.seed=1", "faults.sides=both"])
