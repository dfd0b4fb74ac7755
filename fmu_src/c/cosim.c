/* FMI-version-independent part of the co-simulation FMUs: instance life cycle, logging,
 * get/set by value reference, the checks around doStep and FMU state (de)serialization.
 * What a step is belongs to the model's family (plant_cosim.c: the fixed internal grid of the
 * plants; the controller: one law step), reached through the family* hooks of model.h.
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

/* ---- declared ranges (vars.h, from fmu_src/variables.py) ------------------------------ */

static const char *kindName(char kind) {
    return kind == 'p' ? "parameter" : (kind == 'i' ? "input" : "output");
}

/* OK if value is finite and inside the declared [min, max] of variable vr; else log an error
 * naming the variable, prefixed with `what` (the calling function or check). */
static Status checkRange(ModelInstance *inst, const char *what, int vr, double value) {
    const VarInfo *var = &VARS[vr];
    if (!isfinite(value)) {
        logError(inst, "%s: %s %s (vr %d) = %g is not a finite number", what, kindName(var->kind),
                 var->name, vr, value);
        return Error;
    }
    if (value < var->lo || value > var->hi) {
        logError(inst, "%s: %s %s = %.17g out of range: must be in [%g, %g]", what,
                 kindName(var->kind), var->name, value, var->lo, var->hi);
        return Error;
    }
    return OK;
}

