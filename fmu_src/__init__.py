"""Plant models and the controller in C, packaged as FMI 2.0 / 3.0 co-simulation FMUs, and
their build (``fmu_src.build.ensure_fmu``)."""
from fmu_src.controller_map import controller_params as params


def controller_params(scenario, kind=None):
    """The SmcController FMU's parameters for ``scenario`` and controller ``kind``
    (:func:`fmu_src.controller_map.controller_params`; imported on use)."""
    return params(scenario, kind)
