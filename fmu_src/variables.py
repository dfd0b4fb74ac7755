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
        ModelStructure dependencies; ``tests/contract/test_fmu_feedthrough.py`` probes them.
    whole: parameters only -- must be a whole number (a bound on a count, a selector such as
        the controller's ``controller_kind``); ``cosim.c`` checks it when initialization ends.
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
    whole: bool = False


@dataclass(frozen=True)
class Model:
    """One model: identifier, instantiation token, description, variables.

    family: ``"plant"`` (a fixed internal integration grid, ``plant_cosim.c``) or
    ``"controller"`` (one sampled law step per doStep, ``law.c``); ``support_sources`` are the
    family's C files compiled with ``c_source``, ``cosim.c`` and the shim.
    """

    name: str
    token: str
    description: str
    c_source: str
    variables: tuple[Var, ...] = field(default_factory=tuple)
    family: str = "plant"
    support_sources: tuple[str, ...] = ("plant_cosim.c", "stickslip.c")
    enums: dict[str, dict[str, int]] = field(default_factory=dict)
    """Selector parameters: name -> {label: value} (written to ``vars.h`` as C enums
    ``<name>_<label>``; the labels are those of the scenario files)."""

    def by_name(self) -> dict[str, Var]:
        return {v.name: v for v in self.variables}


P, I, O = "parameter", "input", "output"  # noqa: E741 (FMI causality, one letter)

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
               lo=1.0, hi=1e9, whole=True)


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


# ---------------------------------------------------------------------------------------------
# The controller FMU: the sampled laws of controller/ in C (fmu_src/c/law.c)

#: Selector parameters of SmcController and their values (labels as in the scenario files).
CONTROLLER_ENUMS: dict[str, dict[str, int]] = {
    "family": {"robot": 0, "drive": 1},
    "controller_kind": {"suboptimal": 0, "super-twisting": 1, "smc1": 2, "pid": 3},
    "ref_kind": {"point-to-point": 0, "reversing": 1},
    "lambda_kind": {"constant": 0, "step": 1, "ramp": 2},
}
GAIN_MAX = 1e12           # every gain [its unit]: large enough for any sensible tuning, no overflow


def _selector(name: str, vr: int, start: int, what: str) -> Var:
    labels = ", ".join(f"{v} {k}" for k, v in CONTROLLER_ENUMS[name].items())
    return Var(name, vr, P, float(start), "1", f"{what}: {labels}", lo=0.0,
               hi=float(max(CONTROLLER_ENUMS[name].values())), whole=True)


def _flag(name: str, vr: int, start: float, what: str) -> Var:
    return Var(name, vr, P, start, "1", f"{what} (0 no, 1 yes)", lo=0.0, hi=1.0, whole=True)


def _gain(name: str, vr: int, start: float, unit: str, what: str) -> Var:
    return Var(name, vr, P, start, unit, what, lo=0.0, hi=GAIN_MAX)


def _channel(n: int, vr: int, d: dict) -> tuple[Var, ...]:
    """Parameters of channel n (1: u1, position -- also the drive's u; 2: u2, force)."""
    which = "u1 (the drive's u)" if n == 1 else "u2"
    return (
        Var(f"V_M{n}", vr, P, d["V_M"], "N/s",
            f"sub-optimal 2-SMC: maximal modulus V_M of du/dt, channel {which} (> 0)",
            lo=0.0, hi=GAIN_MAX),
        Var(f"alpha_star{n}", vr + 1, P, 0.5, "1",
            f"sub-optimal 2-SMC: modulation factor alpha* in (0, 1], channel {which}",
            lo=0.0, hi=1.0),
        Var(f"beta{n}", vr + 2, P, 0.5, "1", f"sub-optimal 2-SMC: anticipation factor beta in [0, 1), channel {which}",
            lo=0.0, hi=1.0),
        _gain(f"K{n}", vr + 3, d["K"], "N", f"first-order SMC gain K: u = u0 - K sign(s), channel {which}"),
        _gain(f"k1_{n}", vr + 4, d["k1"], d["k1_unit"],
              f"super-twisting gain k1 on sqrt(abs(s)) sign(s), channel {which}"),
        _gain(f"k2_{n}", vr + 5, d["k2"], "N/s", f"super-twisting gain k2: w' = -k2 sign(s), channel {which}"),
        _gain(f"kp{n}", vr + 6, d["kp"], d["kp_unit"], f"PID proportional gain, channel {which}"),
        _gain(f"ki{n}", vr + 7, d["ki"], d["ki_unit"], f"PID integral gain, channel {which}"),
        _gain(f"kd{n}", vr + 8, d["kd"], d["kd_unit"], f"PID derivative gain, channel {which}"),
        Var(f"u{n}_min", vr + 9, P, -100.0, "N", f"actuator limit: lowest {which} (< u{n}_max)",
            lo=-FORCE_N, hi=FORCE_N),
        Var(f"u{n}_max", vr + 10, P, 100.0, "N", f"actuator limit: highest {which}", lo=-FORCE_N, hi=FORCE_N),
    )


