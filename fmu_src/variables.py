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
    lo, hi: declared min/max [unit] (``None`` = not declared), the range the models are valid in
        (written to both model descriptions and to ``vars.h``). ``cosim.c`` enforces them: a
        parameter out of range fails ``ExitInitializationMode``, an input out of range is
        refused by ``Set``, a step that would take a bounded output out of range (or any output
        non-finite) is refused (Discard, state kept), a restored FMU state must satisfy them.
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
    hi: float | None = None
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

# Ranges the models are valid in (SI).  Wide enough for any physical plant of this kind, narrow
# enough that no product in the equations can overflow a double (|lambda|, accelerations stay
# below ~1e70 even at the corners), so every non-finite value is caught as an error, never
# produced.
FORCE_N = 1e9             # |u|, |u1|, |u2|, Cc, Cs [N]
POSITION_M = 1e6          # |q1|, |x1| and their start values [m]
SPEED_M_S = 1e6           # |q1_dot|, |x2| and their start values [m/s]
MASS_KG = (1e-6, 1e6)     # m1, m2, m [kg]: positive
H_INTERNAL_S = (1e-9, 1.0)   # smallest internal step 1 ns: 1e6 steps per ms would already be absurd
MAX_INTERNAL_STEPS = 1e6  # default bound of internal steps per doStep: 10 s at h_internal 1e-5 s


def _h_internal(vr: int) -> Var:
    return Var("h_internal", vr, P, 1e-5, "s", "internal fixed integration step", 1e-5, display="ms",
               lo=H_INTERNAL_S[0], hi=H_INTERNAL_S[1])


def _max_internal_steps(vr: int) -> Var:
    return Var("max_internal_steps", vr, P, MAX_INTERNAL_STEPS, "1",
               "most internal steps one doStep may take (a longer step is refused with Discard)", 1e6,
               lo=1.0, hi=1e9)


CONSTRAINED_ROBOT = Model(
    name="ConstrainedRobot",
    token="{6a1e4f0c-3b2d-4c8e-9f10-c0a5b7d2e001}",
    description="Planar Cartesian robot (x, y) constrained to y = gamma x, Coulomb/Stribeck/viscous "
    "friction proportional to the normal force. Plant of G. Bartolini, E. Punta, 'Decoupling force "
    "and position control in constrained motion with friction', section 3 (section 3.1 when m1 = m2)",
    c_source="model_constrained_robot.c",
    variables=(
        Var("u1", 1, I, 0.0, "N", "tangential generalized force of allocation (11)", 10.0, lo=-FORCE_N, hi=FORCE_N),
        Var("u2", 2, I, 0.0, "N", "normal generalized force of allocation (11), tau = H u1/k + J' u2", 10.0,
            lo=-FORCE_N, hi=FORCE_N),
        Var("q1", 3, O, 0.0, "m", "x coordinate of the end effector (independent coordinate)", 1.0,
            lo=-POSITION_M, hi=POSITION_M),
        Var("q2", 4, O, 0.0, "m", "y coordinate of the end effector, q2 = gamma q1", 1.0,
            lo=-1e3 * POSITION_M, hi=1e3 * POSITION_M),
        Var("q1_dot", 5, O, 0.0, "m/s", "velocity of q1 (exactly 0 while stuck)", 1.0, lo=-SPEED_M_S, hi=SPEED_M_S),
        Var("lambda", 6, O, 0.0, "N", "normal constraint force (Lagrange multiplier, force sensor)", 10.0,
        depends=("u1", "u2")),
        Var("friction", 7, O, 0.0, "N", "tangential friction force (static friction while stuck)", 1.0,
        depends=("u1", "u2")),
        Var("stuck", 8, O, 0.0, "1", "1 while in stick mode, 0 in slip", discrete=True, depends=("u1", "u2")),
        Var("m1", 9, P, 1.5, "kg", "mass along x (M = diag(m1, m2))", 1.0, lo=MASS_KG[0], hi=MASS_KG[1]),
        Var("m2", 10, P, 1.0, "kg", "mass along y", 1.0, lo=MASS_KG[0], hi=MASS_KG[1]),
        Var("gamma", 11, P, 0.2, "1", "slope of the constraint line y = gamma x", 1.0, lo=-1e3, hi=1e3),
        Var("mu", 12, P, 0.15, "1", "Coulomb (kinetic) friction coefficient", 0.1, lo=0.0, hi=10.0),
        Var("mu_s", 13, P, 0.15, "1", "static friction coefficient (mu_s >= mu)", 0.1, lo=0.0, hi=10.0),
        Var("v_s", 14, P, 0.1, "m/s", "Stribeck velocity (tangential speed)", 0.1, display="mm/s", lo=1e-9, hi=1e3),
        Var("b", 15, P, 0.0, "N.s/m", "viscous friction coefficient (on tangential speed)", 1.0, lo=0.0, hi=1e9),
        Var("g", 16, P, 9.81, "m/s2", "gravitational acceleration along -y", 10.0, lo=0.0, hi=1e3),
        Var("q1_start", 17, P, 0.0, "m", "initial q1", 1.0, lo=-POSITION_M, hi=POSITION_M),
        Var("q1_dot_start", 18, P, 0.0, "m/s", "initial q1_dot", 1.0, lo=-SPEED_M_S, hi=SPEED_M_S),
        _h_internal(19),
        _max_internal_steps(20),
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
        Var("u", 1, I, 0.0, "N", "actuator force", 1.0, lo=-FORCE_N, hi=FORCE_N),
        Var("x1", 2, O, 0.0, "m", "position", 1.0, lo=-POSITION_M, hi=POSITION_M),
        Var("x2", 3, O, 0.0, "m/s", "velocity (exactly 0 while stuck)", 1.0, lo=-SPEED_M_S, hi=SPEED_M_S),
        Var("friction", 4, O, 0.0, "N", "Stribeck friction force -C(x2) sign x2 (static friction while stuck)", 1.0,
        depends=("u",)),
        Var("stuck", 5, O, 0.0, "1", "1 while in stick mode, 0 in slip", discrete=True, depends=("u",)),
        Var("m", 6, P, 1.0, "kg", "moving mass (g(x1) = 1/m)", 1.0, lo=MASS_KG[0], hi=MASS_KG[1]),
        Var("k_s", 7, P, 0.0, "N/m", "spring stiffness, f(x1, x2) = -(k_s x1 + b x2)/m", 1.0, lo=0.0, hi=1e12),
        Var("b", 8, P, 0.0, "N.s/m", "viscous damping coefficient", 1.0, lo=0.0, hi=1e9),
        Var("Cc", 9, P, 1.0, "N", "Coulomb friction force", 1.0, lo=0.0, hi=FORCE_N),
        Var("Cs", 10, P, 1.5, "N", "static (breakaway) friction force, Cs >= Cc", 1.0, lo=0.0, hi=FORCE_N),
        Var("v_s", 11, P, 0.1, "m/s", "Stribeck velocity", 0.1, display="mm/s", lo=1e-9, hi=1e3),
        Var("x1_start", 12, P, 0.0, "m", "initial position", 1.0, lo=-POSITION_M, hi=POSITION_M),
        Var("x2_start", 13, P, 0.0, "m/s", "initial velocity", 1.0, lo=-SPEED_M_S, hi=SPEED_M_S),
        _h_internal(14),
        _max_internal_steps(15),
    ),
)

MODELS: dict[str, Model] = {m.name: m for m in (CONSTRAINED_ROBOT, FRICTION_DRIVE_1D)}
FMI_VERSIONS = ("2.0", "3.0")
