/* Contract between the physics (model_*.c) and the FMI shims (fmi2_shim.c, fmi3_shim.c).
 *
 * The instance holds time, a bitmask state and the model data; every model implements the
 * functions declared at the end.  Model code never sees fmi2/fmi3 types: statuses are the
 * values shared by both standards (OK=0 ... Fatal=4). */
#ifndef SMC_MODEL_H
#define SMC_MODEL_H

#include <math.h>       /* INFINITY in vars.h: no declared bound */
#include <stdarg.h>
#include <stddef.h>
#include <stdint.h>

typedef enum { OK = 0, Warning = 1, Discard = 2, Error = 3, Fatal = 4 } Status;

/* One bit per FMI state, so each API function can declare the mask of states it accepts. */
typedef enum {
    StateInstantiated = 1 << 0,
    StateInitializationMode = 1 << 1,
    StateStepMode = 1 << 2,     /* FMI 2 stepComplete, FMI 3 Step Mode */
    StateTerminated = 1 << 3,
    StateError = 1 << 4,
    StateFatal = 1 << 5
} ModelState;

/* Stick/slip mode of the switch friction model. */
typedef enum { ModeStick = 0, ModeSlipPos = 1, ModeSlipNeg = -1 } FrictionMode;

#include "vars.h"       /* generated: MODEL_IDENTIFIER, INSTANTIATION_TOKEN, vr_*, VARS */

/* The model data: all variables indexed by value reference (v[0] unused: time) plus the
 * family's own state -- a plant's stick/slip coordinate, a controller's law memory (vars.h
 * says which family the model is). */
#ifdef MODEL_IS_CONTROLLER
#include "law.h"
typedef struct {
    double v[N_VR];
    LawState s;         /* integrators, extremum detectors, last command (law.h) */
} ModelData;
#else
#include "stickslip.h"
typedef struct {
    double v[N_VR];
    SwitchState s;      /* position [m], velocity [m/s], stick/slip mode */
} ModelData;
#endif

/* Variable `name` of the ModelData *md in scope, e.g. P(mu) [SI]. */
#define P(name) (md->v[vr_##name])

/* In modelCheckParameters (inst and a Status status in scope): log name and value of a
 * parameter out of range and mark the check failed. */
#define REQUIRE(cond, name, text)                                                        \
    if (!(cond)) {                                                                        \
        logError(inst, "parameter %s = %.17g out of range: " text, #name, P(name));       \
        status = Error;                                                                   \
    }

struct ModelInstance;
typedef void (*LogFunction)(struct ModelInstance *inst, Status status, const char *category,
                            const char *message);

typedef struct ModelInstance {
    char *instanceName;
    LogFunction log;          /* set by the shim; NULL means "no logger" */
    const void *fmiContext;   /* FMI 2 callback struct or FMI 3 environment (shim owned) */
    const void *fmiLogger;    /* FMI 3 log callback (shim owned) */
    int loggingOn;
    ModelState state;
    double startTime;         /* t0 of the internal grid */
    double time;              /* current communication point */
    uint64_t nSteps;          /* internal grid index: grid time = t0 + nSteps * h_internal */
    ModelData md;
} ModelInstance;

/* ---- implemented once in cosim.c ---------------------------------------------------- */
void logError(ModelInstance *inst, const char *fmt, ...);
void logInfo(ModelInstance *inst, const char *fmt, ...);
const char *stateName(ModelState s);
int checkState(ModelInstance *inst, const char *fname, int allowed);
ModelInstance *createInstance(const char *name, LogFunction log, const void *context,
                              const void *logger, int loggingOn);
void freeInstance(ModelInstance *inst);
void resetInstance(ModelInstance *inst);
Status getFloat64(ModelInstance *inst, const unsigned int vr[], size_t n, double values[]);
Status setFloat64(ModelInstance *inst, const unsigned int vr[], size_t n, const double values[]);
Status enterInitialization(ModelInstance *inst, double startTime);
Status exitInitialization(ModelInstance *inst);
Status doStep(ModelInstance *inst, double currentCommunicationPoint, double step);
size_t stateSize(void);
Status saveState(ModelInstance *inst, double *buffer, size_t n);
/* Accept a saved state only if it passes the checks of set, initialization and doStep. */
Status restoreState(ModelInstance *inst, const char *fname, const double *buffer, size_t n);
/* FMU-state API of both shims (fname names the calling FMI function in log messages). */
Status getFMUState(ModelInstance *inst, const char *fname, void **state);
Status setFMUState(ModelInstance *inst, const char *fname, const void *state);
void freeFMUState(void **state);
Status serializedFMUStateSize(ModelInstance *inst, const char *fname, size_t *size);
Status serializeFMUState(ModelInstance *inst, const char *fname, const void *state,
                         unsigned char bytes[], size_t size);
Status deserializeFMUState(ModelInstance *inst, const char *fname, const unsigned char bytes[],
                           size_t size, void **state);
/* Variables of a type the models do not have: OK for none, else unknown value reference. */
Status noVariables(ModelInstance *inst, const char *type, const unsigned int vr[], size_t n);
Status unsupported(ModelInstance *inst, const char *fname);

/* Parameters and inputs in range (and whole where declared so), related parameters
 * consistent; every violation logged, prefixed with `what`. */
Status checkParameters(ModelInstance *inst, const char *what);
/* Variables of the given kinds ('p', 'i', 'o') of md in their declared ranges; all logged. */
Status checkRanges(ModelInstance *inst, const char *what, const ModelData *md, const char *kinds);
/* Tolerance [s] for matching a communication point with the FMU's time. */
double timeTolerance(double t);
/* After a step: every output finite and inside its declared range; else why (0 returned). */
int outputsValid(ModelData *md, char *why, size_t size);

/* ---- implemented once per family (plant_cosim.c: plants; the controller's model file) -- */
/* Advance inst from tc by step > 0 (arguments and time already checked): OK, or Discard with
 * the reason in `why` (cosim.c then puts back the state of tc and logs it), or Error (logged,
 * instance unusable).  cosim.c checks the outputs afterwards and sets inst->time. */
Status familyStep(ModelInstance *inst, double tc, double step, char *why, size_t size);
/* The family's own state in a saved FMU state: FAMILY_STATE_SIZE doubles (familyStateSize),
 * written and read field by field; familyLoadState returns 0 (nothing changed) if the fields
 * cannot be a state of the family (a mode out of its set, ...). */
size_t familyStateSize(void);
void familySaveState(const ModelInstance *inst, double *b);
int familyLoadState(ModelInstance *inst, const double *b);
/* A restored state (parameters already checked) the family could have reached: finite,
 * consistent with time; logs the first violation, prefixed with `what`. */
Status familyStateValid(ModelInstance *inst, const char *what);

/* ---- implemented by every model (model_*.c) ------------------------------------------ */
/* The declared range of every variable (vars.h) is checked by cosim.c.  Check what relates
 * parameters to each other, logging name and value of each bad one. */
Status modelCheckParameters(ModelInstance *inst);
/* Load start values of the states (q1_start, ...) into the integrator state. */
void modelInitialize(ModelData *md);
#ifndef MODEL_IS_CONTROLLER
/* Plants (every one has the parameters h_internal [s] and max_internal_steps): advance the
 * physics by dt seconds (0 < dt <= h_internal) with the inputs held; on any result but
 * SwitchOK the state is undefined (the caller restores it). */
SwitchResult modelStep(ModelData *md, double dt);
#endif
/* Recompute the outputs in md->v from the state and inputs. */
void modelOutputs(ModelData *md);

#endif
