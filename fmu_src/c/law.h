/* The sampled control laws of controller/ in C: configuration, memory and one step.
 *
 * A mirror of the Python laws, operation for operation (controller/suboptimal.py, laws.py,
 * cartesian.py, friction1d.py, references.py), so that both give the same doubles: every
 * expression keeps Python's evaluation order and calls the same libm functions (exp, cos, sin,
 * sqrt, pow).  Nothing here knows FMI or the variable table (model_smc_controller.c maps them).
 * Every field of the memory is a double, so the FMU state is saved field by field. */
#ifndef SMC_LAW_H
#define SMC_LAW_H

/* One channel's law (controller/laws.py): kind, the sign of its control gain, its limits. */
typedef struct {
    int kind;               /* controller_kind_* of vars.h */
    double direction;       /* +1 position channel, -1 force channel (s2'' = -v2 + ...) */
    double lo, hi;          /* actuator limits [N] */
    double V_M, alpha_star, beta;   /* sub-optimal 2-SMC */
    double K;                       /* first-order SMC */
    double k1, k2;                  /* super-twisting */
    double kp, ki, kd;              /* PID */
} ChannelConfig;

/* The memory of one channel (the union of what the four laws keep). */
typedef struct {
    double u;         /* the command [N], held between samples */
    double v;         /* sub-optimal: du/dt of the last step [N/s] */
    double u0;        /* smc1, PID: the nominal input the law acts around [N] */
    double w;         /* super-twisting: the integral term [N] */
    double integral;  /* PID: integral of the error */
    double y1M;       /* sub-optimal: last extremal value of s */
    double y1_prev;   /* sub-optimal: s at the previous sample */
    double d_last;    /* sub-optimal: last nonzero increment of s */
    double has_prev;  /* sub-optimal: 1 once a sample was seen */
} ChannelState;
#define CHANNEL_STATE_FIELDS 9

/* Everything the laws need besides the measurement (from the parameters). */
typedef struct {
    int family, adaptive, decoupling;
    double m1, m2, gamma, g, c, gamma_m, gamma_g;
    int ref_kind;
    double q_f, w, q_0, amplitude, frequency;
    int lambda_kind;
    double lambda_d, lambda_end, t_change, rate;
    double x_ref;
    double u_start[2];      /* u(0) before clipping: robot g* / k and u2_start; drive u_start */
    ChannelConfig ch[2];
} LawConfig;

/* The controller's memory: channels, the integral of s2 and the adaptive estimates. */
typedef struct {
    ChannelState ch[2];
    double integral;    /* s2 up to the last sample [N s] */
    double prev;        /* integrand of s2 at the previous sample */
    double has_prev;    /* 1 once a sample was seen */
    double mbar_hat;    /* [kg] */
    double gbar_hat;    /* [N] */
} LawState;
#define LAW_STATE_FIELDS (2 * CHANNEL_STATE_FIELDS + 5)

/* What one sample gives (the robot: all; the drive: u1 = u, s1 = s, q1_ref = x1_ref). */
typedef struct {
    double u1, u2, s1, s2, q1_ref, lambda_ref;
} LawOutput;

/* mbar = gamma (m2 - m1)/k and gbar = m2 g/k of the controller's model [kg], [N]. */
double lawMbar(const LawConfig *cfg);
double lawGbar(const LawConfig *cfg);
/* u1(0) of the robot: gravity compensation g* / k = gamma m2 g / k [N]. */
double lawGravityCompensation(const LawConfig *cfg);

/* Back to t = 0 (Python reset()): commands u(0) clipped, detectors and integrals empty. */
void lawReset(const LawConfig *cfg, LawState *s);
/* The commands before the first sample (initial_command() and signals() of Python). */
void lawInitialOutput(const LawConfig *cfg, const LawState *s, LawOutput *out);
/* One control period of the robot (CartesianController.step): sample at t [s], dt [s]. */
void lawRobotStep(const LawConfig *cfg, LawState *s, double t, double q1, double q1_dot,
                  double lambda, double u2_applied, double dt, LawOutput *out);
/* One control period of the drive (FrictionController.step). */
void lawDriveStep(const LawConfig *cfg, LawState *s, double x1, double x2, double dt, LawOutput *out);

/* Field by field (de)serialization of the memory, LAW_STATE_FIELDS doubles. */
void lawSave(const LawState *s, double *b);
void lawLoad(LawState *s, const double *b);

#endif
