"""Linear views of the loops, with python-control: manifold time constant and PID margins.

- On s1 = 0 the error obeys e' + c e = 0: the transfer function E/S1 = 1 / (s + c) has its pole
  at -c, i.e. time constant 1/c [s] (checked from the pole, not assumed).
- PID baselines act on the plant linearized in slip: robot channel 1 q1'' = G u1 with the nominal
  G = k / m*; the drive x1'' = (u - b x2 - k_s x1) / m. Gain and phase margins of the loop
  C(s) P(s) with C = kp + ki/s + kd s, and the closed loop's poles.
"""

from __future__ import annotations

import math

import control
import numpy as np


def manifold_time_constant(c: float) -> float:
    """Time constant [s] of the error dynamics on the sliding manifold s = e' + c e = 0."""
    poles = control.poles(control.tf([1.0], [1.0, c]))
    return float(-1.0 / poles.real.max())


def pid_loop(kp: float, ki: float, kd: float, num: list[float], den: list[float]):
    """Open loop C(s) P(s) of a PID on the plant num/den (python-control TransferFunction)."""
    return control.tf([kd, kp, ki], [1.0, 0.0]) * control.tf(num, den)


def pid_margins(kp: float, ki: float, kd: float, num: list[float], den: list[float]) -> dict:
    """Gain margin [1], phase margin [deg], crossover [rad/s], closed-loop stability."""
    loop = pid_loop(kp, ki, kd, num, den)
    gm, pm, _, wcp = control.margin(loop)
    cl_poles = control.poles(control.feedback(loop, 1))
    return {"gain_margin": None if not math.isfinite(gm) else float(gm),
            "phase_margin_deg": float(pm), "crossover_rad_s": float(wcp),
            "closed_loop_stable": bool(np.all(cl_poles.real < 0))}


