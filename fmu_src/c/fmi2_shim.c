/* FMI 2.0 co-simulation API over the model contract (model.h).
 *
 * Calling sequence: every function names the mask of states in which it is allowed; BEGIN
 * checks it (logging "illegal call sequence" with expected and actual states) and CALL keeps
 * the worst status and jumps to the single exit.  A bad argument or an illegal call returns
 * fmi2Error and leaves the instance unchanged; a failed initialization or step moves it to
 * the Error state (then only get, reset and free are allowed). */
#include <stdlib.h>
#include <string.h>
#include "fmi2Functions.h"
#include "model.h"

#define ALL_STATES (StateInstantiated | StateInitializationMode | StateStepMode | \
                    StateTerminated | StateError)
#define MASK_GET (StateInitializationMode | StateStepMode | StateTerminated | StateError)
#define MASK_SET (StateInstantiated | StateInitializationMode | StateStepMode)
#define MASK_STATE (StateInstantiated | StateInitializationMode | StateStepMode | \
                    StateTerminated | StateError)

#define BEGIN(fname, mask)                                                   \
    ModelInstance *inst = (ModelInstance *)c;                                \
    Status status = OK;                                                      \
    if (!inst) return fmi2Error;                                             \
    if (!checkState(inst, #fname, (mask))) return fmi2Error;
#define CALL(expr)                                                           \
    do {                                                                     \
        Status s_ = (expr);                                                  \
        if (s_ > status) status = s_;                                        \
        if (status >= Error) goto END;                                       \
    } while (0)
#define FINISH goto END; END: return (fmi2Status)status;

static Status unsupported(ModelInstance *inst, const char *fname) {
    logError(inst, "%s is not supported by this FMU", fname);
    return Error;
}

/* FMI 2 loggers take a printf format: pass the message with '%' doubled. */
static void fmi2Log(ModelInstance *inst, Status status, const char *category, const char *msg) {
    const fmi2CallbackFunctions *cb = inst->fmiContext;
    char buf[2048];
    size_t j = 0;
    if (!cb || !cb->logger) return;
    for (size_t i = 0; msg[i] && j + 2 < sizeof buf; i++) {
        if (msg[i] == '%') buf[j++] = '%';
        buf[j++] = msg[i];
    }
    buf[j] = '\0';
    cb->logger(cb->componentEnvironment, inst->instanceName, (fmi2Status)status, category, buf);
}

/* ---- common functions ------------------------------------------------------------- */

const char *fmi2GetTypesPlatform(void) { return fmi2TypesPlatform; }
const char *fmi2GetVersion(void) { return fmi2Version; }

fmi2Status fmi2SetDebugLogging(fmi2Component c, fmi2Boolean loggingOn, size_t nCategories,
                               const fmi2String categories[]) {
    BEGIN(fmi2SetDebugLogging, ALL_STATES)
    (void)nCategories; (void)categories;
    inst->loggingOn = loggingOn;
    FINISH
}

fmi2Component fmi2Instantiate(fmi2String instanceName, fmi2Type fmuType, fmi2String fmuGUID,
                              fmi2String fmuResourceLocation,
                              const fmi2CallbackFunctions *functions, fmi2Boolean visible,
                              fmi2Boolean loggingOn) {
    (void)fmuResourceLocation; (void)visible;
    /* Without a logger the standard gives no way to report anything: refuse quietly. */
    if (!functions || !functions->logger) return NULL;
    ModelInstance *inst = createInstance(instanceName, fmi2Log, functions, NULL, loggingOn);
    if (!inst) return NULL;
    if (fmuType != fmi2CoSimulation) {
        logError(inst, "fmi2Instantiate: only co-simulation is supported (fmuType %d)", (int)fmuType);
    } else if (!fmuGUID || strcmp(fmuGUID, INSTANTIATION_TOKEN) != 0) {
        logError(inst, "fmi2Instantiate: GUID %s does not match %s", fmuGUID ? fmuGUID : "(null)",
                 INSTANTIATION_TOKEN);
    } else if (!instanceName || !instanceName[0]) {
        logError(inst, "fmi2Instantiate: missing instance name");
    } else {
        return inst;
    }
    freeInstance(inst);
    return NULL;
}

void fmi2FreeInstance(fmi2Component c) {
    ModelInstance *inst = (ModelInstance *)c;
    if (inst) freeInstance(inst);
}

fmi2Status fmi2SetupExperiment(fmi2Component c, fmi2Boolean toleranceDefined, fmi2Real tolerance,
                               fmi2Real startTime, fmi2Boolean stopTimeDefined, fmi2Real stopTime) {
    BEGIN(fmi2SetupExperiment, StateInstantiated)
    (void)toleranceDefined; (void)tolerance; (void)stopTimeDefined; (void)stopTime;
    CALL(enterInitialization(inst, startTime));
    inst->state = StateInstantiated;   /* enterInitialization set the mode; not entered yet */
    FINISH
}

fmi2Status fmi2EnterInitializationMode(fmi2Component c) {
    BEGIN(fmi2EnterInitializationMode, StateInstantiated)
    CALL(enterInitialization(inst, inst->startTime));
    FINISH
}

fmi2Status fmi2ExitInitializationMode(fmi2Component c) {
    BEGIN(fmi2ExitInitializationMode, StateInitializationMode)
    CALL(exitInitialization(inst));
    FINISH
}

fmi2Status fmi2Terminate(fmi2Component c) {
    BEGIN(fmi2Terminate, StateStepMode)
    inst->state = StateTerminated;
    FINISH
}

fmi2Status fmi2Reset(fmi2Component c) {
    BEGIN(fmi2Reset, ALL_STATES)
    resetInstance(inst);
    FINISH
}

/* ---- values ----------------------------------------------------------------------- */

fmi2Status fmi2GetReal(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, fmi2Real value[]) {
    BEGIN(fmi2GetReal, MASK_GET)
    CALL(getFloat64(inst, vr, nvr, value));
    FINISH
}

fmi2Status fmi2SetReal(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                       const fmi2Real value[]) {
    BEGIN(fmi2SetReal, MASK_SET)
    CALL(setFloat64(inst, vr, nvr, value));
    FINISH
}

/* The models have Real variables only: any reference of another type is unknown. */
static Status noVariables(ModelInstance *inst, const char *type, const fmi2ValueReference vr[],
                          size_t nvr) {
    if (nvr == 0) return OK;
    logError(inst, "unknown value reference %u for type %s (the model has Real variables only)",
             vr ? vr[0] : 0u, type);
    return Error;
}

#define TYPED_ACCESSORS(NAME, TYPE, MASK, CONST)                                            \
    fmi2Status fmi2##NAME(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,        \
                          CONST TYPE value[]) {                                              \
        BEGIN(fmi2##NAME, MASK)                                                              \
        (void)value;                                                                         \
        CALL(noVariables(inst, #NAME, vr, nvr));                                             \
        FINISH                                                                               \
    }
TYPED_ACCESSORS(GetInteger, fmi2Integer, MASK_GET, )
TYPED_ACCESSORS(GetBoolean, fmi2Boolean, MASK_GET, )
TYPED_ACCESSORS(GetString, fmi2String, MASK_GET, )
TYPED_ACCESSORS(SetInteger, fmi2Integer, MASK_SET, const)
TYPED_ACCESSORS(SetBoolean, fmi2Boolean, MASK_SET, const)
TYPED_ACCESSORS(SetString, fmi2String, MASK_SET, const)

/* ---- FMU state ---------------------------------------------------------------------- */

fmi2Status fmi2GetFMUstate(fmi2Component c, fmi2FMUstate *FMUstate) {
    BEGIN(fmi2GetFMUstate, MASK_STATE)
    if (!FMUstate) { logError(inst, "fmi2GetFMUstate: NULL pointer"); CALL(Error); }
    if (!*FMUstate) *FMUstate = calloc(stateSize(), sizeof(double));
    if (!*FMUstate) { logError(inst, "fmi2GetFMUstate: out of memory"); CALL(Error); }
    CALL(saveState(inst, (double *)*FMUstate, stateSize()));
    FINISH
}

fmi2Status fmi2SetFMUstate(fmi2Component c, fmi2FMUstate FMUstate) {
    BEGIN(fmi2SetFMUstate, MASK_STATE)
    if (!FMUstate) { logError(inst, "fmi2SetFMUstate: NULL state"); CALL(Error); }
    CALL(restoreState(inst, (const double *)FMUstate, stateSize()));
    FINISH
}

fmi2Status fmi2FreeFMUstate(fmi2Component c, fmi2FMUstate *FMUstate) {
    BEGIN(fmi2FreeFMUstate, MASK_STATE)
    if (FMUstate) { free(*FMUstate); *FMUstate = NULL; }
    FINISH
}

fmi2Status fmi2SerializedFMUstateSize(fmi2Component c, fmi2FMUstate FMUstate, size_t *size) {
    BEGIN(fmi2SerializedFMUstateSize, MASK_STATE)
    (void)FMUstate;
    if (!size) { logError(inst, "fmi2SerializedFMUstateSize: NULL pointer"); CALL(Error); }
    *size = stateSize() * sizeof(double);
    FINISH
}

fmi2Status fmi2SerializeFMUstate(fmi2Component c, fmi2FMUstate FMUstate, fmi2Byte serializedState[],
                                 size_t size) {
    BEGIN(fmi2SerializeFMUstate, MASK_STATE)
    if (!FMUstate || !serializedState || size < stateSize() * sizeof(double)) {
        logError(inst, "fmi2SerializeFMUstate: NULL state or buffer of %zu bytes (need %zu)", size,
                 stateSize() * sizeof(double));
        CALL(Error);
    }
    memcpy(serializedState, FMUstate, stateSize() * sizeof(double));
    FINISH
}

fmi2Status fmi2DeSerializeFMUstate(fmi2Component c, const fmi2Byte serializedState[], size_t size,
                                   fmi2FMUstate *FMUstate) {
    BEGIN(fmi2DeSerializeFMUstate, MASK_STATE)
    double *buf = NULL;
    if (!serializedState || !FMUstate || size != stateSize() * sizeof(double)) {
        logError(inst, "fmi2DeSerializeFMUstate: %zu bytes given, %zu expected", size,
                 stateSize() * sizeof(double));
        CALL(Error);
    }
    buf = calloc(stateSize(), sizeof(double));
    if (!buf) { logError(inst, "fmi2DeSerializeFMUstate: out of memory"); CALL(Error); }
    memcpy(buf, serializedState, size);
    if (buf[0] != 0x534d4348) {
        free(buf);
        logError(inst, "fmi2DeSerializeFMUstate: bytes are not a state of this model");
        CALL(Error);
    }
    free(*FMUstate);
    *FMUstate = buf;
    FINISH
}

fmi2Status fmi2GetDirectionalDerivative(fmi2Component c, const fmi2ValueReference vUnknown_ref[],
                                        size_t nUnknown, const fmi2ValueReference vKnown_ref[],
                                        size_t nKnown, const fmi2Real dvKnown[], fmi2Real dvUnknown[]) {
    BEGIN(fmi2GetDirectionalDerivative, ALL_STATES)
    (void)vUnknown_ref; (void)nUnknown; (void)vKnown_ref; (void)nKnown; (void)dvKnown; (void)dvUnknown;
    CALL(unsupported(inst, "fmi2GetDirectionalDerivative"));
    FINISH
}

/* ---- co-simulation ------------------------------------------------------------------ */

fmi2Status fmi2SetRealInputDerivatives(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                                       const fmi2Integer order[], const fmi2Real value[]) {
    BEGIN(fmi2SetRealInputDerivatives, ALL_STATES)
    (void)vr; (void)nvr; (void)order; (void)value;
    CALL(unsupported(inst, "fmi2SetRealInputDerivatives"));
    FINISH
}

fmi2Status fmi2GetRealOutputDerivatives(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                                        const fmi2Integer order[], fmi2Real value[]) {
    BEGIN(fmi2GetRealOutputDerivatives, ALL_STATES)
    (void)vr; (void)nvr; (void)order; (void)value;
    CALL(unsupported(inst, "fmi2GetRealOutputDerivatives"));
    FINISH
}

fmi2Status fmi2DoStep(fmi2Component c, fmi2Real currentCommunicationPoint,
                      fmi2Real communicationStepSize, fmi2Boolean noSetFMUStatePriorToCurrentPoint) {
    BEGIN(fmi2DoStep, StateStepMode)
    (void)noSetFMUStatePriorToCurrentPoint;
    CALL(doStep(inst, currentCommunicationPoint, communicationStepSize));
    FINISH
}

fmi2Status fmi2CancelStep(fmi2Component c) {
    BEGIN(fmi2CancelStep, StateStepMode)
    CALL(unsupported(inst, "fmi2CancelStep (doStep is synchronous)"));
    FINISH
}

fmi2Status fmi2GetStatus(fmi2Component c, const fmi2StatusKind s, fmi2Status *value) {
    BEGIN(fmi2GetStatus, MASK_GET)
    (void)s; (void)value;
    status = Discard;   /* no asynchronous doStep: nothing to report */
    FINISH
}

fmi2Status fmi2GetRealStatus(fmi2Component c, const fmi2StatusKind s, fmi2Real *value) {
    BEGIN(fmi2GetRealStatus, MASK_GET)
    if (s != fmi2LastSuccessfulTime || !value) { status = Discard; goto END; }
    *value = inst->time;
    FINISH
}

fmi2Status fmi2GetIntegerStatus(fmi2Component c, const fmi2StatusKind s, fmi2Integer *value) {
    BEGIN(fmi2GetIntegerStatus, MASK_GET)
    (void)s; (void)value;
    status = Discard;
    FINISH
}

fmi2Status fmi2GetBooleanStatus(fmi2Component c, const fmi2StatusKind s, fmi2Boolean *value) {
    BEGIN(fmi2GetBooleanStatus, MASK_GET)
    (void)s; (void)value;
    status = Discard;
    FINISH
}

fmi2Status fmi2GetStringStatus(fmi2Component c, const fmi2StatusKind s, fmi2String *value) {
    BEGIN(fmi2GetStringStatus, MASK_GET)
    (void)s; (void)value;
    status = Discard;
    FINISH
}
