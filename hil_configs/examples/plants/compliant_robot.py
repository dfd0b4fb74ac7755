"""CompliantRobot: the Cartesian robot of Bartolini & Punta, section 3, as a pythonfmu FMU
(FMI 2.0 co-simulation) with two dynamics the controller does not model.

Build (offline; pythonfmu ships its binary)::

    pythonfmu build -f hil_configs/examples/plants/compliant_robot.py -d hil_configs/examples/plants

Mechanism (as fmu_src/c/model_constrained_robot.c): a point (x, y), M = diag(m1, m2), gravity
along -y, the surface y = gamma x, allocation (11) tau = H u1/k + J' u2 with H = [1, gamma]',
J = [-gamma, 1]/k, t = [1, gamma]'/k, k = sqrt(1 + gamma^2). Differences, both unmodeled:

- compliant contact instead of the rigid constraint: the normal distance d = J q is a state
  and the contact force is a spring-damper, lambda = -(k_n d + c_n d'), so lambda is measured
  through a second-order system instead of algebraically from u2;
- first-order actuator lag on both generalized forces, tau_u ua' = u - ua (tau_u = 0: none).
  The command is constant over a communication step, so ua is integrated exactly
  (ua = u + (ua0 - u) exp(-s/tau_u)) and stays exact for any tau_u, however small.

Friction on the tangential speed v_t = t' q': F_t = -C(v_t) |lambda| tanh(v_t/v_eps) - b v_t,
C(v_t) = mu + (mu_s - mu) exp(-(v_t/v_s)^2). tanh is a smooth Coulomb law: below v_eps it acts
as a stiff viscous damper (|F_t| < C |lambda|), so a stuck body creeps at a speed of order
v_eps F_applied/(C |lambda|) instead of resting exactly as the C model's stick/slip switch does.
The state is integrated with classical Runge-Kutta 4 at steps of at most h_internal.
"""

import math
from xml.etree.ElementTree import Element, SubElement

from pythonfmu import Fmi2Causality, Fmi2Slave, Fmi2Variability, Real

#: unit name -> SI base-unit exponents (FMI 2.0 UnitDefinitions)
UNITS = {"1": {}, "m": {"m": 1}, "m/s": {"m": 1, "s": -1}, "N": {"kg": 1, "m": 1, "s": -2},
         "kg": {"kg": 1}, "s": {"s": 1}, "N/m": {"kg": 1, "s": -2}, "N.s/m": {"kg": 1, "s": -1},
         "m/s2": {"m": 1, "s": -2}}


class RealSI(Real):
    """A Real with a unit (pythonfmu's Real writes none)."""

    def __init__(self, name: str, unit: str, **kwargs):
        super().__init__(name, **kwargs)
        self.unit = unit

    def to_xml(self) -> Element:
        node = super().to_xml()
        node.find("Real").set("unit", self.unit)
        return node


PARAMETERS = (  # name, unit, start, description
    ("m1", "kg", 1.5, "mass along x"),
    ("m2", "kg", 1.0, "mass along y"),
    ("gamma", "1", 0.2, "slope of the contact surface y = gamma x"),
    ("mu", "1", 0.15, "Coulomb (kinetic) friction coefficient"),
    ("mu_s", "1", 0.15, "static friction coefficient (Stribeck peak, mu_s >= mu)"),
    ("v_s", "m/s", 0.1, "Stribeck velocity"),
    ("v_eps", "m/s", 1e-3, "velocity scale of the smooth Coulomb law tanh(v_t/v_eps)"),
    ("b", "N.s/m", 0.0, "viscous friction coefficient (tangential speed)"),
    ("g", "m/s2", 9.81, "gravitational acceleration along -y"),
    ("k_n", "N/m", 1e5, "normal contact stiffness"),
    ("c_n", "N.s/m", 400.0, "normal contact damping"),
    ("tau_u", "s", 0.0, "time constant of the first-order actuator lag on u1 and u2 (0: none)"),
    ("x_start", "m", 0.0, "initial x (at rest, contact deflected by the weight)"),
    ("h_internal", "s", 1e-4, "largest internal Runge-Kutta step"),
)
POSITIVE = ("m1", "m2", "v_s", "v_eps", "k_n", "h_internal")
NONNEGATIVE = ("mu", "mu_s", "b", "g", "c_n", "tau_u")


