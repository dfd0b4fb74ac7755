/* FMI 3.0 co-simulation API over the model contract (model.h).
 *
 * A thin translation like fmi2_shim.c: types and the calling sequence (shim.h) here,
 * everything else in cosim.c.  Every function of fmi3Functions.h is exported (required since
 * FMI 3.0.1); those this co-simulation FMU does not support return fmi3Error with a log
 * message.  A missing logMessage callback is allowed in FMI 3: the FMU then stays silent. */
#include <stdlib.h>
#include <string.h>
#include "fmi3Functions.h"
#define SHIM_HANDLE instance
#define SHIM_ERROR fmi3Error
#define SHIM_STATUS fmi3Status
#include "shim.h"

static void fmi3Log(ModelInstance *inst, Status status, const char *category, const char *msg) {
    fmi3LogMessageCallback cb = (fmi3LogMessageCallback)(uintptr_t)inst->fmiLogger;
    if (cb) cb((fmi3InstanceEnvironment)inst->fmiContext, (fmi3Status)status, category, msg);
}


/* ---- inquiry, logging, instantiation --------------------------------------------------- */

const char *fmi3GetVersion(void) { return fmi3Version; }

fmi3Status fmi3SetDebugLogging(fmi3Instance instance, fmi3Boolean loggingOn, size_t nCategories,
                               const fmi3String categories[]) {
    BEGIN(fmi3SetDebugLogging, ALL_STATES)
    (void)nCategories; (void)categories;
    inst->loggingOn = loggingOn;
    FINISH
}

fmi3Instance fmi3InstantiateCoSimulation(
    fmi3String instanceName, fmi3String instantiationToken, fmi3String resourcePath,
    fmi3Boolean visible, fmi3Boolean loggingOn, fmi3Boolean eventModeUsed,
    fmi3Boolean earlyReturnAllowed, const fmi3ValueReference requiredIntermediateVariables[],
    size_t nRequiredIntermediateVariables, fmi3InstanceEnvironment instanceEnvironment,
    fmi3LogMessageCallback logMessage, fmi3IntermediateUpdateCallback intermediateUpdate) {
    (void)resourcePath; (void)visible; (void)earlyReturnAllowed;
    (void)requiredIntermediateVariables; (void)intermediateUpdate;
    ModelInstance *inst = createInstance(instanceName, fmi3Log, instanceEnvironment,
                                         (const void *)(uintptr_t)logMessage, loggingOn);
    if (!inst) return NULL;
    if (!instantiationToken || strcmp(instantiationToken, INSTANTIATION_TOKEN) != 0) {
        logError(inst, "fmi3InstantiateCoSimulation: instantiationToken %s does not match %s",
                 instantiationToken ? instantiationToken : "(null)", INSTANTIATION_TOKEN);
    } else if (eventModeUsed) {
        logError(inst, "fmi3InstantiateCoSimulation: event mode is not supported (hasEventMode=false)");
    } else if (nRequiredIntermediateVariables > 0) {
        logError(inst, "fmi3InstantiateCoSimulation: intermediate variables are not supported");
    } else if (!instanceName || !instanceName[0]) {
        logError(inst, "fmi3InstantiateCoSimulation: missing instance name");
    } else {
        return inst;
    }
    freeInstance(inst);
    return NULL;
}

fmi3Instance fmi3InstantiateModelExchange(fmi3String instanceName, fmi3String instantiationToken,
                                          fmi3String resourcePath, fmi3Boolean visible,
                                          fmi3Boolean loggingOn,
                                          fmi3InstanceEnvironment instanceEnvironment,
                                          fmi3LogMessageCallback logMessage) {
    (void)instantiationToken; (void)resourcePath; (void)visible; (void)loggingOn;
    if (logMessage) logMessage(instanceEnvironment, fmi3Error, "logStatusError",
                               "model exchange is not supported by this FMU");
    (void)instanceName;
    return NULL;
}

fmi3Instance fmi3InstantiateScheduledExecution(
    fmi3String instanceName, fmi3String instantiationToken, fmi3String resourcePath,
    fmi3Boolean visible, fmi3Boolean loggingOn, fmi3InstanceEnvironment instanceEnvironment,
    fmi3LogMessageCallback logMessage, fmi3ClockUpdateCallback clockUpdate,
    fmi3LockPreemptionCallback lockPreemption, fmi3UnlockPreemptionCallback unlockPreemption) {
    (void)instanceName; (void)instantiationToken; (void)resourcePath; (void)visible;
    (void)loggingOn; (void)clockUpdate; (void)lockPreemption; (void)unlockPreemption;
    if (logMessage) logMessage(instanceEnvironment, fmi3Error, "logStatusError",
                               "scheduled execution is not supported by this FMU");
    return NULL;
}

