"""smc-hil: second-order sliding-mode force/position control with friction, from FMU to CAN drives."""

__version__ = "0.1.0"

from smc_hil.paths import PACKAGE_PARENT, config_dir  # noqa: E402  (paths needs no __version__)

#: The folder above the package: the repository root when run from a checkout.
REPO_ROOT = PACKAGE_PARENT
#: Folder of bus, timing, scaling, drive and scenario configurations (the hil_configs package).
CONFIG_DIR = config_dir()
