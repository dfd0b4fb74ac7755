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
#define SHIM_HANDLE c
#define SHIM_ERROR fmi2Error
#define SHIM_STATUS fmi2Status
#include "shim.h"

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
    BEGIN(fmi2GetFMUstate, ALL_STATES)
    CALL(getFMUState(inst, "fmi2GetFMUstate", FMUstate));
    FINISH
}

fmi2Status fmi2SetFMUstate(fmi2Component c, fmi2FMUstate FMUstate) {
    BEGIN(fmi2SetFMUstate, ALL_STATES)
    CALL(setFMUState(inst, "fmi2SetFMUstate", FMUstate));
    FINISH
}

fmi2Status fmi2FreeFMUstate(fmi2Component c, fmi2FMUstate *FMUstate) {
    BEGIN(fmi2FreeFMUstate, ALL_STATES)
    freeFMUState(FMUstate);
    FINISH
}

fmi2Status fmi2SerializedFMUstateSize(fmi2Component c, fmi2FMUstate FMUstate, size_t *size) {
    BEGIN(fmi2SerializedFMUstateSize, ALL_STATES)
    (void)FMUstate;
    CALL(serializedFMUStateSize(inst, "fmi2SerializedFMUstateSize", size));
    FINISH
}

fmi2Status fmi2SerializeFMUstate(fmi2Component c, fmi2FMUstate FMUstate, fmi2Byte serializedState[],
                                 size_t size) {
    BEGIN(fmi2SerializeFMUstate, ALL_STATES)
    CALL(serializeFMUState(inst, "fmi2SerializeFMUstate", FMUstate,
                           (unsigned char *)serializedState, size));
    FINISH
}

fmi2Status fmi2DeSerializeFMUstate(fmi2Component c, const fmi2Byte serializedState[], size_t size,
                                   fmi2FMUstate *FMUstate) {
    BEGIN(fmi2DeSerializeFMUstate, ALL_STATES)
    CALL(deserializeFMUState(inst, "fmi2DeSerializeFMUstate", (const unsigned char *)serializedState,
                             size, FMUstate));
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

/* doStep is synchronous: there is no pending status to report, only the last successful time. */
fmi2Status fmi2GetRealStatus(fmi2Component c, const fmi2StatusKind s, fmi2Real *value) {
    BEGIN(fmi2GetRealStatus, MASK_GET)
    if (s != fmi2LastSuccessfulTime || !value) { status = Discard; goto END; }
    *value = inst->time;
    FINISH
}

#define NO_STATUS(NAME, TYPE)                                                          \
    fmi2Status fmi2Get##NAME(fmi2Component c, const fmi2StatusKind s, TYPE *value) {   \
        BEGIN(fmi2Get##NAME, MASK_GET)                                                 \
        (void)s; (void)value;                                                          \
        status = Discard;                                                              \
        FINISH                                                                         \
    }
NO_STATUS(Status, fmi2Status)
NO_STATUS(IntegerStatus, fmi2Integer)
NO_STATUS(BooleanStatus, fmi2Boolean)
NO_STATUS(StringStatus, fmi2String)
