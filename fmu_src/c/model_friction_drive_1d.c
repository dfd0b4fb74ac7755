/* FrictionDrive1D: the one-DOF system of Bartolini & Punta, section 2,
 *     x1' = x2,  x2' = f(x1, x2) + g(x1) u - C(x2) sign(x2),
 * with the documented choice of a mass m on a spring k_s with viscous damping b:
 *     f(x1, x2) = -(k_s x1 + b x2)/m,  g(x1) = 1/m,
 * and the Stribeck friction force C(x2) = Cc + (Cs - Cc) exp(-(x2/v_s)^2) [N] (the paper's
 * C is this force divided by m).  Stick/slip is handled by the switch model of stickslip.c
 * (why: see there): at rest the body stays stuck while |u - k_s x1| <= Cs. */
#include <math.h>
#include "model.h"

static double stribeck(const ModelData *md, double v) {
    double r = v / P(v_s);
    return P(Cc) + (P(Cs) - P(Cc)) * exp(-r * r);
}

static int slipAccel(const void *p, double x, double v, int sigma, int branch, double *a) {
    const ModelData *md = p;
    (void)branch;   /* smooth in slip: one branch */
    *a = (-P(k_s) * x - P(b) * v + P(u) - sigma * stribeck(md, v)) / P(m);
    return 0;
}

static double appliedForce(const void *p, double x) {
    const ModelData *md = p;
    return P(u) - P(k_s) * x;
}

static double staticLimit(const void *p, double x) {
    const ModelData *md = p;
    (void)x;
    return P(Cs);
}

static const SwitchPhysics PHYSICS = {slipAccel, appliedForce, staticLimit, NULL};

/* The declared ranges are checked by cosim.c; here only what relates two parameters. */
Status modelCheckParameters(ModelInstance *inst) {
    const ModelData *md = &inst->md;
    Status status = OK;
    REQUIRE(P(Cs) >= P(Cc), Cs, "must be >= Cc");
    return status;
}

void modelInitialize(ModelData *md) { switchInit(&md->s, P(x1_start), P(x2_start)); }

SwitchResult modelStep(ModelData *md, double dt) { return switchStep(&PHYSICS, md, &md->s, dt); }

void modelOutputs(ModelData *md) {
    const SwitchState *s = &md->s;
    int mode = switchMode(&PHYSICS, md, s);   /* of the current inputs, not of the last step */
    P(x1) = s->x;
    P(x2) = s->v;
    P(friction) = mode == ModeStick ? -appliedForce(md, s->x) : -mode * stribeck(md, s->v);
    P(stuck) = mode == ModeStick ? 1.0 : 0.0;
}
