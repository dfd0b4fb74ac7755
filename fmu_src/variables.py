"""The one table of the plant FMUs' variables.

Everything that must agree between the C sources and the two model descriptions is derived
from :data:`MODELS`: the value-reference enum and start values of the generated C header
(``vars.h``), the FMI 2.0 and FMI 3.0 ``modelDescription.xml``.  Nothing is copied by hand.

Value reference 0 is reserved for ``time`` (FMI 3 declares it as the independent variable;
FMI 2 does not list it).  All variables are 64-bit reals; ``stuck`` is 0.0 or 1.0.  The units
and their display units are defined in :data:`fmu_src.describe.UNITS`.
"""

from __future__ import annotations

from dataclasses import dataclass, field


@dataclass(frozen=True)
class Var:
    """One model variable.

    kind: ``"parameter"``, ``"input"`` or ``"output"``.
    start: start value (parameters and inputs; outputs start at their initial value).
    unit: SI unit string, ``"1"`` for dimensionless (every variable declares one).
    display: unit an engineer reads it in (a display unit of ``unit``, see describe.UNITS),
        ``None`` = the SI unit itself.
    lo, hi: declared min/max (``None`` = not declared); the C code checks parameters itself.
    depends: outputs only -- the inputs it depends on directly (without a doStep in between:
        after setting an input, reading this output already shows the effect). Declared as
        ModelStructure dependencies; ``tests/test_fmu_feedthrough.py`` probes them.
    """

    name: str
    vr: int
    kind: str
    start: float
    unit: str
    description: str
    nominal: float | None = None
    discrete: bool = False
    lo: float | None = None
    depends: tuple[str, ...] = ()
    display: str | None = None


@dataclass(frozen=True)
class Model:
    """One plant model: identifier, instantiation token, description, variables."""

    name: str
    token: str
    description: str
    c_source: str
    variables: tuple[Var, ...] = field(default_factory=tuple)

    def by_name(self) -> dict[str, Var]:
        return {v.name: v for v in self.variables}


P, I, O = "parameter", "input", "output"

CONSTRAINED_ROBOT = Model(
    name="ConstrainedRobot",
    token="{6a1e4f0c-3b2d-4c8e-9f10-c0a5b7d2e001}",
    description="Planar Cartesian robot (x, y) constrained to y = gamma x, Coulomb/Stribeck/viscous "
    "friction proportional to the normal force. Plant of G. Bartolini, E. Punta, 'Decoupling force "
    "and position control in constrained motion with friction', section 3 (section 3.1 when m1 = m2)",
    c_source="model_constrained_robot.c",
    variables=(
        Var("u1", 1, I, 0.0, "N", "tangential generalized force of allocation (11)", 10.0),
        Var("u2", 2, I, 0.0, "N", "normal generalized force of allocation (11), tau = H u1/k + J' u2", 10.0),
        Var("q1", 3, O, 0.0, "m", "x coordinate of the end effector (independent coordinate)", 1.0),
        Var("q2", 4, O, 0.0, "m", "y coordinate of the end effector, q2 = gamma q1", 1.0),
        Var("q1_dot", 5, O, 0.0, "m/s", "velocity of q1 (exactly 0 while stuck)", 1.0),
        Var("lambda", 6, O, 0.0, "N", "normal constraint force (Lagrange multiplier, force sensor)", 10.0,
        depends=("u1", "u2")),
        Var("friction", 7, O, 0.0, "N", "tangential friction force (static friction while stuck)", 1.0,
        depends=("u1", "u2")),
        Var("stuck", 8, O, 0.0, "1", "1 while in stick mode, 0 in slip", discrete=True, depends=("u1", "u2")),
        Var("m1", 9, P, 1.5, "kg", "mass along x (M = diag(m1, m2))", 1.0, lo=0.0),
        Var("m2", 10, P, 1.0, "kg", "mass along y", 1.0, lo=0.0),
        Var("gamma", 11, P, 0.2, "1", "slope of the constraint line y = gamma x", 1.0),
        Var("mu", 12, P, 0.15, "1", "Coulomb (kinetic) friction coefficient", 0.1, lo=0.0),
        Var("mu_s", 13, P, 0.15, "1", "static friction coefficient (mu_s >= mu)", 0.1, lo=0.0),
        Var("v_s", 14, P, 0.1, "m/s", "Stribeck velocity (tangential speed)", 0.1, display="mm/s"),
        Var("b", 15, P, 0.0, "N.s/m", "viscous friction coefficient (on tangential speed)", 1.0, lo=0.0),
        Var("g", 16, P, 9.81, "m/s2", "gravitational acceleration along -y", 10.0),
        Var("q1_start", 17, P, 0.0, "m", "initial q1", 1.0),
        Var("q1_dot_start", 18, P, 0.0, "m/s", "initial q1_dot", 1.0),
        Var("h_internal", 19, P, 1e-5, "s", "internal fixed integration step", 1e-5, display="ms"),
    ),
)

FRICTION_DRIVE_1D = Model(
    name="FrictionDrive1D",
    token="{6a1e4f0c-3b2d-4c8e-9f10-c0a5b7d2e002}",
    description="One-DOF mass with spring, viscous damping and Stribeck friction: "
    "x2' = (-k_s x1 - b x2 + u - C(x2) sign x2)/m. Plant of G. Bartolini, E. Punta, 'Decoupling "
    "force and position control in constrained motion with friction', section 2, system (1)",
    c_source="model_friction_drive_1d.c",
    variables=(
        Var("u", 1, I, 0.0, "N", "actuator force", 1.0),
        Var("x1", 2, O, 0.0, "m", "position", 1.0),
        Var("x2", 3, O, 0.0, "m/s", "velocity (exactly 0 while stuck)", 1.0),
        Var("friction", 4, O, 0.0, "N", "Stribeck friction force -C(x2) sign x2 (static friction while stuck)", 1.0,
        depends=("u",)),
        Var("stuck", 5, O, 0.0, "1", "1 while in stick mode, 0 in slip", discrete=True, depends=("u",)),
        Var("m", 6, P, 1.0, "kg", "moving mass (g(x1) = 1/m)", 1.0, lo=0.0),
        Var("k_s", 7, P, 0.0, "N/m", "spring stiffness, f(x1, x2) = -(k_s x1 + b x2)/m", 1.0, lo=0.0),
        Var("b", 8, P, 0.0, "N.s/m", "viscous damping coefficient", 1.0, lo=0.0),
        Var("Cc", 9, P, 1.0, "N", "Coulomb friction force", 1.0, lo=0.0),
        Var("Cs", 10, P, 1.5, "N", "static (breakaway) friction force, Cs >= Cc", 1.0, lo=0.0),
        Var("v_s", 11, P, 0.1, "m/s", "Stribeck velocity", 0.1, display="mm/s"),
        Var("x1_start", 12, P, 0.0, "m", "initial position", 1.0),
        Var("x2_start", 13, P, 0.0, "m/s", "initial velocity", 1.0),
        Var("h_internal", 14, P, 1e-5, "s", "internal fixed integration step", 1e-5, display="ms"),
    ),
)

MODELS: dict[str, Model] = {m.name: m for m in (CONSTRAINED_ROBOT, FRICTION_DRIVE_1D)}
FMI_VERSIONS = ("2.0", "3.0")
