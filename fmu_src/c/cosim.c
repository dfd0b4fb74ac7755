/* FMI-version-independent part of the co-simulation FMUs: instance life cycle, logging,
 * get/set by value reference, the fixed-step doStep loop and FMU state (de)serialization.
 * The shims (fmi2_shim.c, fmi3_shim.c) translate types and check the calling sequence. */
#include <float.h>
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include "model.h"

/* ---- logging ---------------------------------------------------------------------- */

static void logVa(ModelInstance *inst, Status status, const char *category, const char *fmt,
                  va_list ap) {
    char buf[1024];
    if (!inst || !inst->log) return;             /* no logger given: stay silent */
    if (status == OK && !inst->loggingOn) return;
    vsnprintf(buf, sizeof buf, fmt, ap);
    inst->log(inst, status, category, buf);
}

void logError(ModelInstance *inst, const char *fmt, ...) {
    va_list ap;
    va_start(ap, fmt);
    logVa(inst, Error, "logStatusError", fmt, ap);
    va_end(ap);
}

void logInfo(ModelInstance *inst, const char *fmt, ...) {
    va_list ap;
    va_start(ap, fmt);
    logVa(inst, OK, "logAll", fmt, ap);
    va_end(ap);
}

/* ---- calling sequence -------------------------------------------------------------- */

const char *stateName(ModelState s) {
    switch (s) {
    case StateInstantiated: return "Instantiated";
    case StateInitializationMode: return "InitializationMode";
    case StateStepMode: return "StepMode";
    case StateTerminated: return "Terminated";
    case StateError: return "Error";
    case StateFatal: return "Fatal";
    }
    return "?";
}

/* Returns 1 if inst->state is in the mask; otherwise logs expected and actual states. */
int checkState(ModelInstance *inst, const char *fname, int allowed) {
    char expected[200] = "";
    if (inst->state & allowed) return 1;
    for (int bit = 1; bit <= StateFatal; bit <<= 1) {
        if (!(allowed & bit)) continue;
        if (expected[0]) strncat(expected, "|", sizeof expected - strlen(expected) - 1);
        strncat(expected, stateName((ModelState)bit), sizeof expected - strlen(expected) - 1);
    }
    logError(inst, "%s: illegal call sequence: expected state %s, actual state %s", fname,
             expected[0] ? expected : "(none)", stateName(inst->state));
    return 0;
}

/* ---- life cycle ---------------------------------------------------------------------- */

static void setStartValues(ModelData *md) {
    memset(md, 0, sizeof *md);
    for (int vr = 0; vr < N_VR; vr++) md->v[vr] = VARS[vr].start;
    modelInitialize(md);
}

ModelInstance *createInstance(const char *name, LogFunction log, const void *context,
                              const void *logger, int loggingOn) {
    ModelInstance *inst = calloc(1, sizeof *inst);
    if (!inst) return NULL;
    size_t len = strlen(name ? name : "");
    inst->instanceName = malloc(len + 1);
    if (!inst->instanceName) { free(inst); return NULL; }
    memcpy(inst->instanceName, name ? name : "", len + 1);
    inst->log = log;
    inst->fmiContext = context;
    inst->fmiLogger = logger;
    inst->loggingOn = loggingOn;
    resetInstance(inst);
    return inst;
}

void freeInstance(ModelInstance *inst) {
    if (!inst) return;
    free(inst->instanceName);
    free(inst);
}

void resetInstance(ModelInstance *inst) {
    inst->state = StateInstantiated;
    inst->startTime = inst->time = 0.0;
    inst->nSteps = 0;
    setStartValues(&inst->md);
}

/* ---- values ----------------------------------------------------------------------- */

Status getFloat64(ModelInstance *inst, const unsigned int vr[], size_t n, double values[]) {
    if (n > 0 && (!vr || !values)) { logError(inst, "get: NULL array"); return Error; }
    if (inst->state & (StateInstantiated | StateInitializationMode)) modelInitialize(&inst->md);
    modelOutputs(&inst->md);
    inst->md.v[0] = inst->time;
    for (size_t i = 0; i < n; i++) {
        if (vr[i] >= N_VR) {
            logError(inst, "get: unknown value reference %u (valid: 0..%d)", vr[i], N_VR - 1);
            return Error;
        }
        values[i] = inst->md.v[vr[i]];
    }
    return OK;
}

