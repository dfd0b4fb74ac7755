"""Every invalid CiA 402 config gives its precise error: file, key, value and what is allowed."""

from __future__ import annotations

import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import canopen
import pytest
from cia402_helpers import ROOT, SIM_CONFIG, run_link

from bridge.can.bus_config import BusConfig
from bridge.can.transport import hardware_kwargs, is_real_bus
from bridge.config.hil_config import load_hil_config
from bridge.protocols.cia402 import od
from bridge.protocols.cia402.link import Cia402PlantLink
from smc_hil.errors import ConfigError, UserError

TEXT = SIM_CONFIG.read_text()
REAL_BUS = ('transport = "embedded"', 'transport = "socketcan"'), \
           ('channel = ""', 'channel = "can0"')
SAFETY = TEXT[TEXT.index("\n[safety]\n"):]
NODE_RULE = "(allowed: a node-ID different from every other node)"


def variant(tmp_path: Path, *replacements) -> Path:
    text = TEXT
    for old, new in replacements:
        assert old in text, old
        text = text.replace(old, new, 1)
    path = tmp_path / "bad.toml"
    path.write_text(text)
    return path


CASES = {
    "mode": ((('mode = "cyclic_synchronous_torque"', 'mode = "torque"'),),
             "cia402.mode: value 'torque' is not allowed (allowed: cyclic_synchronous_torque, "
             "profile_torque)"),
    "abort option": ((("abort_connection_option = 3", "abort_connection_option = 5"),),
                     "cia402.abort_connection_option: value 5 is not allowed (allowed: 0, 1, 2, 3)"),
    "same node id": ((("[cia402.drives.y]\nnode_id = 2", "[cia402.drives.y]\nnode_id = 1"),),
                     f"cia402.drives.y.node_id: value 1 is also drives.x.node_id {NODE_RULE}"),
    "sensor on a drive id": ((("node_id = 3", "node_id = 2"),),
                             f"cia402.sensor.node_id: value 2 is a drive's node-ID {NODE_RULE}"),
    "node id range": ((("[cia402.drives.x]\nnode_id = 1", "[cia402.drives.x]\nnode_id = 128"),),
                      "cia402.drives.x.node_id: value 128 is above 127 (allowed: int >= 1 <= 127)"),
    "heartbeat timeout": ((("heartbeat_timeout_s = 0.5", "heartbeat_timeout_s = 0.05"),),
                          "cia402.heartbeat_timeout_s: value 0.05 is not above heartbeat_ms "
                          "(allowed: a timeout longer than the heartbeat period)"),
    "master node id": ((("master_node_id = 127", "master_node_id = 3"),),
                       "cia402.master_node_id: value 3 is also a drive's or the sensor's node-ID "
                       f"{NODE_RULE}"),
    "master heartbeat timeout": ((("master_heartbeat_timeout_ms = 500", "master_heartbeat_timeout_ms = 50"),),
                                 "cia402.master_heartbeat_timeout_ms: value 50 is not above "
                                 "master_heartbeat_ms (allowed: a timeout longer than the heartbeat period)"),
    "quick stop option": ((("quick_stop_option_code = 6", "quick_stop_option_code = 3"),),
                          "cia402.quick_stop_option_code: value 3 is not allowed (allowed: 0, 1, 2, 5, 6)"),
    "measurement source": ((('q1 = "x.position"', 'q1 = "x.pos"'),),
                           "cia402.measurements.q1: value 'x.pos' is not allowed (allowed: "
                           "x.position, x.velocity, x.torque, y.position, y.velocity, y.torque, "
                           "sensor.force, allocation.u1, allocation.u2)"),
    "zero rated torque": ((("rated_torque_Nm = 0.032 ", "rated_torque_Nm = 0.0 "),),
                          "cia402.drives.x.rated_torque_Nm: value 0.0 is not above 0.0 "
                          "(allowed: float > 0.0 [N m])"),
    "unknown axis key": ((("gear_ratio = 1.0\nlead_m", "gear = 1.0\ngear_ratio = 1.0\nlead_m"),),
                         "cia402.drives.x.gear: unknown key (allowed: counts_per_rev, direction, "
                         "eds, gear_ratio, lead_m, node_id, rated_torque_Nm, velocity_factor, "
                         "write_rated_torque)"),
    "direction": ((("direction = 1\n\n[cia402.drives.y]", "direction = 2\n\n[cia402.drives.y]"),),
                  "cia402.drives.x.direction: value 2 is not allowed (allowed: 1, -1)"),
    "sensor mode": ((('mode = "tpdo"', 'mode = "udp"'),),
                    "cia402.sensor.mode: value 'udp' is not allowed (allowed: tpdo, frame)"),
    "real bus without safety": ((*REAL_BUS, (SAFETY, "")),
                                "safety: missing table: bus socketcan 'can0' is a real bus, explicit "
                                "limits are required (allowed: max_abs_u1_N, max_abs_u2_N, "
                                "max_rate_u1_N_per_s, max_rate_u2_N_per_s, q1_min_m, q1_max_m)"),
    "real bus, a limit missing": ((*REAL_BUS, ("max_rate_u2_N_per_s = 5000.0\n", "")),
                                  "safety.max_rate_u2_N_per_s: missing key (allowed: float > 0.0 [N/s])"),
    "position window": ((("q1_max_m = 5.0", "q1_max_m = -1.0"),),
                        "safety.q1_max_m: value -1.0 is not above q1_min_m (allowed: q1_max_m > q1_min_m)"),
    "bcm off socketcan": ((("max_missed_cycles = 3\n", 'max_missed_cycles = 3\nsync_producer = "bcm"\n'),),
                          "cia402.sync_producer: value 'bcm' needs bus.transport = \"socketcan\" and "
                          "timing.mode = \"realtime\" (the kernel's broadcast manager paces the "
                          "SYNCs) (allowed: loop, or bcm on a realtime socketcan bus)"),
    "tpdo read before a kernel's SYNC": ((*REAL_BUS, ('mode = "lockstep"', 'mode = "realtime"'),
                                         ("max_missed_cycles = 3\n", 'max_missed_cycles = 3\n'
                                          'sync_producer = "bcm"\ntpdo_read = "before_sync"\n')),
                                        "cia402.tpdo_read: value 'before_sync' needs the SYNCs from "
                                        "the master's loop (sync_producer = \"bcm\": the kernel sends "
                                        "them) (allowed: on_arrival with bcm)"),
    "tpdo read": ((("max_missed_cycles = 3\n", 'max_missed_cycles = 3\ntpdo_read = "late"\n'),),
                  "cia402.tpdo_read: value 'late' is not allowed (allowed: on_arrival, before_sync)"),
    "sync counter 1": ((("sync_counter_overflow = 240", "sync_counter_overflow = 1"),),
                       "cia402.sync_counter_overflow: value 1 is reserved (CiA 301) "
                       "(allowed: 0 (no counter) or 2..240)"),
    "negative limit": ((("max_abs_u1_N = 20.0", "max_abs_u1_N = -20.0"),),
                       "safety.max_abs_u1_N: value -20.0 is below 0.0 (allowed: float > 0.0 [N])"),
}


