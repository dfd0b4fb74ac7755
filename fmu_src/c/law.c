/* The sampled control laws (law.h): the C twin of the Python laws in controller/.
 *
 * Why operation for operation: the FMU must give the same doubles as the Python controller
 * (tests/test_controller_fmu.py proves it bit for bit).  IEEE 754 makes + - * / and sqrt
 * exact-rounded everywhere, so equal results need equal expressions in equal order; the
 * transcendental functions (exp, cos, sin, pow) are those of the platform's libm, which
 * CPython's math module and ``**`` also call.  Comments name the Python line each mirrors. */
#include <math.h>
#include <string.h>
#include "model.h"

#define PI 3.141592653589793   /* math.pi */

/* ---- helpers (controller/laws.py) ---------------------------------------------------- */

static double sign(double x) { return x > 0.0 ? 1.0 : (x < 0.0 ? -1.0 : 0.0); }

/* Limits.clip */
static double clip(const ChannelConfig *p, double u) { return u < p->lo ? p->lo : (u > p->hi ? p->hi : u); }

/* ---- the controller's model (controller/cartesian.py, RobotModel) ---------------------- */

static double kOf(const LawConfig *c) { return sqrt(1.0 + pow(c->gamma, 2.0)); }   /* gamma ** 2 */
double lawMbar(const LawConfig *c) { return c->gamma * (c->m2 - c->m1) / kOf(c); }
double lawGbar(const LawConfig *c) { return c->m2 * c->g / kOf(c); }
double lawGravityCompensation(const LawConfig *c) { return c->gamma * c->m2 * c->g / kOf(c); }

/* ---- references (controller/references.py) --------------------------------------------- */

/* q1d, q1d', q1d'' at t [s] (PointToPoint.at, Reversing.at). */
static void positionRef(const LawConfig *c, double t, double *q, double *qd, double *qdd) {
    if (c->ref_kind == ref_kind_point_to_point) {
        double w = c->w, x = c->w * t;
        double e = exp(-x);
        double k = 0.5 * c->q_f * w * w * w;
        *q = c->q_f * (1.0 - (1.0 + x + 0.5 * x * x) * e);
        *qd = k * t * t * e;
        *qdd = k * t * (2.0 - x) * e;
    } else {
        double om = 2.0 * PI * c->frequency;
        double a = c->amplitude, co = cos(om * t), si = sin(om * t);
        *q = c->q_0 + a * (1.0 - co);
        *qd = a * om * si;
        *qdd = a * om * om * co;
    }
}

/* lambda_d at t [s] (LambdaRef.at). */
static double forceRef(const LawConfig *c, double t) {
    if (c->lambda_kind == lambda_kind_constant || t < c->t_change) return c->lambda_d;
    if (c->lambda_kind == lambda_kind_step) return c->lambda_end;
    double span = c->lambda_end - c->lambda_d;
    double done = fabs(c->rate) * (t - c->t_change);
    if (done >= fabs(span)) return c->lambda_end;
    return c->lambda_d + copysign(done, span);
}

/* ---- one channel (controller/laws.py, controller/suboptimal.py) ------------------------ */

/* ExtremumDetector.update: the last extremal value of the sampled y1. */
static double detectorUpdate(ChannelState *c, double y1) {
    if (c->has_prev == 0.0) {
        c->y1M = y1;
    } else {
        double d = y1 - c->y1_prev;
        if (d != 0.0) {              /* a flat stretch (stuck mass) is no extremum */
            if (d * c->d_last < 0.0) c->y1M = c->y1_prev;
            c->d_last = d;
        }
    }
    c->y1_prev = y1;
    c->has_prev = 1.0;
    return c->y1M;
}

/* SubOptimal.step: v = -alpha V_M sign(y1 - beta y1M). */
static double subOptimalV(const ChannelConfig *p, ChannelState *c, double y1) {
    double y1M = detectorUpdate(c, y1);
    double sigma = y1 - p->beta * y1M;
    double alpha = sigma * (y1M - y1) > 0.0 ? p->alpha_star : 1.0;
    return sigma > 0.0 ? -alpha * p->V_M : (sigma < 0.0 ? alpha * p->V_M : 0.0);
}

/* The reset of every law: u(0) = u0 clipped, memory empty. */
static void channelReset(const ChannelConfig *p, ChannelState *c, double u0) {
    memset(c, 0, sizeof *c);
    c->u = c->u0 = c->w = clip(p, u0);
}

/* law.step(s, e, e_dot, dt) of the channel's kind; returns the new u. */
static double channelStep(const ChannelConfig *p, ChannelState *c, double s, double e,
                          double e_dot, double dt) {
    if (p->kind == controller_kind_suboptimal) {              /* SubOptimalLaw */
        c->v = p->direction * subOptimalV(p, c, s);
        c->u = clip(p, c->u + c->v * dt);                     /* u itself: clamping = anti-windup */
    } else if (p->kind == controller_kind_smc1) {             /* FirstOrderSMC */
        c->u = clip(p, c->u0 - p->direction * p->K * sign(s));
    } else if (p->kind == controller_kind_super_twisting) {   /* SuperTwisting */
        double sg = p->direction * sign(s);
        double raw = c->w - p->k1 * sqrt(fabs(s)) * sg;
        c->u = clip(p, raw);
        double dw = -p->k2 * sg * dt;
        if (c->u == raw || (raw > c->u) != (dw > 0)) c->w = clip(p, c->w + dw);
    } else {                                                  /* PIDLaw */
        double d = p->direction;
        double raw = c->u0 - d * (p->kp * e + p->ki * c->integral + p->kd * e_dot);
        c->u = clip(p, raw);
        int pushesOut = (raw > c->u && -d * e > 0) || (raw < c->u && -d * e < 0);
        if (!pushesOut) c->integral += e * dt;               /* conditional integration */
    }
    return c->u;
}

