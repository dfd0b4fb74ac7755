/* One side of the compiled closed loop (loop.c): a plant or the controller, driven through the
 * model contract of model.h (createInstance, setFloat64, doStep, getFloat64 of cosim.c) -- the
 * very code inside the FMU, without the FMI shims.
 *
 * Why this file is compiled twice: plant and controller are both models of model.h, so both
 * define createInstance, doStep, modelOutputs, ... and each needs its own vars.h.  fmu_src/
 * build.py compiles each side (its model sources plus this file, with -DSIDE_NAME=plant or
 * ctl) into one relocatable object and makes every symbol but the SIDE_NAME_* functions
 * local, so the two sides link into one library without a clash. */
#include <stdlib.h>
#include <string.h>
#include "model.h"

#define SIDE_CAT2(a, b) a##_##b
#define SIDE_CAT(a, b) SIDE_CAT2(a, b)
#define SIDE(name) SIDE_CAT(SIDE_NAME, name)
#define SIDE_API __attribute__((visibility("default")))

/* The last error message of an instance (the log callback's context). */
typedef struct {
    char message[1024];
} SideLog;

static void sideLogger(ModelInstance *inst, Status status, const char *category, const char *message) {
    SideLog *log = (SideLog *)inst->fmiContext;
    (void)category;
    if (status > Warning) {
        strncpy(log->message, message, sizeof log->message - 1);
        log->message[sizeof log->message - 1] = '\0';
    }
}

/* A new instance with the parameters set and initialized at t = 0; NULL only if out of
 * memory.  Its status: SIDE_status (OK, or Error with SIDE_message). */
SIDE_API void *SIDE(create)(const unsigned int *vr, size_t n, const double *values, int *status) {
    SideLog *log = calloc(1, sizeof *log);
    if (!log) return NULL;
    ModelInstance *inst = createInstance(MODEL_IDENTIFIER, sideLogger, log, NULL, 0);
    if (!inst) { free(log); return NULL; }
    Status st = enterInitialization(inst, 0.0);
    if (st == OK) st = setFloat64(inst, vr, n, values);
    if (st == OK) st = exitInitialization(inst);
    *status = (int)st;
    return inst;
}

SIDE_API int SIDE(set)(void *h, const unsigned int *vr, size_t n, const double *values) {
    return (int)setFloat64((ModelInstance *)h, vr, n, values);
}

SIDE_API int SIDE(get)(void *h, const unsigned int *vr, size_t n, double *values) {
    return (int)getFloat64((ModelInstance *)h, vr, n, values);
}

SIDE_API int SIDE(step)(void *h, double t, double dt) { return (int)doStep((ModelInstance *)h, t, dt); }

SIDE_API const char *SIDE(message)(void *h) {
    return ((SideLog *)((ModelInstance *)h)->fmiContext)->message;
}

SIDE_API void SIDE(free)(void *h) {
    ModelInstance *inst = h;
    if (!inst) return;
    free((void *)inst->fmiContext);
    freeInstance(inst);
}
