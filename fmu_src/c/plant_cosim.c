/* The plant family's part of doStep and of the FMU state (model.h, family* hooks).
 *
 * A plant integrates on a fixed internal grid t0 + n h_internal (never accumulated): a
 * communication step takes the sub-steps up to the first grid point at or after its end (a
 * shortened last one when the end is off the grid), at most max_internal_steps of them.  Its
 * own state is the stick/slip coordinate of stickslip.c: position, velocity, mode. */
#include <math.h>
#include <stdio.h>
#include "model.h"

Status familyStep(ModelInstance *inst, double tc, double step, char *why, size_t size) {
    ModelData *md = &inst->md;
    double h = P(h_internal), tEnd = tc + step, t = inst->time, limit = P(max_internal_steps);
    double tolH = 1e-9 * h;
    /* Sub-steps to take: up to the first grid point at or after tEnd (within the grid
     * tolerance), counted from the last grid point passed. */
    double need = ceil((tEnd - inst->startTime) / h - 1e-9) - (double)inst->nSteps;
    if (need > limit) {
        snprintf(why, size, "a step of %g s needs about %.0f internal steps of h_internal = %g s, "
                 "more than max_internal_steps = %.0f (use shorter communication steps or raise "
                 "max_internal_steps)", step, need, h, limit);
        return Discard;
    }
    for (double taken = 0.0; t < tEnd; taken += 1.0) {
        double tNext = inst->startTime + (double)(inst->nSteps + 1) * h;
        if (tNext > tEnd - tolH) {
            if (fabs(tNext - tEnd) <= tolH) inst->nSteps++;   /* lands on the grid point */
            tNext = tEnd;                                    /* else: shortened last sub-step */
        } else {
            inst->nSteps++;
        }
        /* The estimate above can only be exceeded when t is so large that h is below its
         * resolution (no progress per sub-step): never loop on it. */
        if (taken > limit + 1.0) {
            snprintf(why, size, "no progress: h_internal = %g s is below the resolution of "
                     "t = %.17g", h, t);
            return Discard;
        }
        SwitchResult r = tNext > t ? modelStep(md, tNext - t) : SwitchOK;
        if (r == SwitchNoSolution) {
            logError(inst, "%s: slip equations have no consistent solution at t = %.17g",
                     MODEL_IDENTIFIER, t);
            return Error;
        }
        if (r == SwitchTooManyEvents) {
            snprintf(why, size, "more than %d stick/slip events in the internal step from "
                     "t = %.17g (h_internal = %g s does not resolve the motion)", SWITCH_MAX_EVENTS,
                     t, h);
            return Discard;
        }
        if (!isfinite(md->s.x) || !isfinite(md->s.v)) {
            snprintf(why, size, "the state would not be finite after t = %.17g "
                     "(position %g, velocity %g)", t, md->s.x, md->s.v);
            return Discard;
        }
        t = tNext;
    }
    return OK;
}

/* ---- FMU state: position, velocity, mode ------------------------------------------------ */

size_t familyStateSize(void) { return 3; }

void familySaveState(const ModelInstance *inst, double *b) {
    b[0] = inst->md.s.x; b[1] = inst->md.s.v; b[2] = inst->md.s.mode;
}

int familyLoadState(ModelInstance *inst, const double *b) {
    int mode = (int)b[2];
    if (mode < -1 || mode > 1 || b[2] != mode) return 0;
    inst->md.s.x = b[0]; inst->md.s.v = b[1]; inst->md.s.mode = mode;
    return 1;
}

/* Finite, v == 0 exactly in stick, the slip direction that of v, and time on the internal grid. */
Status familyStateValid(ModelInstance *inst, const char *what) {
    const ModelData *md = &inst->md;
    const SwitchState *s = &md->s;
    if (!isfinite(s->x) || !isfinite(s->v) || (s->mode == 0 && s->v != 0.0) || s->mode * s->v < 0.0) {
        logError(inst, "%s: FMU state is inconsistent (time %g, start %g, position %g, velocity %g, "
                 "mode %d)", what, inst->time, inst->startTime, s->x, s->v, s->mode);
        return Error;
    }
    if (inst->state & (StateStepMode | StateTerminated)) {
        double h = P(h_internal), grid = inst->startTime + (double)inst->nSteps * h;
        double tol = 1e-9 * h + timeTolerance(inst->time);
        if (!(inst->time >= grid - tol && inst->time <= grid + h + tol)) {
            logError(inst, "%s: time %.17g is not on the internal grid at step %.0f of %g s from %.17g",
                     what, inst->time, (double)inst->nSteps, h, inst->startTime);
            return Error;
        }
    }
    return OK;
}