/* Which variables may be set in the current state (FMI: parameters with variability fixed
 * before the end of initialization, inputs also in step mode, outputs and time never). */
static int settable(ModelInstance *inst, unsigned int vr) {
    char kind = VARS[vr].kind;
    if (kind == 'p') return (inst->state & (StateInstantiated | StateInitializationMode)) != 0;
    if (kind == 'i')
        return (inst->state & (StateInstantiated | StateInitializationMode | StateStepMode)) != 0;
    return 0;
}

Status setFloat64(ModelInstance *inst, const unsigned int vr[], size_t n, const double values[]) {
    if (n > 0 && (!vr || !values)) { logError(inst, "set: NULL array"); return Error; }
    /* Validate everything first so that a bad call changes nothing. */
    for (size_t i = 0; i < n; i++) {
        if (vr[i] >= N_VR || vr[i] == 0) {
            logError(inst, "set: unknown value reference %u (valid: 1..%d)", vr[i], N_VR - 1);
            return Error;
        }
        if (!settable(inst, vr[i])) {
            logError(inst, "set: variable %s (vr %u) cannot be set in state %s", VARS[vr[i]].name,
                     vr[i], stateName(inst->state));
            return Error;
        }
        if (!isfinite(values[i])) {
            logError(inst, "set: variable %s (vr %u) = %g is not a finite number", VARS[vr[i]].name,
                     vr[i], values[i]);
            return Error;
        }
    }
    for (size_t i = 0; i < n; i++) inst->md.v[vr[i]] = values[i];
    return OK;
}

/* ---- initialization and stepping ---------------------------------------------------- */

Status enterInitialization(ModelInstance *inst, double startTime) {
    if (!isfinite(startTime)) {
        logError(inst, "start time %g is not a finite number", startTime);
        return Error;
    }
    inst->startTime = inst->time = startTime;
    inst->nSteps = 0;
    inst->state = StateInitializationMode;
    return OK;
}

Status exitInitialization(ModelInstance *inst) {
    const ModelData *md = &inst->md;
    Status status = modelCheckParameters(inst);
    REQUIRE(P(h_internal) > 0.0 && P(h_internal) <= 1.0, h_internal, "must be in (0, 1] s");
    if (status != OK) {
        inst->state = StateError;
        return Error;
    }
    modelInitialize(&inst->md);
    inst->state = StateStepMode;
    return OK;
}

/* Tolerance for matching currentCommunicationPoint with the FMU's time: relative 1e-9 plus a
 * few ulps, so masters that compute t0 + n h (as they should) always match. */
static double timeTolerance(double t) { return 1e-9 * fmax(1.0, fabs(t)) + 4.0 * DBL_EPSILON * fabs(t); }

Status doStep(ModelInstance *inst, double tc, double step) {
    if (!isfinite(tc) || !isfinite(step) || !(step > 0.0)) {
        logError(inst, "doStep: communication point %g and step size %g must be finite, step > 0",
                 tc, step);
        return Error;
    }
    if (fabs(tc - inst->time) > timeTolerance(inst->time)) {
        logError(inst, "doStep: currentCommunicationPoint %.17g does not match the FMU time %.17g",
                 tc, inst->time);
        return Error;
    }
    double h = inst->md.v[vr_h_internal], tEnd = tc + step, t = inst->time;
    double tolH = 1e-9 * h;
    while (t < tEnd) {
        double tNext = inst->startTime + (double)(inst->nSteps + 1) * h;
        if (tNext > tEnd - tolH) {
            if (fabs(tNext - tEnd) <= tolH) inst->nSteps++;   /* lands on the grid point */
            tNext = tEnd;                                    /* else: shortened last sub-step */
        } else {
            inst->nSteps++;
        }
        if (tNext > t && modelStep(inst, tNext - t) != OK) {
            inst->state = StateError;
            return Error;
        }
        t = tNext;
    }
    inst->time = tEnd;
    return OK;
}

/* ---- FMU state: named fields in a flat array of doubles ----------------------------- */
/* Layout: magic, layout version, N_VR, time, startTime, nSteps, x, v, mode, state,
 * then every variable by value reference. */
#define STATE_MAGIC 0x534d4348   /* "SMCH" */
#define STATE_HEADER 10

size_t stateSize(void) { return STATE_HEADER + N_VR; }

