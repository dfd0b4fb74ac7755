/* ConstrainedRobot: planar Cartesian robot q = (x, y), M = diag(m1, m2), gravity along -y,
 * bilateral constraint y = gamma x (Bartolini & Punta, section 3; the mass of 3.1 when m1 = m2).
 *
 * Formulation in Cartesian coordinates with the normal force as Lagrange multiplier:
 *     M q'' = tau + [0, -m2 g]' + J' lambda + t F_t,   J q'' = 0 (constraint),
 *     J = [-gamma, 1]/k, t = [1, gamma]'/k (unit tangent), k = sqrt(1 + gamma^2),
 *     tau = H u1/k + J' u2 (allocation (11)), H = [1, gamma]'.
 * With q'' = H q1'' (from the constraint) the two projections of the Cartesian equation on
 * t and on J' give, without any approximation,
 *     (m1 + gamma^2 m2) q1'' = k u1 - gamma m2 g + k F_t          (tangential)
 *     lambda = gamma (m2 - m1)/k q1'' + m2 g/k - u2                (normal)
 * The tangential friction of the switch model (stickslip.c) in slip with direction sigma is
 *     F_t = -sigma C(v_t) |lambda| - b v_t,   v_t = k q1' (speed along the line),
 *     C(v_t) = mu + (mu_s - mu) exp(-(v_t/v_s)^2)  (Stribeck; mu_s = mu gives pure Coulomb).
 *
 * Algebraic loop q1'' <-> |lambda| in slip, solved in closed form: substituting q1'' gives
 *     lambda = lambda0 - c |lambda|,  c = sigma k C mbar / m*,  mbar = gamma (m2 - m1)/k,
 * where lambda0 is the normal force without friction.  The two candidate linear systems are
 * sign(lambda) = +1: lambda = lambda0/(1 + c), consistent iff lambda0 >= 0, and
 * sign(lambda) = -1: lambda = lambda0/(1 - c), consistent iff lambda0 < 0.
 * For |c| < 1 exactly one candidate is consistent, chosen by sign(lambda0).  For |c| >= 1
 * (the Painleve paradox: friction moment beats inertia) both or neither would be consistent
 * and the rigid model has no unique solution; modelCheckParameters rejects such parameter
 * sets (k mu_s |mbar| >= m*), so it never happens during a step. */
#include <math.h>
#include "model.h"

static double kOf(const ModelData *md) { return sqrt(1.0 + P(gamma) * P(gamma)); }
static double mStar(const ModelData *md) { return P(m1) + P(gamma) * P(gamma) * P(m2); }
static double mBar(const ModelData *md) { return P(gamma) * (P(m2) - P(m1)) / kOf(md); }
static double gBar(const ModelData *md) { return P(m2) * P(g) / kOf(md); }
static double gStar(const ModelData *md) { return P(gamma) * P(m2) * P(g); }

/* Friction coefficient C(v_t) with the Stribeck bump; v_t is the tangential speed [m/s]. */
static double stribeck(const ModelData *md, double vt) {
    double r = vt / P(v_s);
    return P(mu) + (P(mu_s) - P(mu)) * exp(-r * r);
}

/* m* q1'' without Coulomb friction at speed v [m/s]: k u1 - g* - k b v_t. */
static double drive(const ModelData *md, double v) {
    double k = kOf(md);
    return k * P(u1) - gStar(md) - k * P(b) * (k * v);
}

/* Normal force without friction, lambda0 = lambda + c |lambda| (see the top), for the given
 * drive: it has the sign of lambda, because 1 + c s > 0 for both s (modelCheckParameters
 * rejects the Painleve case). */
static double lambdaFree(const ModelData *md, double drv) {
    return mBar(md) * drv / mStar(md) + gBar(md) - P(u2);
}

/* Slip: closed-form solution of the loop on the branch s = sign(lambda) (0: the consistent
 * one, sign(lambda0)); returns q1'' and lambda. */
static int slipSolve(const ModelData *md, double v, int sigma, int branch, double *a, double *lambda) {
    double k = kOf(md), C = stribeck(md, k * v), drv = drive(md, v), lambda0 = lambdaFree(md, drv);
    double c = sigma * k * C * mBar(md) / mStar(md);
    double s = branch ? branch : (lambda0 >= 0.0 ? 1.0 : -1.0);
    if (1.0 + c * s <= 0.0) return 1;                              /* Painleve: no solution */
    *lambda = lambda0 / (1.0 + c * s);
    *a = (drv - sigma * k * C * s * *lambda) / mStar(md);          /* s lambda = |lambda| */
    return 0;
}

static int slipAccel(const void *p, double x, double v, int sigma, int branch, double *a) {
    double lambda;
    (void)x;
    return slipSolve((const ModelData *)p, v, sigma, branch, a, &lambda);
}

/* Branch indicator: lambda changes sign where lambda0 does (b > 0 and m1 != m2 make it depend
 * on the speed, so it can change sign during slip). */
static double normalForce(const void *p, double x, double v, int sigma) {
    (void)x; (void)sigma;
    const ModelData *md = p;
    return lambdaFree(md, drive(md, v));
}

/* Tangential force of inputs and gravity: t'(tau + G) = u1 - gamma m2 g / k. */
static double appliedForce(const void *p, double x) {
    const ModelData *md = p;
    (void)x;
    return P(u1) - gStar(md) / kOf(md);
}

/* At rest q1'' = 0, so lambda = gbar - u2 and the static limit is mu_s |lambda|. */
static double staticLimit(const void *p, double x) {
    const ModelData *md = p;
    (void)x;
    return P(mu_s) * fabs(gBar(md) - P(u2));
}

static const SwitchPhysics PHYSICS = {slipAccel, appliedForce, staticLimit, normalForce};

Status modelCheckParameters(ModelInstance *inst) {
    const ModelData *md = &inst->md;
    Status status = OK;
    /* The declared ranges are checked by cosim.c; here only what relates parameters. */
    REQUIRE(P(mu_s) >= P(mu), mu_s, "must be >= mu");
    if (status == OK && kOf(md) * P(mu_s) * fabs(mBar(md)) >= mStar(md)) {
        logError(inst, "parameters mu_s = %.17g, m1 = %.17g, m2 = %.17g, gamma = %.17g: "
                 "k mu_s |mbar| >= m* (Painleve case, no unique slip solution)",
                 P(mu_s), P(m1), P(m2), P(gamma));
        status = Error;
    }
    return status;
}

void modelInitialize(ModelData *md) { switchInit(&md->s, P(q1_start), P(q1_dot_start)); }

SwitchResult modelStep(ModelData *md, double dt) { return switchStep(&PHYSICS, md, &md->s, dt); }

void modelOutputs(ModelData *md) {
    double k = kOf(md), a = 0.0, lambda, friction;
    const SwitchState *s = &md->s;
    int mode = switchMode(&PHYSICS, md, s);   /* of the current inputs, not of the last step */
    if (mode == ModeStick) {
        lambda = gBar(md) - P(u2);
        friction = -appliedForce(md, s->x);   /* static friction balances the applied force */
    } else {
        if (slipSolve(md, s->v, mode, 0, &a, &lambda)) lambda = NAN;
        friction = -mode * stribeck(md, k * s->v) * fabs(lambda) - P(b) * k * s->v;
    }
    P(q1) = s->x;
    P(q2) = P(gamma) * s->x;
    P(q1_dot) = s->v;
    P(lambda) = lambda;
    P(friction) = friction;
    P(stuck) = mode == ModeStick ? 1.0 : 0.0;
}
