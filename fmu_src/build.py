"""Build the plant FMUs with gcc against the FMI headers shipped by FMPy.

>>> from fmu_src.build import ensure_fmu
>>> path = ensure_fmu("ConstrainedRobot", "2.0")     # doctest: +SKIP

Each FMU carries its C sources (FMI 2 ``<SourceFiles>``, FMI 3 ``sources/buildDescription.xml``)
so ``fmpy compile`` can rebuild it on another platform.  The sources compiled here are exactly
the files copied into ``sources/``: the generated ``vars.h`` is written next to the shared C
files in a staging directory.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import tempfile
import time
import zipfile
from pathlib import Path

import fmpy

from fmu_src import describe
from fmu_src.variables import ALL_MODELS, FMI_VERSIONS, MODELS
from smc_hil.errors import UserError
from smc_hil.paths import fmu_cache_dir

HERE = Path(__file__).resolve().parent
C_DIR = HERE / "c"
CACHE_DIR = fmu_cache_dir()   # build/fmus/ of a checkout, else the user cache (see fmu_cache_dir)
FMI_HEADERS = Path(fmpy.__file__).resolve().parent / "c-code"
COMMON_SOURCES = ["cosim.c", "plant_cosim.c", "stickslip.c"]   # of the plants (bench driver)
HEADERS = {"plant": ["model.h", "shim.h", "stickslip.h"], "controller": ["model.h", "shim.h", "law.h"]}
SHIM = {"2.0": "fmi2_shim.c", "3.0": "fmi3_shim.c"}
PLATFORM_DIR = {"2.0": "linux64", "3.0": "x86_64-linux"}   # binaries/<platform> per standard
CFLAGS = ["-O2", "-std=c99", "-fPIC", "-shared", "-fvisibility=hidden", "-Wall", "-Wextra", "-Wno-unused-parameter"]


def _check(model: str, fmi_version: str) -> None:
    if model not in ALL_MODELS:
        raise UserError(f"unknown model {model!r} (allowed: {', '.join(ALL_MODELS)})")
    if fmi_version not in FMI_VERSIONS:
        raise UserError(f"unknown FMI version {fmi_version!r} (allowed: {', '.join(FMI_VERSIONS)})")


def fmu_name(model: str, fmi_version: str) -> str:
    """File name of a built FMU, e.g. ``ConstrainedRobot_fmi2.fmu``."""
    return f"{model}_fmi{fmi_version[0]}.fmu"


def source_files(model: str, fmi_version: str) -> list[str]:
    """The C files compiled into the binary (in the FMU's ``sources/`` folder)."""
    m = ALL_MODELS[model]
    return [m.c_source, "cosim.c", *m.support_sources, SHIM[fmi_version]]


def source_date_epoch() -> int:
    """Build time [s since 1970, UTC] of reproducible builds: ``SOURCE_DATE_EPOCH`` if set
    (reproducible-builds.org convention), else the newest mtime of the FMU sources."""
    env = os.environ.get("SOURCE_DATE_EPOCH", "").strip()
    if env:
        if not env.isdigit():
            raise UserError(f"SOURCE_DATE_EPOCH={env!r} is not a whole number of seconds since 1970")
        return int(env)
    return int(_newest_source_mtime())


def _iso_utc(epoch: int) -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(epoch))


def _stage(model: str, fmi_version: str, root: Path, epoch: int | None = None) -> Path:
    """Write the unzipped FMU tree (without binaries) under root; return its sources dir."""
    m = ALL_MODELS[model]
    src = root / "sources"
    src.mkdir(parents=True)
    for name in source_files(model, fmi_version) + HEADERS[m.family]:
        shutil.copy2(C_DIR / name, src / name)
    (src / "vars.h").write_text(describe.c_header(m))
    files = source_files(model, fmi_version)
    stamp = _iso_utc(source_date_epoch() if epoch is None else epoch)
    if fmi_version == "2.0":
        xml = describe.fmi2_model_description(m, files, stamp)
    else:
        h = m.by_name()["h_internal"].start if "h_internal" in m.by_name() else None
        xml = describe.fmi3_model_description(m, h, stamp)
        (src / "buildDescription.xml").write_text(describe.fmi3_build_description(m, files))
    (root / "modelDescription.xml").write_text(xml)
    return src