@pytest.mark.parametrize("name", list(CASES))
def test_invalid_config_gives_its_precise_error(tmp_path, name):
    replacements, message = CASES[name]
    path = variant(tmp_path, *replacements)
    with pytest.raises(ConfigError) as err:
        load_hil_config(path)
    assert str(err.value) == f"{path}: {message}"


def test_protocol_cia402_needs_its_table(tmp_path):
    path = variant(tmp_path, (TEXT[TEXT.index("\n[cia402]\n"):TEXT.index("\n[safety]\n")], ""))
    with pytest.raises(ConfigError) as err:
        load_hil_config(path)
    assert str(err.value).startswith(f"{path}: cia402: missing table: bus.protocol is 'cia402' "
                                     "(allowed: mode, abort_connection_option,")


def test_vcan_is_not_a_real_bus(tmp_path):
    path = variant(tmp_path, REAL_BUS[0], ('channel = ""', 'channel = "vcan0"'), (SAFETY, ""))
    assert "safety" not in load_hil_config(path)


@pytest.mark.parametrize("example", sorted((ROOT / "hil_configs" / "examples").glob("*.toml")))
def test_examples_load(example):
    cfg = load_hil_config(example)
    assert is_real_bus(BusConfig.from_table(cfg["bus"]))  # every example is a rig: explicit limits
    assert set(cfg["safety"]) >= {"max_abs_u1_N", "q1_max_m"}