Status saveState(ModelInstance *inst, double *b, size_t n) {
    if (n < stateSize()) { logError(inst, "FMU state buffer too small"); return Error; }
    b[0] = STATE_MAGIC; b[1] = 1; b[2] = N_VR;
    b[3] = inst->time; b[4] = inst->startTime; b[5] = (double)inst->nSteps;
    b[6] = inst->md.s.x; b[7] = inst->md.s.v; b[8] = inst->md.s.mode; b[9] = inst->state;
    for (int vr = 0; vr < N_VR; vr++) b[STATE_HEADER + vr] = inst->md.v[vr];
    return OK;
}

Status restoreState(ModelInstance *inst, const double *b, size_t n) {
    if (n < stateSize() || b[0] != STATE_MAGIC || b[1] != 1 || b[2] != N_VR) {
        logError(inst, "FMU state was not saved by this model (bad size or header)");
        return Error;
    }
    int state = (int)b[9], mode = (int)b[8];
    if ((state != StateInstantiated && state != StateInitializationMode && state != StateStepMode &&
         state != StateTerminated) || mode < -1 || mode > 1) {
        logError(inst, "FMU state is corrupt (state %d, mode %d)", state, mode);
        return Error;
    }
    inst->time = b[3]; inst->startTime = b[4]; inst->nSteps = (uint64_t)b[5];
    inst->md.s.x = b[6]; inst->md.s.v = b[7]; inst->md.s.mode = mode;
    inst->state = (ModelState)state;
    for (int vr = 0; vr < N_VR; vr++) inst->md.v[vr] = b[STATE_HEADER + vr];
    return OK;
}

/* ---- FMU-state API shared by the shims: a state is a heap array of stateSize() doubles -- */

Status getFMUState(ModelInstance *inst, const char *fname, void **state) {
    if (!state) { logError(inst, "%s: NULL pointer", fname); return Error; }
    if (!*state) *state = calloc(stateSize(), sizeof(double));
    if (!*state) { logError(inst, "%s: out of memory", fname); return Error; }
    return saveState(inst, (double *)*state, stateSize());
}

Status setFMUState(ModelInstance *inst, const char *fname, const void *state) {
    if (!state) { logError(inst, "%s: NULL state", fname); return Error; }
    return restoreState(inst, (const double *)state, stateSize());
}

void freeFMUState(void **state) {
    if (state) { free(*state); *state = NULL; }
}

Status serializedFMUStateSize(ModelInstance *inst, const char *fname, size_t *size) {
    if (!size) { logError(inst, "%s: NULL pointer", fname); return Error; }
    *size = stateSize() * sizeof(double);
    return OK;
}

Status serializeFMUState(ModelInstance *inst, const char *fname, const void *state,
                         unsigned char bytes[], size_t size) {
    if (!state || !bytes || size < stateSize() * sizeof(double)) {
        logError(inst, "%s: NULL state or buffer of %zu bytes (need %zu)", fname, size,
                 stateSize() * sizeof(double));
        return Error;
    }
    memcpy(bytes, state, stateSize() * sizeof(double));
    return OK;
}

Status deserializeFMUState(ModelInstance *inst, const char *fname, const unsigned char bytes[],
                           size_t size, void **state) {
    double *buf;
    if (!bytes || !state || size != stateSize() * sizeof(double)) {
        logError(inst, "%s: %zu bytes given, %zu expected", fname, size, stateSize() * sizeof(double));
        return Error;
    }
    buf = calloc(stateSize(), sizeof(double));
    if (!buf) { logError(inst, "%s: out of memory", fname); return Error; }
    memcpy(buf, bytes, size);
    if (buf[0] != STATE_MAGIC) {
        free(buf);
        logError(inst, "%s: bytes are not a state of this model", fname);
        return Error;
    }
    free(*state);
    *state = buf;
    return OK;
}

/* ---- what the models do not have or do -------------------------------------------------- */

Status noVariables(ModelInstance *inst, const char *type, const unsigned int vr[], size_t n) {
    if (n == 0) return OK;
    logError(inst, "unknown value reference %u for type %s (the model has 64-bit real variables only)",
             vr ? vr[0] : 0u, type);
    return Error;
}

Status unsupported(ModelInstance *inst, const char *fname) {
    if (inst) logError(inst, "%s is not supported by this co-simulation FMU", fname);
    return Error;
}