/* ---- the controllers (controller/cartesian.py, controller/friction1d.py) --------------- */

void lawReset(const LawConfig *cfg, LawState *s) {
    memset(s, 0, sizeof *s);
    channelReset(&cfg->ch[0], &s->ch[0], cfg->u_start[0]);
    channelReset(&cfg->ch[1], &s->ch[1], cfg->u_start[1]);
    s->mbar_hat = lawMbar(cfg);
    s->gbar_hat = lawGbar(cfg);
}

void lawInitialOutput(const LawConfig *cfg, const LawState *s, LawOutput *out) {
    out->u1 = s->ch[0].u;
    out->u2 = cfg->family == family_robot ? s->ch[1].u : 0.0;
    out->s1 = out->s2 = out->lambda_ref = 0.0;
    out->q1_ref = cfg->family == family_robot ? 0.0 : cfg->x_ref;   /* FrictionController.reset */
}

/* CartesianController._integrate: trapezoid on the smooth part, exact on the held part. */
static double integrate(LawState *s, double smooth, double held, double dt) {
    if (s->has_prev != 0.0) s->integral += (0.5 * (smooth + s->prev) - held) * dt;
    s->prev = smooth;
    s->has_prev = 1.0;
    return s->integral;
}

void lawRobotStep(const LawConfig *cfg, LawState *s, double t, double q1, double q1_dot,
                  double lambda, double u2_applied, double dt, LawOutput *out) {
    double qd, qd1, qd2, s2;
    positionRef(cfg, t, &qd, &qd1, &qd2);
    double lam_d = forceRef(cfg, t);
    double e = q1 - qd, e_dot = q1_dot - qd1;
    double s1 = e_dot + cfg->c * e;
    if (!cfg->adaptive) {                                    /* sliding outputs (15) */
        s2 = integrate(s, lambda - lam_d, 0.0, dt);
        if (cfg->decoupling) s2 -= lawMbar(cfg) * e_dot;
    } else {                                                 /* (16) and the adaptation law */
        double u2_hat = -lam_d + s->mbar_hat * qd2 + s->gbar_hat;
        s2 = integrate(s, u2_hat, u2_applied, dt);
        double lam_err = lambda - lam_d;                     /* _adapt, explicit Euler */
        s->mbar_hat += cfg->gamma_m * qd2 * lam_err * dt;
        s->gbar_hat += cfg->gamma_g * lam_err * dt;
    }
    out->u1 = channelStep(&cfg->ch[0], &s->ch[0], s1, e, e_dot, dt);
    out->u2 = channelStep(&cfg->ch[1], &s->ch[1], s2, lambda - lam_d, 0.0, dt);
    out->s1 = s1;
    out->s2 = s2;
    out->q1_ref = qd;
    out->lambda_ref = lam_d;
}

void lawDriveStep(const LawConfig *cfg, LawState *s, double x1, double x2, double dt, LawOutput *out) {
    double e = x1 - cfg->x_ref, e_dot = x2 - 0.0;            /* Setpoint: v_ref = 0 */
    double sv = e_dot + cfg->c * e;
    out->u1 = channelStep(&cfg->ch[0], &s->ch[0], sv, e, e_dot, dt);
    out->u2 = out->s2 = out->lambda_ref = 0.0;
    out->s1 = sv;
    out->q1_ref = cfg->x_ref;
}

/* ---- the memory, field by field ------------------------------------------------------- */

static void channelSave(const ChannelState *c, double *b) {
    b[0] = c->u; b[1] = c->v; b[2] = c->u0; b[3] = c->w; b[4] = c->integral;
    b[5] = c->y1M; b[6] = c->y1_prev; b[7] = c->d_last; b[8] = c->has_prev;
}

static void channelLoad(ChannelState *c, const double *b) {
    c->u = b[0]; c->v = b[1]; c->u0 = b[2]; c->w = b[3]; c->integral = b[4];
    c->y1M = b[5]; c->y1_prev = b[6]; c->d_last = b[7]; c->has_prev = b[8];
}

void lawSave(const LawState *s, double *b) {
    channelSave(&s->ch[0], b);
    channelSave(&s->ch[1], b + CHANNEL_STATE_FIELDS);
    b += 2 * CHANNEL_STATE_FIELDS;
    b[0] = s->integral; b[1] = s->prev; b[2] = s->has_prev; b[3] = s->mbar_hat; b[4] = s->gbar_hat;
}

void lawLoad(LawState *s, const double *b) {
    channelLoad(&s->ch[0], b);
    channelLoad(&s->ch[1], b + CHANNEL_STATE_FIELDS);
    b += 2 * CHANNEL_STATE_FIELDS;
    s->integral = b[0]; s->prev = b[1]; s->has_prev = b[2]; s->mbar_hat = b[3]; s->gbar_hat = b[4];
}
