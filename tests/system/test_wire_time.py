"""Bit times of classic and FD frames, and check-config's bus load and refusal built on them."""

from __future__ import annotations

import subprocess
import sys

import pytest

from bridge.can import wire_time as wt
from bridge.config.hil_config import load_hil_config
from bridge.hil.check_config import bus_load_line
from smc_hil import CONFIG_DIR
from smc_hil.errors import ConfigError

REALTIME = str(CONFIG_DIR / "realtime.toml")


def test_classic_bits_match_the_can_notes():
    assert (wt.classic_frame_bits(8, False), wt.classic_frame_bits(8)) == (111, 135)
    assert wt.frame_time_s(8, 1_000_000) == pytest.approx(135e-6)


@pytest.mark.parametrize("length, lo_us, hi_us", [(16, 61.2, 71.8), (24, 75.0, 88.8)])
def test_fd_times_match_the_realtime_notes_at_1_and_5_mbit(length, lo_us, hi_us):
    times = [wt.frame_time_s(length, 1e6, True, 5e6, s) * 1e6 for s in (False, True)]
    assert times == pytest.approx([lo_us, hi_us])


def test_fd_crc_grows_above_16_bytes_and_lengths_pad_up():
    assert wt.fd_frame_bits(20, False)[1] - wt.fd_frame_bits(16, False)[1] == 32 + 4 + 1
    assert [wt.fd_length(n) for n in (8, 9, 13, 33)] == [8, 12, 16, 48]


def test_fd_without_bit_rate_switch_is_all_nominal():
    assert wt.frame_time_s(16, 1e6, True) == pytest.approx(sum(wt.fd_frame_bits(16)) / 1e6)


def _cfg(*sets):
    return load_hil_config(REALTIME, list(sets))


def test_bus_load_counts_fd_frames_with_fd_bits():
    classic = bus_load_line(_cfg())
    fd = bus_load_line(_cfg("bus.fd=true", "bus.data_bitrate=5000000"))
    assert "3 frames/cycle" in classic and "333-405 us = 33%" in classic
    assert "2 frames/cycle (HIL_MEAS_FD, HIL_CMD)" in fd and "110-128 us = 11%" in fd


def test_realtime_config_whose_frames_do_not_fit_is_refused():
    with pytest.raises(ConfigError, match=r"timing\.rate_hz: 3000 Hz: the 3 frames of a cycle "
                       r"need 333-405 us at 1000000 bit/s, more than the 333 us period "
                       r"\(allowed: at most 2469 Hz"):
        bus_load_line(_cfg("timing.rate_hz=3000"))
    assert "2 frames/cycle" in bus_load_line(_cfg("timing.rate_hz=3000", "bus.fd=true",
                                                  "bus.data_bitrate=5000000"))
    assert "405%" in bus_load_line(_cfg("timing.rate_hz=10000", "timing.mode=lockstep"))
    # cia402 has its own frames (SYNC + 2 RPDO + 5 TPDO: tests/system/test_cia402_setup.py)
    cia402 = load_hil_config(str(CONFIG_DIR / "cia402-sim.toml"),
                             ["timing.mode=realtime", "timing.rate_hz=3000"])
    with pytest.raises(ConfigError, match=r"the 8 CiA 402 frames of a cycle"):
        bus_load_line(cia402)


def test_check_config_refusal_is_one_line_exit_2():
    proc = subprocess.run([sys.executable, "-m", "smc_hil.cli", "check-config",
                           REALTIME, "--set", "timing.rate_hz=3000"],
                          capture_output=True, text=True)
    assert proc.returncode == 2 and len(proc.stderr.strip().splitlines()) == 1
    assert "more than the 333 us period" in proc.stderr
