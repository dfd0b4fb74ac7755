"""`smc-hil hil` when one of its processes dies: it stops the other, keeps the results, says why."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from smc_hil import REPO_ROOT

START_TIMEOUT_S = 60.0


def _pid_of(role: str, out: Path) -> int | None:
    """PID of the `smc-hil <role> ... --out out` child, found through /proc."""
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            argv = (entry / "cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        if role.encode() in argv and str(out).encode() in argv and b"smc_hil.cli" in argv:
            return int(entry.name)
    return None


def _rows(path: Path) -> int:
    return path.read_text().count("\n") if path.is_file() else 0


def test_killed_plant_stops_the_run_with_a_clear_report(tmp_path):
    out = tmp_path / "run"
    # hil gives the surviving controller its watchdog's time (3 cycles of 0.2 s) to hold
    hil = subprocess.Popen([sys.executable, "-m", "smc_hil.cli", "hil", "--duration", "60",
                            "--set", "timing.lockstep_timeout_s=0.2",
                            "--set", "watchdog.measurement_cycles=3",
                            "--out", str(out)], cwd=REPO_ROOT, stdout=subprocess.PIPE,
                           stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + START_TIMEOUT_S
        while _rows(out / "plant.csv") < 50 and time.monotonic() < deadline:
            assert hil.poll() is None, hil.communicate()
            time.sleep(0.05)
        pid = _pid_of("plant", out)
        assert pid is not None
        os.kill(pid, signal.SIGKILL)
        _, err = hil.communicate(timeout=30)
    finally:
        if hil.poll() is None:
            hil.kill()
            hil.wait()
    assert hil.returncode == 1
    assert "smc-hil: plant exited with status -9" in err
    assert json.loads((out / "exit_codes.json").read_text())["plant"] == -9
    # the controller was stopped cleanly, and what ran is collected
    assert json.loads((out / "controller_stats.json").read_text())["cycles"] >= 50
    assert (out / "result.csv").is_file() and (out / "trace.blf").stat().st_size > 0
    assert _pid_of("controller", out) is None
