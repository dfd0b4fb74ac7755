"""Where smc-hil finds its shipped files and puts its own: the configs (``hil_configs``), the FMU
build cache and output folders (created up front, with a one-line user error when impossible).

Nothing here assumes an editable install: the configs are the ``hil_configs`` package (package
data in a wheel, the checkout's folder in a checkout), build output never goes into an installed
package.
"""

from __future__ import annotations

import importlib.util
import os
from pathlib import Path

from smc_hil.errors import UserError

#: The folder above the ``smc_hil`` package: the checkout when run from one, site-packages when
#: installed from a wheel.
PACKAGE_PARENT = Path(__file__).resolve().parents[1]
CONFIG_PACKAGE = "hil_configs"


def config_dir() -> Path:
    """Folder of the shipped configurations: scenarios, the DBC, HIL configs, examples, sweeps.

    It is the ``hil_configs`` package, wherever the import system finds it (site-packages after
    a wheel install, the checkout otherwise). An editable install made before ``hil_configs``
    became a package does not map it; then, as for a namespace folder of that name in the
    current directory, the checkout's folder beside ``smc_hil`` is used.
    """
    spec = importlib.util.find_spec(CONFIG_PACKAGE)
    if spec is not None and spec.origin and spec.origin.endswith("__init__.py"):
        return Path(spec.origin).resolve().parent
    return PACKAGE_PARENT / CONFIG_PACKAGE


def shipped_path(path: str | Path) -> Path:
    """``path`` itself, or, when it does not exist and reads ``hil_configs/...``, that file of the
    shipped configs: ``--config hil_configs/vcan.toml`` then works from any directory."""
    path = Path(path)
    if path.exists() or path.is_absolute() or path.parts[:1] != (CONFIG_PACKAGE,):
        return path
    return config_dir().joinpath(*path.parts[1:])


def fmu_cache_dir() -> Path:
    """Folder of the built plant FMUs: ``build/fmus/`` of a writable checkout, else the user
    cache ``$XDG_CACHE_HOME/smc-hil/<version>/fmus`` (default ``~/.cache/...``): an installed
    package's folder may be read-only and is no place for build output in any case."""
    if (PACKAGE_PARENT / "pyproject.toml").is_file() and os.access(PACKAGE_PARENT, os.W_OK):
        return PACKAGE_PARENT / "build" / "fmus"
    from smc_hil import __version__  # here: smc_hil/__init__ imports this module
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "smc-hil" / __version__ / "fmus"


def prepare_out_dir(path: str | Path, flag: str = "--out") -> Path:
    """Create ``path`` (and its parents) for writing; raise :class:`UserError` naming ``flag``.

    Call it only after every input has been validated, so that a rejected run writes nothing.
    """
    out = Path(path)
    if out.exists() and not out.is_dir():
        raise UserError(f"{flag}: {out} exists and is not a directory")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UserError(f"{flag}: cannot create {out}: {exc.strerror or exc}") from None
    if not os.access(out, os.W_OK | os.X_OK):
        raise UserError(f"{flag}: {out} is not writable")
    return out
