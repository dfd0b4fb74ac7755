"""smc-hil: second-order sliding-mode force/position control with friction, from FMU to CAN drives."""

from pathlib import Path

__version__ = "0.1.0"

#: Repository root (the package is installed editable; configs and FMU sources live beside it).
REPO_ROOT = Path(__file__).resolve().parents[1]
#: Folder of bus, timing, scaling, drive and scenario configurations.
CONFIG_DIR = REPO_ROOT / "hil_configs"