def test_check_config_exits_2_with_one_line(tmp_path):
    path = variant(tmp_path, *REAL_BUS, (SAFETY, ""))
    proc = subprocess.run([sys.executable, "-m", "smc_hil.cli", "check-config", str(path)],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2
    assert proc.stderr.strip().splitlines() == [f"smc-hil: {path}: " + CASES["real bus without safety"][1]]


def test_relative_eds_is_resolved_from_the_config_folder(tmp_path, monkeypatch):
    rig = tmp_path / "rig"
    (rig / "drives").mkdir(parents=True)
    canopen.export_od(od.drive_od(1), str(rig / "drives" / "x.eds"), doc_type="eds")
    text = TEXT.replace("[cia402.drives.x]\nnode_id = 1\n", '[cia402.drives.x]\nnode_id = 1\neds = "drives/x.eds"\n')
    (rig / "cell.toml").write_text(text)
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    monkeypatch.chdir(elsewhere)  # the EDS is not under the working directory
    cfg = load_hil_config("../rig/cell.toml", ["bus.transport=virtual", "bus.channel=eds-cwd"])
    assert cfg["cia402"]["drives"]["x"]["eds"] == str(rig / "drives" / "x.eds")
    stats, cell, plant, served = run_link(cfg, cycles=20)  # the master's node x uses that EDS
    assert stats["stop_reason"] is None and served == 20


def test_missing_eds_is_a_one_line_user_error(tmp_path):
    path = variant(tmp_path, ("[cia402.drives.x]\nnode_id = 1\n", '[cia402.drives.x]\nnode_id = 1\neds = "nope.eds"\n'))
    cfg = load_hil_config(path, ["bus.transport=virtual", "bus.channel=eds-missing"])
    link = Cia402PlantLink(cfg, ("q1", "q1_dot", "lambda", "u2"), ("u1", "u2"))
    with pytest.raises(UserError) as err:
        link.open()
    link.close()
    assert str(err.value) == (f"cia402.drives.x.eds: EDS file {tmp_path / 'nope.eds'} does not exist "
                              "(a relative path is taken from the config file's folder)")


HARDWARE_BUS = ('transport = "embedded"', 'transport = "pcan"'), ('channel = ""', 'channel = "PCAN_USBBUS1"')


def test_a_hardware_interface_is_a_real_bus(tmp_path):
    path = variant(tmp_path, *HARDWARE_BUS, (SAFETY, ""))
    with pytest.raises(ConfigError) as err:
        load_hil_config(path)
    assert str(err.value).startswith(f"{path}: safety: missing table: bus pcan 'PCAN_USBBUS1' is a real bus")


@pytest.mark.parametrize("replacements,message", [
    ((('transport = "embedded"', 'transport = "kvaser"'), ('channel = ""', 'channel = "smc_hil"')),
     "bus.channel: value 'smc_hil' is not a channel index of kvaser (allowed: an integer in a string, e.g. \"0\")"),
    ((*HARDWARE_BUS, ("fd = false", "fd = true")),
     "bus.fd: value True: CAN FD over pcan is not supported here (allowed: false, or one of kvaser, ixxat, vector)"),
    ((('transport = "embedded"', 'transport = "peak"'),),
     "bus.transport: value 'peak' is not allowed (allowed: socketcan, embedded, virtual, pcan, kvaser, "
     "ixxat, vector, slcan, gs_usb)"),
])
def test_hardware_bus_errors_name_key_and_value(tmp_path, replacements, message):
    path = variant(tmp_path, *replacements)
    with pytest.raises(ConfigError) as err:
        load_hil_config(path)
    assert str(err.value) == f"{path}: {message}"


def test_hardware_kwargs_come_from_the_config():
    bus = BusConfig("kvaser", "1", bitrate=500_000, data_bitrate=2_000_000, fd=True)
    assert hardware_kwargs("kvaser", bus) == {"interface": "kvaser", "channel": 1, "bitrate": 500_000,
                                              "fd": True, "data_bitrate": 2_000_000}
    assert hardware_kwargs("pcan", replace(bus, transport="pcan", channel="PCAN_USBBUS1",
                                           fd=False)) == \
        {"interface": "pcan", "channel": "PCAN_USBBUS1", "bitrate": 500_000}


@pytest.mark.parametrize("example,interface,install", [
    ("pcan-usb.toml", "pcan", "PEAK's PCAN-Basic"), ("kvaser-usb.toml", "kvaser", "Kvaser CANlib")])
def test_absent_driver_is_one_line_naming_interface_and_what_to_install(tmp_path, example, interface,
                                                                        install):
    # No vendor driver on this machine: opening fails with a one-line UserError, exit 2 in the CLI.
    proc = subprocess.run([sys.executable, "-m", "smc_hil.cli", "controller", "--config",
                           str(ROOT / "hil_configs" / "examples" / example), "--out", str(tmp_path)],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2
    lines = [line for line in proc.stderr.splitlines() if line.startswith("smc-hil:")]
    assert len(lines) == 1
    assert lines[-1].startswith(f"smc-hil: cannot open {interface} bus ")
    assert f"(install {install}" in lines[-1]
    assert "Traceback" not in proc.stderr


@pytest.mark.parametrize("command,taught", [
    ("hil", ["hil_configs/cia402-sim.toml", "hil_configs/examples/pcan-usb.toml", "result.csv", "trace.blf"]),
    ("check-config", ["hil_configs/examples/can0.toml", "exit 2"]),
    ("cia402-sim", ["cia402-sim.toml", "plant_stats.json", "0x6007"]),
    ("plant", ["realtime.toml", "plant.csv"]),
    ("controller", ["dry_run=true", "controller_stats.json"]),
])
def test_help_epilogs_teach_configs_examples_and_outputs(command, taught):
    proc = subprocess.run([sys.executable, "-m", "smc_hil.cli", command, "--help"],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0
    assert "  smc-hil " + command + " " in proc.stdout.split("\nexamples")[1]
    for text in taught:
        assert text in proc.stdout, text
