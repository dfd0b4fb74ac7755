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
 * velocity chatter around zero.
 *
 * A model may also name a branch indicator (the robot's normal force lambda): where it changes
 * sign the slip acceleration has a kink (friction ~ |lambda|).  RK4 across a kink loses its
 * order, so the crossing is located the same way and the step is split there; each piece is
 * integrated on one smooth branch (held fixed, its analytic continuation used by stages that
 * overshoot slightly), and the branch flips at the located instant.
 *
 * No time is ever dropped: a step either advances by its whole dt or fails.  It fails when
 * more than SWITCH_MAX_EVENTS events fall into one internal step.  Continuing would be wrong
 * twice over: so many events mean the fixed step is far longer than the motion's time scale
 * (see stickslip.h), so the RK4 pieces are not an approximation of the physics any more, and
 * an unbounded event loop can hang on an accumulation of events.  The FMU (cosim.c) then
 * refuses the communication step with Discard and keeps the state of its start: the FMI
 * meaning of Discard in doStep is that the step was not (fully) computed and the master may
 * retry differently, while OK would claim that tc + h was reached with the model's accuracy. */
#include <math.h>
#include "stickslip.h"

#define MAX_ROOT_ITER 60

/* One slip piece: the physics, the start point and the discrete state held over it. */
typedef struct {
    const SwitchPhysics *p;
    const void *md;
    double x, v;     /* start [m], [m/s] */
    int sigma;       /* slip direction */
    int branch;      /* sign of the branch indicator held over the piece (0: no indicator) */
} Piece;

static int rk4(const Piece *pc, double h, double *xo, double *vo) {
    /* stage i: velocity v_i and acceleration a_i = accel(x_i, v_i) */
    const SwitchPhysics *p = pc->p;
    double a1, a2, a3, a4, x = pc->x, v = pc->v;
    int s = pc->sigma, b = pc->branch;
    if (p->slipAccel(pc->md, x, v, s, b, &a1)) return 1;
    double v2 = v + 0.5 * h * a1;
    if (p->slipAccel(pc->md, x + 0.5 * h * v, v2, s, b, &a2)) return 1;
    double v3 = v + 0.5 * h * a2;
    if (p->slipAccel(pc->md, x + 0.5 * h * v2, v3, s, b, &a3)) return 1;
    double v4 = v + h * a3;
    if (p->slipAccel(pc->md, x + h * v3, v4, s, b, &a4)) return 1;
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

/* ---- event functions: positive inside the piece, <= 0 at or past its end ---------------- */

typedef double (*EventFn)(const Piece *pc, double x, double v);

static double velocityEvent(const Piece *pc, double x, double v) { (void)x; return pc->sigma * v; }

static double branchEvent(const Piece *pc, double x, double v) {
    return pc->branch * pc->p->branchIndicator(pc->md, x, v, pc->sigma);
}

/* The branch at (x, v): the sign of the indicator, +1 at 0 (and 0 without an indicator). */
static int branchAt(const SwitchPhysics *p, const void *md, double x, double v, int sigma) {
    if (!p->branchIndicator) return 0;
    return p->branchIndicator(md, x, v, sigma) >= 0.0 ? 1 : -1;
}

/* Locate tau in (0, h] where ev crosses zero on the RK4 solution of the piece (regula falsi,
 * Illinois variant, started at the guess t). fLo = ev at 0 (> 0 or 0), fHi = ev at h (<= 0). */
static int locate(const Piece *pc, EventFn ev, double h, double t, double fLo, double fHi,
                  double *tau) {
    double lo = 0.0, hi = h, xt, vt;
    int side = 0;
    for (int i = 0; i < MAX_ROOT_ITER; i++) {
        if (!(t > lo && t < hi)) t = 0.5 * (lo + hi);
        if (rk4(pc, t, &xt, &vt)) return 1;
        double f = ev(pc, xt, vt);
        if (f > 0.0) { lo = t; fLo = f; if (side == -1) fHi *= 0.5; side = -1; }
        else { hi = t; fHi = f; if (side == 1) fLo *= 0.5; side = 1; }
        if (hi - lo <= 1e-15 * h || f == 0.0) break;
        t = lo + (hi - lo) * fLo / (fLo - fHi);   /* regula falsi on [lo, hi] */
    }
    *tau = hi;   /* first instant known to be at or past the crossing */
    return 0;
}

/* Velocity crossing, seeded with the locally-constant-acceleration estimate tau = -v/a (exact
 * for pure Coulomb friction). */
static int locateStop(const Piece *pc, double h, double fHi, double *tau) {
    double a0;
    if (pc->p->slipAccel(pc->md, pc->x, pc->v, pc->sigma, pc->branch, &a0)) return 1;
    double t = (a0 * pc->sigma < 0.0) ? -pc->v / a0 : 0.5 * h;
    return locate(pc, velocityEvent, h, t, pc->sigma * pc->v, fHi, tau);
}

static int locateBranch(const Piece *pc, double h, double fHi, double *tau) {
    double f0 = branchEvent(pc, pc->x, pc->v);
    return locate(pc, branchEvent, h, h * f0 / (f0 - fHi), f0, fHi, tau);
}

SwitchResult switchStep(const SwitchPhysics *p, const void *md, SwitchState *s, double dt) {
    double remaining = dt;
    int flipped = 0;   /* the last event was a branch change: the branch is known, not tested */
    Piece pc = {p, md, 0.0, 0.0, 0, 0};
    for (int event = 0; event <= SWITCH_MAX_EVENTS; event++) {
        if (s->mode == 0) {
            s->mode = switchMode(p, md, s);   /* breakaway, or ... */
            if (s->mode == 0) return SwitchOK;   /* ... stays exactly stuck */
        }
        pc.x = s->x; pc.v = s->v; pc.sigma = s->mode;
        pc.branch = flipped ? -pc.branch : branchAt(p, md, s->x, s->v, s->mode);
        flipped = 0;
        double xn, vn, tauStop = INFINITY, tauBranch = INFINITY;
        if (rk4(&pc, remaining, &xn, &vn)) return SwitchNoSolution;
        double fStop = velocityEvent(&pc, xn, vn), fBranch = pc.branch ? branchEvent(&pc, xn, vn) : 0.0;
        if (!(fStop <= 0.0) && !(fBranch < 0.0)) {   /* no event (or NaN: the caller checks) */
            s->x = xn; s->v = vn;
            return SwitchOK;
        }
        if (fStop <= 0.0 && s->v == 0.0) {
            double a0;
            if (p->slipAccel(md, s->x, 0.0, s->mode, pc.branch, &a0)) return SwitchNoSolution;
            if (!(s->mode * a0 > 0.0)) {
                /* Just broke away yet the velocity does not grow: the slip equations contradict
                 * the breakaway test (cannot happen for consistent physics); rest at zero. */
                s->mode = 0;
                return SwitchOK;
            }   /* else it grew and came back to zero within the step (a spring): locate that */
        }
        if (event == SWITCH_MAX_EVENTS) break;   /* one more event than a resolved step has */
        if (fStop <= 0.0 && locateStop(&pc, remaining, fStop, &tauStop)) return SwitchNoSolution;
        if (fBranch < 0.0 && locateBranch(&pc, remaining, fBranch, &tauBranch)) return SwitchNoSolution;
        double tau = fmin(tauStop, tauBranch);
        if (rk4(&pc, tau, &xn, &vn)) return SwitchNoSolution;
        s->x = xn;
        if (tauBranch < tauStop) {
            s->v = vn;           /* still slipping: only the branch of the friction bound flips */
            flipped = 1;
        } else {
            s->v = 0.0;
            s->mode = 0;
        }
        remaining -= tau;
        if (!(remaining > 0.0)) return SwitchOK;
    }
    return SwitchTooManyEvents;
}
