"""Point-to-point position regulation of the one-DOF drive with friction (paper section 2).

x1' = x2,  x2' = f(x1, x2) + g u - C(x2) sign x2,  sliding output s = x2 + c (x1 - x_ref) [m/s].
"""

from __future__ import annotations

from collections.abc import Mapping


class FrictionController:
    """One channel: u from a channel law (``controller.laws``) on s, or on e = x1 - x_ref (PID)."""

    measurement_names = ("x1", "x2")
    command_names = ("u",)

    def __init__(self, ref, c: float, law, u0: float) -> None:
        self.ref, self.c, self.law, self.u0 = ref, c, law, u0
        self.reset()

    def reset(self) -> None:
        """Back to t = 0 with u(0) = u0."""
        self.law.reset(self.u0)
        self._sig = {"s": 0.0, "x1_ref": self.ref.at(0.0)[0]}

    def initial_command(self) -> dict[str, float]:
        """u(0) [N]."""
        return {"u": self.law.u}

    def step(self, t: float, meas: Mapping[str, float], dt: float) -> dict[str, float]:
        """One control period: sample at t [s], command held over [t, t + dt)."""
        x_ref, v_ref, _, _ = self.ref.at(t)
        e, e_dot = meas["x1"] - x_ref, meas["x2"] - v_ref
        s = e_dot + self.c * e
        u = self.law.step(s, e, e_dot, dt)
        self._sig["s"], self._sig["x1_ref"] = s, x_ref
        return {"u": u}

    def signals(self) -> dict[str, float]:
        """Sliding output s [m/s] and the set point x1_ref [m] after the last step."""
        return dict(self._sig)

    def hold(self) -> None:
        """Measurements lost: keep the last command, integrate nothing."""