def _compile(model: str, fmi_version: str, src: Path, out_so: Path) -> None:
    out_so.parent.mkdir(parents=True, exist_ok=True)
    # Relative source names in the sources dir: the object files then record no build path,
    # so the binary is the same wherever it is built.
    cmd = ["gcc", *CFLAGS, "-I.", f"-I{FMI_HEADERS}", *source_files(model, fmi_version),
           "-o", str(out_so.resolve()), "-lm"]
    res = subprocess.run(cmd, capture_output=True, text=True, cwd=src)
    if res.returncode != 0:
        raise RuntimeError(f"gcc failed for {model} FMI {fmi_version}:\n{res.stderr}")


def _zip(root: Path, out: Path, epoch: int) -> None:
    """Zip root in sorted order with one timestamp and fixed modes (reproducible bytes)."""
    stamp = time.gmtime(max(epoch, 315532800))[:6]   # zip dates start in 1980
    with zipfile.ZipFile(out, "w", zipfile.ZIP_DEFLATED) as zf:
        for path in sorted(root.rglob("*")):
            if path.is_file():
                info = zipfile.ZipInfo(path.relative_to(root).as_posix(), stamp)
                info.external_attr = (0o755 if path.suffix == ".so" else 0o644) << 16
                info.compress_type = zipfile.ZIP_DEFLATED
                zf.writestr(info, path.read_bytes())


def build_fmu(model: str, fmi_version: str, out_dir: str | os.PathLike) -> Path:
    """Compile one FMU into ``out_dir`` and return its path.

    The FMU is assembled in a temporary directory next to the target and moved into place with
    an atomic rename, so concurrent builders never see a half-written file.
    """
    _check(model, fmi_version)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    target = out_dir / fmu_name(model, fmi_version)
    epoch = source_date_epoch()
    with tempfile.TemporaryDirectory(dir=out_dir, prefix=".build-") as tmp:
        root = Path(tmp) / "fmu"
        src = _stage(model, fmi_version, root, epoch)
        _compile(model, fmi_version, src, root / "binaries" / PLATFORM_DIR[fmi_version] / f"{model}.so")
        staged = Path(tmp) / target.name
        _zip(root, staged, epoch)
        os.replace(staged, target)
    return target


def build_all(out_dir: str | os.PathLike) -> list[Path]:
    """Build all six FMUs (the two plants and the controller, both FMI versions) into ``out_dir``."""
    return [build_fmu(m, v, out_dir) for m in ALL_MODELS for v in FMI_VERSIONS]


def _newest_source_mtime() -> float:
    paths = [*C_DIR.rglob("*.[ch]"), *HERE.glob("*.py")]
    return max(p.stat().st_mtime for p in paths)


def ensure_fmu(model: str, fmi_version: str) -> Path:
    """Return a built FMU from the cache :data:`CACHE_DIR`, rebuilding it if any source is newer."""
    _check(model, fmi_version)
    return _cached(fmu_name(model, fmi_version), lambda: build_fmu(model, fmi_version, CACHE_DIR))


def _cached(name: str, build) -> Path:
    """``CACHE_DIR / name``, made by ``build()`` when absent or older than any C source."""
    target = CACHE_DIR / name
    if not target.exists() or target.stat().st_mtime < _newest_source_mtime():
        try:
            CACHE_DIR.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise UserError(f"FMU cache {CACHE_DIR}: cannot create it ({exc.strerror or exc}); "
                            "set XDG_CACHE_HOME to a writable folder") from None
        build()
    return target


# ---------------------------------------------------------------------------------------------
# The compiled closed loop (fmu_src/c/loop/, bridge/sim/compiled_loop.py)

LOOP_DIR = C_DIR / "loop"
#: The side names of fmu_src/c/loop/side.c: the prefix of each side's exported functions.
LOOP_SIDES = {"plant": None, "ctl": "SmcController"}


def loop_library_name(plant_model: str) -> str:
    """File name of the compiled loop of a plant model, e.g. ``libsmcloop_ConstrainedRobot.so``."""
    return f"libsmcloop_{plant_model}.so"