class CompliantRobot(Fmi2Slave):
    """Cartesian robot on a compliant surface with actuator lag (see the module text)."""

    author = "smc-hil example"
    description = ("Cartesian robot of Bartolini & Punta section 3 with a compliant contact "
                   "(spring-damper normal force) and first-order actuator lag")

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        for name, unit, start, text in PARAMETERS:
            setattr(self, name, start)
            self.register_variable(RealSI(name, unit, description=text,
                                          causality=Fmi2Causality.parameter,
                                          variability=Fmi2Variability.tunable))
        self.F_t_cmd = self.F_n_cmd = 0.0
        for name, text in (("F_t_cmd", "tangential generalized force command u1 (allocation (11))"),
                           ("F_n_cmd", "normal generalized force command u2 (allocation (11))")):
            self.register_variable(RealSI(name, "N", description=text, causality=Fmi2Causality.input,
                                          variability=Fmi2Variability.continuous))
        self.state = [0.0] * 6   # x, y, vx, vy, ua1, ua2
        self.x = self.v_x = self.y = self.F_n = self.F_f = self.F_t_act = self.F_n_act = 0.0
        for name, unit, text in (("x", "m", "x coordinate of the end effector"),
                                 ("v_x", "m/s", "velocity of x"),
                                 ("y", "m", "y coordinate (off the surface by the deflection)"),
                                 ("F_n", "N", "normal contact force (spring-damper)"),
                                 ("F_f", "N", "tangential friction force"),
                                 ("F_t_act", "N", "tangential force the actuators apply"),
                                 ("F_n_act", "N", "normal force the actuators apply")):
            self.register_variable(RealSI(name, unit, description=text,
                                          causality=Fmi2Causality.output,
                                          variability=Fmi2Variability.continuous))

    def to_xml(self, model_options=None) -> Element:
        root = super().to_xml(model_options or {})
        units = Element("UnitDefinitions")
        for name, exponents in UNITS.items():
            SubElement(SubElement(units, "Unit", name=name), "BaseUnit",
                       {k: str(v) for k, v in exponents.items()})
        root.insert(list(root).index(root.find("CoSimulation")) + 1, units)
        # the outputs are calculated at initialization: FMI 2.0 lists them as InitialUnknowns
        outputs = root.find("ModelStructure/Outputs")
        if outputs is not None:
            initial = SubElement(root.find("ModelStructure"), "InitialUnknowns")
            for unknown in outputs:
                SubElement(initial, "Unknown", index=unknown.get("index"))
        return root

    # ---- life cycle ------------------------------------------------------------------------

    def exit_initialization_mode(self):
        for name in POSITIVE:
            if not getattr(self, name) > 0.0:
                raise ValueError(f"parameter {name} = {getattr(self, name)!r} must be > 0")
        for name in NONNEGATIVE:
            if not getattr(self, name) >= 0.0:
                raise ValueError(f"parameter {name} = {getattr(self, name)!r} must be >= 0")
        if self.mu_s < self.mu:
            raise ValueError(f"parameter mu_s = {self.mu_s!r} must be >= mu = {self.mu!r}")
        k = math.hypot(1.0, self.gamma)
        d0 = -self.m2 * self.g / k / self.k_n   # the weight deflects the contact: lambda = gbar
        self.state = [self.x_start, self.gamma * self.x_start + k * d0, 0.0, 0.0, 0.0, 0.0]
        self._outputs(self.state)

    def do_step(self, current_time: float, step_size: float) -> bool:
        n = max(1, math.ceil(step_size / self.h_internal - 1e-9))
        h = step_size / n
        u = (self.F_t_cmd, self.F_n_cmd)
        ua0 = (self.state[4], self.state[5])
        for i in range(n):
            self.state = self._rk4(self.state, i * h, h, u, ua0)
        self.state[4], self.state[5] = self._lag(step_size, u, ua0)
        self._outputs(self.state)
        return True

    # ---- physics ---------------------------------------------------------------------------

    def _lag(self, s: float, u, ua0):
        """Actuator forces s [s] after the step began (exact for a command held over the step)."""
        if self.tau_u <= 0.0:
            return u
        e = math.exp(-s / self.tau_u)
        return (u[0] + (ua0[0] - u[0]) * e, u[1] + (ua0[1] - u[1]) * e)

    def _forces(self, q):
        """(lambda, F_t) of the state q = [x, y, vx, vy, ...]."""
        gm, k = self.gamma, math.hypot(1.0, self.gamma)
        d, d_dot = (q[1] - gm * q[0]) / k, (q[3] - gm * q[2]) / k
        lam = -(self.k_n * d + self.c_n * d_dot)
        vt = (q[2] + gm * q[3]) / k
        c = self.mu + (self.mu_s - self.mu) * math.exp(-(vt / self.v_s) ** 2)
        return lam, -c * abs(lam) * math.tanh(vt / self.v_eps) - self.b * vt

    def _rhs(self, q, s: float, u, ua0):
        gm, k = self.gamma, math.hypot(1.0, self.gamma)
        ua1, ua2 = self._lag(s, u, ua0)
        lam, ft = self._forces(q)
        fx = (ua1 - gm * ua2 - gm * lam + ft) / k               # tau + J' lambda + t F_t
        fy = (gm * ua1 + ua2 + lam + gm * ft) / k - self.m2 * self.g
        return (q[2], q[3], fx / self.m1, fy / self.m2)

    def _rk4(self, q, s: float, h: float, u, ua0):
        def moved(base, slope, factor):
            return [b + factor * d for b, d in zip(base, slope)] + base[4:]
        k1 = self._rhs(q, s, u, ua0)
        k2 = self._rhs(moved(q, k1, h / 2), s + h / 2, u, ua0)
        k3 = self._rhs(moved(q, k2, h / 2), s + h / 2, u, ua0)
        k4 = self._rhs(moved(q, k3, h), s + h, u, ua0)
        return [qi + h / 6 * (a + 2 * b + 2 * c + d)
                for qi, a, b, c, d in zip(q[:4], k1, k2, k3, k4)] + q[4:]

    def _outputs(self, q) -> None:
        self.x, self.y, self.v_x = q[0], q[1], q[2]
        self.F_n, self.F_f = self._forces(q)
        self.F_t_act, self.F_n_act = q[4], q[5]
