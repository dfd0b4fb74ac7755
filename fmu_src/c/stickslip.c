/* Switch friction model with located velocity zero-crossings.
 *
 * Why a switch model: the plant must hold a stuck body *exactly* still (q1_dot == 0.0,
 * q1 unchanged) while the applied force is within the static limit, and release it as soon as
 * the force exceeds that limit.  A Karnopp band or LuGre bristle model only approximates
 * this (creep, or a stiff ODE that needs tiny steps), and an implicit Moreau step hides the
 * crossing instant.  The switch model makes stick an exact algebraic mode: in stick nothing
 * is integrated, so the state cannot drift.
 *
 * In slip the direction sigma is fixed over a sub-step and the smooth slip ODE is integrated
 * with classical RK4.  If the velocity reaches or crosses zero inside the sub-step, the
 * crossing time is located on the RK4 solution itself (regula falsi, Illinois variant, seeded
 * with the locally-constant-acceleration estimate tau = -v/a, which is exact for pure Coulomb
 * friction), the body is put at rest at that instant, and the stick test decides: stay stuck
 * for the rest of the sub-step, or break away in the direction of the net applied force.
 * Because the mode is decided by a test at v == 0 instead of by sign(v), there is no
 * velocity chatter around zero. */
#include <math.h>
#include "stickslip.h"

#define MAX_EVENTS 4         /* mode switches handled inside one sub-step */
#define MAX_ROOT_ITER 60

static int rk4(const SwitchPhysics *p, const void *md, int sigma, double x, double v, double h,
               double *xo, double *vo) {
    /* stage i: velocity v_i and acceleration a_i = accel(x_i, v_i) */
    double a1, a2, a3, a4;
    if (p->slipAccel(md, x, v, sigma, &a1)) return 1;
    double v2 = v + 0.5 * h * a1;
    if (p->slipAccel(md, x + 0.5 * h * v, v2, sigma, &a2)) return 1;
    double v3 = v + 0.5 * h * a2;
    if (p->slipAccel(md, x + 0.5 * h * v2, v3, sigma, &a3)) return 1;
    double v4 = v + h * a3;
    if (p->slipAccel(md, x + h * v3, v4, sigma, &a4)) return 1;
    *xo = x + h / 6.0 * (v + 2.0 * v2 + 2.0 * v3 + v4);
    *vo = v + h / 6.0 * (a1 + 2.0 * a2 + 2.0 * a3 + a4);
    return 0;
}

void switchInit(SwitchState *s, double x, double v) {
    s->x = x;
    s->v = v;
    s->mode = v > 0.0 ? 1 : (v < 0.0 ? -1 : 0);
}

int switchHolds(const SwitchPhysics *p, const void *md, double x) {
    return fabs(p->appliedForce(md, x)) <= p->staticLimit(md, x);
}

int switchMode(const SwitchPhysics *p, const void *md, const SwitchState *s) {
    if (s->mode != 0 || switchHolds(p, md, s->x)) return s->mode;
    return p->appliedForce(md, s->x) > 0.0 ? 1 : -1;
}

/* Locate tau in (0, h] where sigma*v crosses zero on the RK4 solution from (x, v). */
static int locateCrossing(const SwitchPhysics *p, const void *md, const SwitchState *s,
                          double h, double fHi, double *tau) {
    double a0, lo = 0.0, hi = h, fLo = s->mode * s->v, xt, vt;
    if (p->slipAccel(md, s->x, s->v, s->mode, &a0)) return 1;
    double t = (a0 * s->mode < 0.0) ? -s->v / a0 : 0.5 * h;
    int side = 0;
    for (int i = 0; i < MAX_ROOT_ITER; i++) {
        if (!(t > lo && t < hi)) t = 0.5 * (lo + hi);
        if (rk4(p, md, s->mode, s->x, s->v, t, &xt, &vt)) return 1;
        double f = s->mode * vt;
        if (f > 0.0) { lo = t; fLo = f; if (side == -1) fHi *= 0.5; side = -1; }
        else { hi = t; fHi = f; if (side == 1) fLo *= 0.5; side = 1; }
        if (hi - lo <= 1e-15 * h || f == 0.0) break;
        t = lo + (hi - lo) * fLo / (fLo - fHi);   /* regula falsi on [lo, hi] */
    }
    *tau = hi;   /* first instant known to be at or past the crossing */
    return 0;
}

int switchStep(const SwitchPhysics *p, const void *md, SwitchState *s, double dt) {
    double remaining = dt;
    for (int event = 0; event < MAX_EVENTS && remaining > 0.0; event++) {
        if (s->mode == 0) {
            s->mode = switchMode(p, md, s);   /* breakaway, or ... */
            if (s->mode == 0) return 0;       /* ... stays exactly stuck */
        }
        double xn, vn, tau;
        if (rk4(p, md, s->mode, s->x, s->v, remaining, &xn, &vn)) return 1;
        if (s->mode * vn > 0.0) { s->x = xn; s->v = vn; return 0; }
        if (s->v == 0.0) {
            /* Just broke away yet the velocity does not grow: the slip equations contradict
             * the breakaway test (cannot happen for consistent physics); rest at zero. */
            s->mode = 0;
            return 0;
        }
        if (locateCrossing(p, md, s, remaining, s->mode * vn, &tau)) return 1;
        if (rk4(p, md, s->mode, s->x, s->v, tau, &xn, &vn)) return 1;
        s->x = xn;
        s->v = 0.0;
        s->mode = 0;
        remaining -= tau;
    }
    return 0;
}