def _compile_side(side: str, model: str, work: Path, extra: tuple[Path, ...] = ()) -> Path:
    """One side of the loop (its model's sources with its own vars.h, plus side.c) as one
    relocatable object whose only global symbols are the ``side_*`` functions: plant and
    controller both define the model.h functions, and this keeps each set to itself.
    ``extra``: more C files compiled into the side (with its vars.h; the cycle library's)."""
    m = ALL_MODELS[model]
    src = work / side
    src.mkdir()
    files = [m.c_source, "cosim.c", *m.support_sources]
    for name in files + HEADERS[m.family]:
        shutil.copy2(C_DIR / name, src / name)
    shutil.copy2(LOOP_DIR / "side.c", src / "side.c")
    for path in extra:
        shutil.copy2(path, src / path.name)
    (src / "vars.h").write_text(describe.c_header(m))
    flags = [f for f in CFLAGS if f != "-shared"]
    own = ["side.c", *(p.name for p in extra)]
    _run(["gcc", *flags, f"-DSIDE_NAME={side}", "-I.", "-c", *files, *own], src, model)
    objects = [Path(f).with_suffix(".o").name for f in files + own]
    _run(["ld", "-r", "-o", f"{side}.o", *objects], src, model)
    _run(["objcopy", "--localize-hidden", f"{side}.o"], src, model)
    return src / f"{side}.o"


def _run(cmd: list[str], cwd: Path, what: str) -> None:
    res = subprocess.run(cmd, capture_output=True, text=True, cwd=cwd)
    if res.returncode != 0:
        raise RuntimeError(f"{cmd[0]} failed for the compiled loop of {what}:\n{res.stderr}")


def build_loop_library(plant_model: str, out_dir: str | os.PathLike) -> Path:
    """Compile the closed loop of ``plant_model`` and the SmcController law (fmu_src/c/loop/)
    into one shared library in ``out_dir`` (atomic rename, as :func:`build_fmu`)."""
    if plant_model not in MODELS:
        raise UserError(f"unknown plant model {plant_model!r} (allowed: {', '.join(MODELS)})")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    target = out_dir / loop_library_name(plant_model)
    with tempfile.TemporaryDirectory(dir=out_dir, prefix=".build-") as tmp:
        work = Path(tmp)
        objects = [_compile_side(side, model or plant_model, work)
                   for side, model in LOOP_SIDES.items()]
        staged = work / target.name
        _run(["gcc", *CFLAGS, f"-I{LOOP_DIR}", str(LOOP_DIR / "loop.c"), *map(str, objects),
              "-o", str(staged), "-lm"], work, plant_model)
        os.replace(staged, target)
    return target


def ensure_loop_library(plant_model: str) -> Path:
    """The compiled loop of ``plant_model`` from :data:`CACHE_DIR`, rebuilt if a source is newer."""
    return _cached(loop_library_name(plant_model),
                   lambda: build_loop_library(plant_model, CACHE_DIR))


# ---------------------------------------------------------------------------------------------
# The smc-dbc controller's compiled cycle (fmu_src/c/cycle/, bridge/protocols/smc_dbc/cycle_kernel.py)

CYCLE_DIR = C_DIR / "cycle"
CYCLE_LIBRARY = "libsmccycle.so"


def build_cycle_library(out_dir: str | os.PathLike) -> Path:
    """Compile the cycle kernel and the SmcController law (its side object, as the compiled
    loop's) into one shared library in ``out_dir`` (atomic rename, as :func:`build_fmu`)."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    target = out_dir / CYCLE_LIBRARY
    with tempfile.TemporaryDirectory(dir=out_dir, prefix=".build-") as tmp:
        work = Path(tmp)
        law = _compile_side("ctl", LOOP_SIDES["ctl"], work, (CYCLE_DIR / "law_clock.c",))
        staged = work / target.name
        # no fused multiply-add: the decode's raw * scale + offset must round as Python's does
        _run(["gcc", *CFLAGS, "-ffp-contract=off", f"-I{CYCLE_DIR}", str(CYCLE_DIR / "cycle.c"),
              str(law), "-o", str(staged), "-lm"], work, "the smc-dbc cycle")
        os.replace(staged, target)
    return target


def ensure_cycle_library() -> Path:
    """The compiled cycle from :data:`CACHE_DIR`, rebuilt if a source is newer."""
    return _cached(CYCLE_LIBRARY, lambda: build_cycle_library(CACHE_DIR))
