"""Cross-compile the plant FMUs for 64-bit Windows with mingw-w64 and add the DLL to the FMU.

The Linux build (:func:`fmu_src.build.build_fmu`) already ships the exact C sources in the
FMU's ``sources/`` folder; this module compiles those same files with
``x86_64-w64-mingw32-gcc`` and adds ``binaries/win64/<Model>.dll`` (FMI 2) or
``binaries/x86_64-windows/<Model>.dll`` (FMI 3). Without the cross compiler (Debian package
``gcc-mingw-w64-x86-64``) it does nothing. tests/system/test_interop_windows.py checks the DLLs'
exports; tests/system/test_interop_wine.py runs the FMI 2 DLL under wine64 against the Linux binary
(no Windows on these machines).
"""

from __future__ import annotations

import shutil
import subprocess
import tempfile
import zipfile
from pathlib import Path

from fmu_src.build import CFLAGS, FMI_HEADERS, source_files

CROSS_CC = "x86_64-w64-mingw32-gcc"
PLATFORM_DIR = {"2.0": "win64", "3.0": "x86_64-windows"}
#: Linux-only flags of the native build that mean nothing for a PE DLL.
_NOT_FOR_WINDOWS = {"-fPIC", "-fvisibility=hidden"}


def cross_compiler() -> str | None:
    """Path of the mingw-w64 compiler, or None when it is not installed."""
    return shutil.which(CROSS_CC)


def dll_member(model: str, fmi_version: str) -> str:
    """Archive path of the DLL inside the FMU, e.g. ``binaries/win64/ConstrainedRobot.dll``."""
    return f"binaries/{PLATFORM_DIR[fmi_version]}/{model}.dll"


def compile_dll(sources_dir: Path, model: str, fmi_version: str, out_dll: Path) -> None:
    """Compile the FMU's own ``sources/`` into a Windows DLL (statically linked runtime)."""
    cc = cross_compiler()
    if cc is None:
        raise RuntimeError(f"{CROSS_CC} not found (apt-get install gcc-mingw-w64-x86-64)")
    flags = [f for f in CFLAGS if f not in _NOT_FOR_WINDOWS]
    cmd = [cc, *flags, f"-I{sources_dir}", f"-I{FMI_HEADERS}",
           *[str(sources_dir / f) for f in source_files(model, fmi_version)],
           "-static-libgcc", "-o", str(out_dll)]
    res = subprocess.run(cmd, capture_output=True, text=True)
    if res.returncode != 0:
        raise RuntimeError(f"{CROSS_CC} failed for {model} FMI {fmi_version}:\n{res.stderr}")


def add_windows_binaries(fmu: Path, model: str, fmi_version: str) -> bool:
    """Add the Windows DLL to ``fmu`` in place; return False (FMU unchanged) without mingw-w64."""
    if cross_compiler() is None:
        return False
    member = dll_member(model, fmi_version)
    with tempfile.TemporaryDirectory(prefix="smc_win_") as tmp:
        root = Path(tmp)
        with zipfile.ZipFile(fmu) as zf:
            zf.extractall(root / "fmu")
            names = zf.namelist()
        compile_dll(root / "fmu" / "sources", model, fmi_version, root / "out.dll")
        staged = root / fmu.name
        with zipfile.ZipFile(fmu) as src, zipfile.ZipFile(staged, "w", zipfile.ZIP_DEFLATED) as dst:
            for name in names:
                if name != member:
                    dst.writestr(src.getinfo(name), src.read(name))
            dst.write(root / "out.dll", member)
        shutil.move(staged, fmu)  # replace only once the new archive is complete
    return True
