"""The unzipped FMU (``/tmp/smc_fmu_<ns>_<pid>_*``) never outlives its FmuPlant: not on a load
error, not when the plant is never closed, and not even when its process is killed."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import zipfile
from pathlib import Path

import pytest
from fixtures_fmu import unzip_dirs

from bridge.plant.fmu_plant import FmuPlant, PlantError, sweep_orphans, unzip_prefix

REPO = Path(__file__).resolve().parents[2]


def run_child(code: str) -> subprocess.Popen:
    """A Python child that builds a plant, prints its unzip dir, then runs ``code``."""
    script = textwrap.dedent("""
        import sys
        from bridge.plant.fmu_plant import FmuPlant
        plant = FmuPlant("FrictionDrive1D", "2.0")
        plant.initialize()
        print(plant._unzip, flush=True)
    """) + textwrap.dedent(code)
    return subprocess.Popen([sys.executable, "-c", script], cwd=REPO, stdout=subprocess.PIPE,
                            stdin=subprocess.PIPE, text=True)


def test_load_error_after_extraction_removes_the_directory(tmp_path, built_fmus) -> None:
    broken = tmp_path / "no_binary.fmu"   # extracts fine, then the library cannot be loaded
    with zipfile.ZipFile(built_fmus["FrictionDrive1D", "2.0"]) as src, \
            zipfile.ZipFile(broken, "w") as dst:
        for item in src.infolist():
            if not item.filename.startswith("binaries/"):
                dst.writestr(item, src.read(item))
    before = unzip_dirs()
    with pytest.raises(PlantError, match="cannot load the FMU"):
        FmuPlant("FrictionDrive1D", "2.0", fmu_path=broken)
    assert unzip_dirs() == before


def test_unclosed_plant_is_removed_at_interpreter_exit() -> None:
    child = run_child("sys.exit(0)   # no close(): the finalizer runs at exit\n")
    out, _ = child.communicate(timeout=60)
    assert child.returncode == 0
    unzip = Path(out.strip())
    assert unzip.name.startswith(unzip_prefix(child.pid)) and not unzip.exists()


def test_directory_of_a_killed_process_is_swept_by_the_next_plant() -> None:
    child = run_child("sys.stdin.read()   # wait to be killed\n")
    unzip = Path(child.stdout.readline().strip())
    try:
        assert unzip.is_dir() and unzip.name.startswith(unzip_prefix(child.pid))
        assert unzip not in sweep_orphans()   # the owner is alive: never touched
        assert unzip.is_dir()
    finally:
        os.kill(child.pid, signal.SIGKILL)
        child.wait(timeout=30)
        child.stdout.close()
        child.stdin.close()
    assert unzip.is_dir()   # SIGKILL: no Python code ran
    with FmuPlant("FrictionDrive1D", "2.0"):
        pass
    assert not unzip.exists()