void fmi3FreeInstance(fmi3Instance instance) {
    if (instance) freeInstance((ModelInstance *)instance);
}

/* ---- initialization, termination -------------------------------------------------------- */

fmi3Status fmi3EnterInitializationMode(fmi3Instance instance, fmi3Boolean toleranceDefined,
                                       fmi3Float64 tolerance, fmi3Float64 startTime,
                                       fmi3Boolean stopTimeDefined, fmi3Float64 stopTime) {
    BEGIN(fmi3EnterInitializationMode, StateInstantiated)
    (void)toleranceDefined; (void)tolerance; (void)stopTimeDefined; (void)stopTime;
    CALL(enterInitialization(inst, startTime));
    FINISH
}

fmi3Status fmi3ExitInitializationMode(fmi3Instance instance) {
    BEGIN(fmi3ExitInitializationMode, StateInitializationMode)
    CALL(exitInitialization(inst));
    FINISH
}

fmi3Status fmi3Terminate(fmi3Instance instance) {
    BEGIN(fmi3Terminate, StateStepMode)
    inst->state = StateTerminated;
    FINISH
}

fmi3Status fmi3Reset(fmi3Instance instance) {
    BEGIN(fmi3Reset, ALL_STATES)
    resetInstance(inst);
    FINISH
}

/* ---- values: Float64 only; other types have no variables -------------------------------- */

/* Every variable is a scalar: one value per value reference. */
static Status scalarsOnly(ModelInstance *inst, const char *fname, size_t nValueReferences,
                          size_t nValues) {
    if (nValues == nValueReferences) return OK;
    logError(inst, "%s: nValues %zu != nValueReferences %zu (scalars only)", fname, nValues,
             nValueReferences);
    return Error;
}

fmi3Status fmi3GetFloat64(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                          size_t nValueReferences, fmi3Float64 values[], size_t nValues) {
    BEGIN(fmi3GetFloat64, MASK_GET)
    CALL(scalarsOnly(inst, "fmi3GetFloat64", nValueReferences, nValues));
    CALL(getFloat64(inst, valueReferences, nValueReferences, values));
    FINISH
}

fmi3Status fmi3SetFloat64(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                          size_t nValueReferences, const fmi3Float64 values[], size_t nValues) {
    BEGIN(fmi3SetFloat64, MASK_SET)
    CALL(scalarsOnly(inst, "fmi3SetFloat64", nValueReferences, nValues));
    CALL(setFloat64(inst, valueReferences, nValueReferences, values));
    FINISH
}