/* Every variable of the given kinds ('p', 'i', 'o') of md in range; all violations logged. */
Status checkRanges(ModelInstance *inst, const char *what, const ModelData *md,
                   const char *kinds) {
    Status status = OK;
    for (int vr = 1; vr < N_VR; vr++)
        if (strchr(kinds, VARS[vr].kind) && checkRange(inst, what, vr, md->v[vr]) != OK)
            status = Error;
    return status;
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
        /* Only reachable before initialization ends (parameters not yet checked together,
         * e.g. a Painleve set): a value is never handed out as valid when it is not a number. */
        if (!isfinite(values[i])) {
            logError(inst, "get: %s %s is not finite (%g) with the parameters set so far; they "
                     "are checked at the end of initialization", kindName(VARS[vr[i]].kind),
                     VARS[vr[i]].name, values[i]);
            return Error;
        }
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
        /* Inputs are never checked later; parameters again (with their relations) when
         * initialization ends. */
        if (checkRange(inst, "set", (int)vr[i], values[i]) != OK) return Error;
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

/* Parameters and inputs of md (in inst) in range, related parameters consistent, the ones
 * declared whole (a step bound, a selector) whole numbers; every violation logged. */
Status checkParameters(ModelInstance *inst, const char *what) {
    const ModelData *md = &inst->md;
    Status status = checkRanges(inst, what, md, "pi");
    if (status != OK) return status;   /* the relations assume every factor in range */
    status = modelCheckParameters(inst);
    for (int vr = 1; vr < N_VR; vr++)
        if (VARS[vr].whole && md->v[vr] != floor(md->v[vr])) {
            logError(inst, "parameter %s = %.17g out of range: must be a whole number",
                     VARS[vr].name, md->v[vr]);
            status = Error;
        }
    return status;
}

Status exitInitialization(ModelInstance *inst) {
    Status status = checkParameters(inst, "exitInitializationMode");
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
double timeTolerance(double t) { return 1e-9 * fmax(1.0, fabs(t)) + 4.0 * DBL_EPSILON * fabs(t); }

/* "u1 = 1, u2 = 2": the inputs held over a refused step, for its log message. */
static void describeInputs(const ModelData *md, char *buf, size_t size) {
    size_t len = 0;
    buf[0] = '\0';
    for (int vr = 1; vr < N_VR && len + 1 < size; vr++) {
        if (VARS[vr].kind != 'i') continue;
        int w = snprintf(buf + len, size - len, "%s%s = %.17g", len ? ", " : "", VARS[vr].name,
                         md->v[vr]);
        if (w < 0) break;
        len += (size_t)w;
    }
}

/* Refuse the communication step from tc: put back the state of its start and say why.
 *
 * Why Discard (and not Error): the FMU stays valid and at tc, exactly as before the call
 * (lastSuccessfulTime = tc), and another call can succeed -- another input, a shorter step.
 * That is the standard's meaning of Discard from doStep (FMI 2: only a subinterval, here of
 * length 0, was computed, the master may retry; FMI 3: not successful, the FMU is in the state
 * before the call, the computation can continue).  Error would declare the instance unusable. */
static Status refuseStep(ModelInstance *inst, const ModelData *saved, uint64_t savedSteps,
                         double tc, double step, const char *why) {
    char inputs[512];
    inst->md = *saved;
    inst->nSteps = savedSteps;
    describeInputs(&inst->md, inputs, sizeof inputs);
    logError(inst, "%s doStep(%.17g, %g) refused (Discard): %s; inputs %s; the state stays at "
             "t = %.17g", MODEL_IDENTIFIER, tc, step, why, inputs[0] ? inputs : "(none)", tc);
    return Discard;
}

/* After a step: every output finite and each declared output bound (positions, velocities)
 * held; else the first violation in `why`. */
int outputsValid(ModelData *md, char *why, size_t size) {
    modelOutputs(md);
    for (int vr = 1; vr < N_VR; vr++) {
        double x = md->v[vr];
        if (VARS[vr].kind != 'o' || (isfinite(x) && x >= VARS[vr].lo && x <= VARS[vr].hi)) continue;
        if (isfinite(x))
            snprintf(why, size, "output %s would be %.17g, outside its range [%g, %g]",
                     VARS[vr].name, x, VARS[vr].lo, VARS[vr].hi);
        else
            snprintf(why, size, "output %s would not be finite (%g)", VARS[vr].name, x);
        return 0;
    }
    return 1;
}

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
    const ModelData saved = inst->md;
    const uint64_t savedSteps = inst->nSteps;
    char why[256];
    Status status = familyStep(inst, tc, step, why, sizeof why);
    if (status == Error) {
        inst->state = StateError;
        return Error;
    }
    if (status == Discard || !outputsValid(&inst->md, why, sizeof why))
        return refuseStep(inst, &saved, savedSteps, tc, step, why);
    inst->time = tc + step;
    return OK;
}

/* ---- FMU state: named fields in a flat array of doubles ----------------------------- */
/* Layout: magic, layout version, N_VR, time, startTime, nSteps, the family's fields
 * (familySaveState), state, then every variable by value reference. */
#define STATE_MAGIC 0x534d4348   /* "SMCH" */
#define STATE_FAMILY 6           /* index of the family's first field */
#define STATE_HEADER (STATE_FAMILY + familyStateSize() + 1)

size_t stateSize(void) { return STATE_HEADER + N_VR; }

Status saveState(ModelInstance *inst, double *b, size_t n) {
    if (n < stateSize()) { logError(inst, "FMU state buffer too small"); return Error; }
    b[0] = STATE_MAGIC; b[1] = 1; b[2] = N_VR;
    b[3] = inst->time; b[4] = inst->startTime; b[5] = (double)inst->nSteps;
    familySaveState(inst, b + STATE_FAMILY);
    b[STATE_HEADER - 1] = inst->state;
    for (int vr = 0; vr < N_VR; vr++) b[STATE_HEADER + vr] = inst->md.v[vr];
    return OK;
}

/* A saved state is accepted only if it could have been reached: the same checks as set and
 * initialization (every parameter and input in range, the parameter relations once initialized)
 * plus the family's consistency checks (familyStateValid) and, once initialized, outputs that a
 * step could have produced. */
static Status checkRestored(ModelInstance *tmp, const char *what) {
    char why[256];
    int initialized = tmp->state & (StateStepMode | StateTerminated);
    Status status = initialized ? checkParameters(tmp, what) : checkRanges(tmp, what, &tmp->md, "pi");
    if (status != OK) return status;
    if (!isfinite(tmp->time) || !isfinite(tmp->startTime)) {
        logError(tmp, "%s: FMU state is inconsistent (time %g, start %g)", what, tmp->time,
                 tmp->startTime);
        return Error;
    }
    if (familyStateValid(tmp, what) != OK) return Error;
    if (initialized && !outputsValid(&tmp->md, why, sizeof why)) {
        logError(tmp, "%s: %s", what, why);
        return Error;
    }
    return OK;
}

/* Read the named fields of b into tmp (a copy of the instance) and check them. */
static Status readState(ModelInstance *tmp, const char *what, const double *b, size_t n) {
    if (n < stateSize() || b[0] != STATE_MAGIC || b[1] != 1 || b[2] != N_VR) {
        logError(tmp, "%s: FMU state was not saved by this model (bad size or header)", what);
        return Error;
    }
    double st = b[STATE_HEADER - 1];
    int state = (int)st;
    if ((state != StateInstantiated && state != StateInitializationMode && state != StateStepMode &&
         state != StateTerminated) || st != state ||
        !(b[5] >= 0.0 && b[5] <= 9007199254740992.0 && b[5] == floor(b[5])) ||
        !familyLoadState(tmp, b + STATE_FAMILY)) {
        logError(tmp, "%s: FMU state is corrupt (state %g, step index %g, or a mode of the "
                 "model's own state out of its set)", what, st, b[5]);
        return Error;
    }
    tmp->time = b[3]; tmp->startTime = b[4]; tmp->nSteps = (uint64_t)b[5];
    tmp->state = (ModelState)state;
    for (int vr = 0; vr < N_VR; vr++) tmp->md.v[vr] = b[STATE_HEADER + vr];
    return checkRestored(tmp, what);
}

Status restoreState(ModelInstance *inst, const char *fname, const double *b, size_t n) {
    ModelInstance tmp = *inst;   /* the instance changes only if the whole state is valid */
    if (readState(&tmp, fname, b, n) != OK) return Error;
    *inst = tmp;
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
    return restoreState(inst, fname, (const double *)state, stateSize());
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
    ModelInstance tmp = *inst;   /* validated as it would be restored, the instance untouched */
    if (readState(&tmp, fname, buf, stateSize()) != OK) {
        free(buf);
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
