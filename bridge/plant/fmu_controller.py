"""The SmcController FMU behind the interface of the Python controllers (docs/interfaces.md,
"Controllers"): ``measurement_names``, ``command_names``, ``initial_command()``,
``step(t, meas, dt)``, ``signals()``, ``hold()`` -- so the loop of ``simulate`` or the HIL
controller process steps the C law where it would step ``bridge.config.scenario.make_controller``.

One ``step`` is one doStep(t, dt) of the FMU: the measurement sampled at t in, the command held
over [t, t + dt) out. The FMU is loaded and initialized by the constructor (its parameters from
:func:`fmu_src.controller_params`); ``close()`` frees it.

>>> from bridge.config.scenario import load_scenario
>>> with FmuController(load_scenario("cartesian")) as ctl:          # doctest: +SKIP
...     u = ctl.step(0.0, {"q1": 0.0, "q1_dot": 0.0, "lambda": 5.0}, 1e-4)
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

from bridge.plant.fmu_plant import FmuPlant
from fmu_src.controller_map import MODEL, controller_params, controller_wiring


class FmuController:
    """The controller of ``scenario`` (law ``kind``, default the scenario's) run by the C FMU.

    fmi_version : ``"2.0"`` or ``"3.0"``; fmu_path : this SmcController ``.fmu`` instead of the
    cached build.
    """

    def __init__(self, scenario, kind: str | None = None, fmi_version: str = "2.0",
                 fmu_path: str | Path | None = None) -> None:
        meas, cmds, sigs = controller_wiring(scenario.family)
        adaptive = scenario.family == "robot" and scenario.data["surfaces"]["adaptive"]
        # the echo u2 is a measurement of the adaptive law only (as CartesianController)
        self._meas = {n: v for n, v in meas.items() if n != "u2" or adaptive}
        self.measurement_names = tuple(self._meas)
        self.command_names = tuple(cmds.values())
        self._cmds = {c: o for o, c in cmds.items()}
        self._sigs = {s: o for o, s in sigs.items()                # the estimates: adaptive only
                      if adaptive or s not in ("mbar_hat", "gbar_hat")}
        self.fmu = FmuPlant(MODEL, fmi_version, controller_params(scenario, kind), fmu_path)
        try:
            self.fmu.initialize(0.0)
            self._y = self.fmu.outputs()
        except BaseException:
            self.fmu.close()
            raise
        self._time = 0.0

    def initial_command(self) -> dict[str, float]:
        """u(0), the FMU's outputs before its first step [N]."""
        return {c: self._y[o] for c, o in self._cmds.items()}

    def step(self, t: float, meas: Mapping[str, float], dt: float) -> dict[str, float]:
        """One control period: the measurement at t [s] in, the command over [t, t + dt) out.

        A sample missed since the last step (t later than the FMU's time: realtime HIL after a
        lost measurement) is first filled by one step with the last measurement, since an FMU
        only advances from its own time.
        """
        inputs = {self._meas[n]: meas[n] for n in self._meas}
        if t - self._time > 1e-9 * max(1.0, abs(t)):
            self.fmu.step(self._time, t - self._time, {})
        self._y = self.fmu.step(t, dt, inputs)
        self._time = t + dt
        return {c: self._y[o] for c, o in self._cmds.items()}

    def signals(self) -> dict[str, float]:
        """s1 [m/s], s2 [N s], q1_ref [m], lambda_ref [N] (adaptive: mbar_hat [kg], gbar_hat
        [N]); the drive: s [m/s], x1_ref [m] -- after the last step."""
        return {s: self._y[o] for s, o in self._sigs.items()}

    def hold(self) -> None:
        """Measurements lost: keep the last command (the FMU is simply not stepped)."""

    def close(self) -> None:
        """Free the FMU instance."""
        self.fmu.close()

    def __enter__(self) -> FmuController:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