#define TYPED_GET(TYPE)                                                                        \
    fmi3Status fmi3Get##TYPE(fmi3Instance instance, const fmi3ValueReference valueReferences[], \
                             size_t nValueReferences, fmi3##TYPE values[], size_t nValues) {   \
        BEGIN(fmi3Get##TYPE, MASK_GET)                                                         \
        (void)values; (void)nValues;                                                           \
        CALL(noVariables(inst, #TYPE, valueReferences, nValueReferences));                     \
        FINISH                                                                                 \
    }
#define TYPED_SET(TYPE)                                                                        \
    fmi3Status fmi3Set##TYPE(fmi3Instance instance, const fmi3ValueReference valueReferences[], \
                             size_t nValueReferences, const fmi3##TYPE values[], size_t nValues) { \
        BEGIN(fmi3Set##TYPE, MASK_SET)                                                         \
        (void)values; (void)nValues;                                                           \
        CALL(noVariables(inst, #TYPE, valueReferences, nValueReferences));                     \
        FINISH                                                                                 \
    }
#define TYPED(TYPE) TYPED_GET(TYPE) TYPED_SET(TYPE)
TYPED(Float32) TYPED(Int8) TYPED(UInt8) TYPED(Int16) TYPED(UInt16) TYPED(Int32) TYPED(UInt32)
TYPED(Int64) TYPED(UInt64) TYPED(Boolean) TYPED(String)

fmi3Status fmi3GetBinary(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                         size_t nValueReferences, size_t valueSizes[], fmi3Binary values[],
                         size_t nValues) {
    BEGIN(fmi3GetBinary, MASK_GET)
    (void)valueSizes; (void)values; (void)nValues;
    CALL(noVariables(inst, "Binary", valueReferences, nValueReferences));
    FINISH
}

fmi3Status fmi3SetBinary(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                         size_t nValueReferences, const size_t valueSizes[],
                         const fmi3Binary values[], size_t nValues) {
    BEGIN(fmi3SetBinary, MASK_SET)
    (void)valueSizes; (void)values; (void)nValues;
    CALL(noVariables(inst, "Binary", valueReferences, nValueReferences));
    FINISH
}

/* ---- FMU state ---------------------------------------------------------------------------- */

fmi3Status fmi3GetFMUState(fmi3Instance instance, fmi3FMUState *FMUState) {
    BEGIN(fmi3GetFMUState, ALL_STATES)
    CALL(getFMUState(inst, "fmi3GetFMUState", FMUState));
    FINISH
}

fmi3Status fmi3SetFMUState(fmi3Instance instance, fmi3FMUState FMUState) {
    BEGIN(fmi3SetFMUState, ALL_STATES)
    CALL(setFMUState(inst, "fmi3SetFMUState", FMUState));
    FINISH
}

fmi3Status fmi3FreeFMUState(fmi3Instance instance, fmi3FMUState *FMUState) {
    BEGIN(fmi3FreeFMUState, ALL_STATES)
    freeFMUState(FMUState);
    FINISH
}

fmi3Status fmi3SerializedFMUStateSize(fmi3Instance instance, fmi3FMUState FMUState, size_t *size) {
    BEGIN(fmi3SerializedFMUStateSize, ALL_STATES)
    (void)FMUState;
    CALL(serializedFMUStateSize(inst, "fmi3SerializedFMUStateSize", size));
    FINISH
}

fmi3Status fmi3SerializeFMUState(fmi3Instance instance, fmi3FMUState FMUState,
                                 fmi3Byte serializedState[], size_t size) {
    BEGIN(fmi3SerializeFMUState, ALL_STATES)
    CALL(serializeFMUState(inst, "fmi3SerializeFMUState", FMUState, serializedState, size));
    FINISH
}

fmi3Status fmi3DeserializeFMUState(fmi3Instance instance, const fmi3Byte serializedState[],
                                   size_t size, fmi3FMUState *FMUState) {
    BEGIN(fmi3DeserializeFMUState, ALL_STATES)
    CALL(deserializeFMUState(inst, "fmi3DeserializeFMUState", serializedState, size, FMUState));
    FINISH
}

/* ---- co-simulation ------------------------------------------------------------------------- */

fmi3Status fmi3DoStep(fmi3Instance instance, fmi3Float64 currentCommunicationPoint,
                      fmi3Float64 communicationStepSize, fmi3Boolean noSetFMUStatePriorToCurrentPoint,
                      fmi3Boolean *eventHandlingNeeded, fmi3Boolean *terminateSimulation,
                      fmi3Boolean *earlyReturn, fmi3Float64 *lastSuccessfulTime) {
    BEGIN(fmi3DoStep, StateStepMode)
    (void)noSetFMUStatePriorToCurrentPoint;
    if (eventHandlingNeeded) *eventHandlingNeeded = fmi3False;
    if (terminateSimulation) *terminateSimulation = fmi3False;
    if (earlyReturn) *earlyReturn = fmi3False;
    status = doStep(inst, currentCommunicationPoint, communicationStepSize);
    if (lastSuccessfulTime) *lastSuccessfulTime = inst->time;
    FINISH
}

/* ---- not supported by this co-simulation FMU: fmi3Error with a log message ---------------- */

#define UNSUPPORTED(NAME, ...) \
    fmi3Status NAME(fmi3Instance instance, __VA_ARGS__) { \
        return (fmi3Status)unsupported((ModelInstance *)instance, #NAME); }
#define UNSUPPORTED0(NAME) \
    fmi3Status NAME(fmi3Instance instance) { \
        return (fmi3Status)unsupported((ModelInstance *)instance, #NAME); }

UNSUPPORTED0(fmi3EnterEventMode)
UNSUPPORTED(fmi3GetClock, const fmi3ValueReference vr[], size_t n, fmi3Clock values[])
UNSUPPORTED(fmi3SetClock, const fmi3ValueReference vr[], size_t n, const fmi3Clock values[])
UNSUPPORTED(fmi3GetNumberOfVariableDependencies, fmi3ValueReference vr, size_t *n)
UNSUPPORTED(fmi3GetVariableDependencies, fmi3ValueReference dependent, size_t a[],
            fmi3ValueReference independents[], size_t b[], fmi3DependencyKind kinds[], size_t n)
UNSUPPORTED(fmi3GetDirectionalDerivative, const fmi3ValueReference unknowns[], size_t nU,
            const fmi3ValueReference knowns[], size_t nK, const fmi3Float64 seed[], size_t nS,
            fmi3Float64 sensitivity[], size_t nSens)
UNSUPPORTED(fmi3GetAdjointDerivative, const fmi3ValueReference unknowns[], size_t nU,
            const fmi3ValueReference knowns[], size_t nK, const fmi3Float64 seed[], size_t nS,
            fmi3Float64 sensitivity[], size_t nSens)
UNSUPPORTED0(fmi3EnterConfigurationMode)
UNSUPPORTED0(fmi3ExitConfigurationMode)
UNSUPPORTED(fmi3GetIntervalDecimal, const fmi3ValueReference vr[], size_t n, fmi3Float64 intervals[],
            fmi3IntervalQualifier qualifiers[])
UNSUPPORTED(fmi3GetIntervalFraction, const fmi3ValueReference vr[], size_t n, fmi3UInt64 counters[],
            fmi3UInt64 resolutions[], fmi3IntervalQualifier qualifiers[])
UNSUPPORTED(fmi3GetShiftDecimal, const fmi3ValueReference vr[], size_t n, fmi3Float64 shifts[])
UNSUPPORTED(fmi3GetShiftFraction, const fmi3ValueReference vr[], size_t n, fmi3UInt64 counters[],
            fmi3UInt64 resolutions[])
UNSUPPORTED(fmi3SetIntervalDecimal, const fmi3ValueReference vr[], size_t n, const fmi3Float64 intervals[])
UNSUPPORTED(fmi3SetIntervalFraction, const fmi3ValueReference vr[], size_t n,
            const fmi3UInt64 counters[], const fmi3UInt64 resolutions[])
UNSUPPORTED(fmi3SetShiftDecimal, const fmi3ValueReference vr[], size_t n, const fmi3Float64 shifts[])
UNSUPPORTED(fmi3SetShiftFraction, const fmi3ValueReference vr[], size_t n,
            const fmi3UInt64 counters[], const fmi3UInt64 resolutions[])
UNSUPPORTED0(fmi3EvaluateDiscreteStates)
UNSUPPORTED(fmi3UpdateDiscreteStates, fmi3Boolean *a, fmi3Boolean *b, fmi3Boolean *c,
            fmi3Boolean *d, fmi3Boolean *e, fmi3Float64 *t)
UNSUPPORTED0(fmi3EnterContinuousTimeMode)
UNSUPPORTED(fmi3CompletedIntegratorStep, fmi3Boolean noSet, fmi3Boolean *enterEventMode,
            fmi3Boolean *terminateSimulation)
UNSUPPORTED(fmi3SetTime, fmi3Float64 time)
UNSUPPORTED(fmi3SetContinuousStates, const fmi3Float64 x[], size_t n)
UNSUPPORTED(fmi3GetContinuousStateDerivatives, fmi3Float64 dx[], size_t n)
UNSUPPORTED(fmi3GetEventIndicators, fmi3Float64 z[], size_t n)
UNSUPPORTED(fmi3GetContinuousStates, fmi3Float64 x[], size_t n)
UNSUPPORTED(fmi3GetNominalsOfContinuousStates, fmi3Float64 nominals[], size_t n)
UNSUPPORTED(fmi3GetNumberOfEventIndicators, size_t *n)
UNSUPPORTED(fmi3GetNumberOfContinuousStates, size_t *n)
UNSUPPORTED0(fmi3EnterStepMode)
UNSUPPORTED(fmi3GetOutputDerivatives, const fmi3ValueReference vr[], size_t n,
            const fmi3Int32 orders[], fmi3Float64 values[], size_t nValues)
UNSUPPORTED(fmi3ActivateModelPartition, fmi3ValueReference clockReference, fmi3Float64 activationTime)
