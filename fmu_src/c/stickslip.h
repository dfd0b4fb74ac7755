/* Switch (stick/slip) friction integrator shared by the plant models.
 *
 * A one-degree-of-freedom mechanical coordinate (x, v) moves either in stick mode (v == 0.0
 * exactly, x frozen) or in slip mode with a fixed direction sigma = +1/-1.  The model supplies
 * three functions of its own physics; this file owns mode switching and event location. */
#ifndef SMC_STICKSLIP_H
#define SMC_STICKSLIP_H

typedef struct {
    /* Acceleration in slip with direction sigma at (x, v) on the smooth branch `branch` (+1/-1:
     * the sign of branchIndicator held over the piece being integrated; 0: the branch that is
     * consistent at (x, v)); returns 0 on success, nonzero when the slip equations have no
     * consistent solution (then the step fails). */
    int (*slipAccel)(const void *md, double x, double v, int sigma, int branch, double *a);
    /* Net non-friction force along the coordinate at rest (x, v = 0) [N]. */
    double (*appliedForce)(const void *md, double x);
    /* Static friction limit at rest [N], >= 0 (breakaway when |applied| exceeds it). */
    double (*staticLimit)(const void *md, double x);
    /* Optional (NULL: none): a continuous function of the slip state whose sign selects the
     * smooth branch of slipAccel (the robot: its normal force lambda, since friction is bounded
     * by |lambda|).  A sign change inside a step is a kink of the acceleration, located as an
     * event like a velocity zero crossing so that RK4 only ever integrates a smooth branch. */
    double (*branchIndicator)(const void *md, double x, double v, int sigma);
} SwitchPhysics;

/* Outcome of switchStep. */
typedef enum {
    SwitchOK = 0,
    SwitchNoSolution = 1,      /* slipAccel found no consistent solution (Painleve) */
    SwitchTooManyEvents = 2    /* more than SWITCH_MAX_EVENTS events in one step: not resolved */
} SwitchResult;

/* Events (velocity zero crossings, branch changes) one internal step may contain.  Held inputs
 * allow few: in the robot q1' obeys a first-order ODE in slip, so it is monotone (at most one
 * reversal and one lambda sign change); the drive reverses once per half period pi/omega and
 * RK4 is only stable for omega h < 2.8, i.e. at most one reversal in a resolved step.  More
 * events than this mean the step is far longer than the motion's time scale. */
#define SWITCH_MAX_EVENTS 8

typedef struct {
    double x;    /* position [m] */
    double v;    /* velocity [m/s]; exactly 0.0 in stick */
    int mode;    /* 0 stick, +1 / -1 slip direction */
} SwitchState;

/* Start at (x [m], v [m/s]): slipping in the direction of v, stuck when v == 0. */
void switchInit(SwitchState *s, double x, double v);

/* Advance by dt [s] (one internal step or its shortened remainder).  Never drops time: it
 * returns SwitchOK only with the state advanced by the whole dt; on any other result the state
 * is undefined and the caller restores it. */
SwitchResult switchStep(const SwitchPhysics *p, const void *md, SwitchState *s, double dt);

/* Stick test at rest: 1 if the static friction holds the applied force. */
int switchHolds(const SwitchPhysics *p, const void *md, double x);

/* The mode for the current inputs: s->mode in slip; in stick 0 while the static friction
 * holds, else the breakaway direction (the body slips from this instant on).  Outputs use it
 * so that they reflect inputs set since the last step (direct feedthrough). */
int switchMode(const SwitchPhysics *p, const void *md, const SwitchState *s);

#endif