_CH1 = dict(V_M=60.0, K=10.0, k1=10.0, k1_unit="N/(m/s)^0.5", k2=60.0, kp=400.0, kp_unit="N/m",
            ki=400.0, ki_unit="N/(m.s)", kd=40.0, kd_unit="N.s/m")
_CH2 = dict(V_M=15.0, K=6.0, k1=5.0, k1_unit="N/(N.s)^0.5", k2=15.0, kp=1.0, kp_unit="1",
            ki=200.0, ki_unit="1/s", kd=0.0, kd_unit="s")

SMC_CONTROLLER = Model(
    name="SmcController",
    token="{6a1e4f0c-3b2d-4c8e-9f10-c0a5b7d2e101}",
    description="Sampled force/position controllers of G. Bartolini, E. Punta, 'Decoupling force and "
    "position control in constrained motion with friction': the sub-optimal second-order sliding-mode "
    "law on the sliding outputs (15) (known masses) or (16) with the adaptation law (robot, section 3), "
    "on s = x2 + c (x1 - x_ref) (one-DOF drive, section 2), and the baselines first-order SMC, "
    "super-twisting and PID. One law step per doStep at the communication point, its command held "
    "over the step (zero-order hold): the communication step is the control period",
    c_source="model_smc_controller.c",
    family="controller",
    support_sources=("law.c",),
    enums=CONTROLLER_ENUMS,
    variables=(
        # measurements (inputs); the robot reads q1, q1_dot, lambda (and u2_applied when adaptive),
        # the drive x1, x2
        Var("q1", 1, I, 0.0, "m", "robot: measured q1 (x of the end effector)", 1.0, lo=-POSITION_M, hi=POSITION_M),
        Var("q1_dot", 2, I, 0.0, "m/s", "robot: measured velocity of q1", 1.0, lo=-SPEED_M_S, hi=SPEED_M_S),
        Var("lambda", 3, I, 0.0, "N", "robot: measured normal force lambda", 10.0, lo=-FORCE_N, hi=FORCE_N),
        Var("u2_applied", 4, I, 0.0, "N", "robot, adaptive (16): the u2 that acted over the last control "
            "period (the plant's echo; in a direct loop the controller's own u2 output)", 10.0,
            lo=-FORCE_N, hi=FORCE_N),
        Var("x1", 5, I, 0.0, "m", "drive: measured position x1", 1.0, lo=-POSITION_M, hi=POSITION_M),
        Var("x2", 6, I, 0.0, "m/s", "drive: measured velocity x2", 1.0, lo=-SPEED_M_S, hi=SPEED_M_S),
        # commands and signals (outputs), held from one doStep to the next
        Var("u1", 7, O, 0.0, "N", "robot: tangential force command u1 of allocation (11)", 10.0),
        Var("u2", 8, O, 0.0, "N", "robot: normal force command u2 of allocation (11)", 10.0),
        Var("s1", 9, O, 0.0, "m/s", "robot: sliding output s1 = (q1' - q1d') + c (q1 - q1d) (15)", 1.0),
        Var("s2", 10, O, 0.0, "N.s", "robot: sliding output s2 (15) or (16)", 1.0),
        Var("q1_ref", 11, O, 0.0, "m", "robot: position reference q1d at the last sample", 1.0),
        Var("lambda_ref", 12, O, 0.0, "N", "robot: force reference lambda_d at the last sample", 10.0),
        Var("mbar_hat", 13, O, 0.0, "kg",
            "robot: estimate of mbar = gamma (m2 - m1)/k (constant unless adaptive)", 1.0),
        Var("gbar_hat", 14, O, 0.0, "N", "robot: estimate of gbar = m2 g/k (constant unless adaptive)", 10.0),
        Var("u", 15, O, 0.0, "N", "drive: actuator force command u", 1.0),
        Var("s", 16, O, 0.0, "m/s", "drive: sliding output s = x2 + c (x1 - x_ref)", 1.0),
        Var("x1_ref", 17, O, 0.0, "m", "drive: set point x_ref", 1.0),
        # parameters: which law, what it believes, references, gains, limits
        _selector("family", 18, 0, "plant family the law is for"),
        _selector("controller_kind", 19, 0, "channel law"),
        Var("m1", 20, P, 1.5, "kg", "robot: the controller's m1 (M = diag(m1, m2))", 1.0, lo=MASS_KG[0], hi=MASS_KG[1]),
        Var("m2", 21, P, 1.0, "kg", "robot: the controller's m2", 1.0, lo=MASS_KG[0], hi=MASS_KG[1]),
        Var("gamma", 22, P, 0.2, "1", "robot: slope of the constraint line y = gamma x", 1.0, lo=-10.0, hi=10.0),
        Var("g", 23, P, 9.81, "m/s2", "robot: gravitational acceleration along -y", 10.0, lo=0.0, hi=1e3),
        Var("c", 24, P, 5.0, "1/s", "sliding output slope: s1 = e' + c e (drive: s = x2 + c (x1 - x_ref))", 1.0,
            lo=0.0, hi=GAIN_MAX),
        _flag("decoupling", 25, 1.0, "robot (15): keep the -mbar (q1' - q1d') term of s2"),
        _flag("adaptive", 26, 0.0, "robot: sliding outputs (16) with the adaptation law, u2_applied measured"),
        _gain("gamma_m", 27, 1.0, "s3/m2", "robot, adaptive: adaptation gain on mbar_hat"),
        _gain("gamma_g", 28, 5.0, "1/s", "robot, adaptive: adaptation gain on gbar_hat (0: the paper's law)"),
        _selector("ref_kind", 29, 0, "robot: position reference q1d(t)"),
        Var("q_f", 30, P, 4.0, "m", "point-to-point: q1d = q_f [1 - (1 + w t + (w t)^2/2) e^(-w t)]", 1.0,
            lo=-POSITION_M, hi=POSITION_M),
        Var("w", 31, P, 1.5, "1/s", "point-to-point: rate w", 1.0, lo=0.0, hi=1e6),
        Var("q_0", 32, P, 0.0, "m", "reversing: q1d = q_0 + A (1 - cos(2 pi f t))", 1.0, lo=-POSITION_M, hi=POSITION_M),
        Var("amplitude", 33, P, 0.5, "m", "reversing: amplitude A", 1.0, lo=-POSITION_M, hi=POSITION_M),
        Var("frequency", 34, P, 0.5, "Hz", "reversing: frequency f", 1.0, lo=0.0, hi=1e6),
        _selector("lambda_kind", 35, 0, "robot: force reference lambda_d(t)"),
        Var("lambda_d", 36, P, 6.0, "N", "force reference (from t_change on: the step or ramp to lambda_end)", 10.0,
            lo=-FORCE_N, hi=FORCE_N),
        Var("lambda_end", 37, P, 0.0, "N", "step/ramp: final force reference", 10.0, lo=-FORCE_N, hi=FORCE_N),
        Var("t_change", 38, P, 0.0, "s", "step/ramp: time of the change", 1.0, lo=0.0, hi=1e9),
        Var("rate", 39, P, 1.0, "N/s", "ramp: slope abs(d lambda_d/dt) (> 0)", 1.0, lo=0.0, hi=GAIN_MAX),
        Var("u2_start", 40, P, 0.0, "N", "robot: u2(0) (u1(0) is gravity compensation g*/k = gamma m2 g/k)", 10.0,
            lo=-FORCE_N, hi=FORCE_N),
        Var("x_ref", 41, P, 1.0, "m", "drive: set point of x1", 1.0, lo=-POSITION_M, hi=POSITION_M),
        Var("u_start", 42, P, 0.0, "N", "drive: u(0)", 1.0, lo=-FORCE_N, hi=FORCE_N),
        *_channel(1, 43, _CH1),
        *_channel(2, 54, _CH2),
    ),
)

CONTROLLERS: dict[str, Model] = {SMC_CONTROLLER.name: SMC_CONTROLLER}
ALL_MODELS: dict[str, Model] = {**MODELS, **CONTROLLERS}
