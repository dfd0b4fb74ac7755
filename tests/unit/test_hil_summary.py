"""``hil``'s printed summary says what metrics.json says (issue 22, items 7 and 13)."""

import json

from bridge.hil.run import print_summary

CIA402_TIMING = {
    "mode": "realtime", "transport": "embedded", "protocol": "cia402", "cycles": 5001,
    "deadline_misses_by_side": {"controller": 38}, "cycles_by_side": {"controller": 5012},
    "lateness_us": None, "round_trip_us": None,
    "cia402_sync": {"syncs": 5004, "sync_lateness_us": {"p99_us": 311.2},
                    "round_trip_us": {"p50_us": 436.4, "p99_us": 905.1}},
}


def _summary(tmp_path, capsys, metrics: dict) -> str:
    (tmp_path / "metrics.json").write_text(json.dumps(metrics))
    print_summary(tmp_path)
    return capsys.readouterr().out


def test_cia402_summary_shows_the_masters_round_trip_and_names_each_count(tmp_path, capsys):
    out = _summary(tmp_path, capsys, {"controller": "suboptimal", "timing": CIA402_TIMING})
    assert "round trip (SYNC to last TPDO) p50/p99 436 us/905 us" in out
    assert "SYNC lateness p99 311 us" in out
    assert "5001 control cycles (realtime, embedded; 5004 SYNCs with the state walks)" in out
    assert "deadline misses controller 38 of 5012 deadlines" in out
    assert "-/-" not in out


def test_smc_dbc_summary_keeps_the_plants_lateness_and_round_trip(tmp_path, capsys):
    timing = {"mode": "realtime", "transport": "embedded", "protocol": "smc-dbc", "cycles": 1000,
              "deadline_misses_by_side": {"plant": 2}, "cycles_by_side": {"plant": 1000},
              "lateness_us": {"p99_us": 3.04}, "round_trip_us": {"p50_us": 483.0, "p99_us": 653.0}}
    out = _summary(tmp_path, capsys, {"controller": "pid", "vm_conditions_ok": True,
                                      "timing": timing})
    assert "lateness p99 3 us, round trip p50/p99 483 us/653 us" in out
    assert "1000 control cycles (realtime, embedded)," in out
    assert "vm_conditions_ok" not in out  # a PID run: the V_M conditions mean nothing
