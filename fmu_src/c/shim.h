/* What both FMI shims share: the calling-sequence macros and the state masks.
 *
 * Every API function names the mask of states in which it is allowed; BEGIN checks it
 * (logging "illegal call sequence" with expected and actual states), CALL keeps the worst
 * status and jumps to the single exit, FINISH returns it as the shim's status type.  Each shim
 * defines SHIM_HANDLE (its instance parameter), SHIM_ERROR and SHIM_STATUS before including. */
#ifndef SMC_SHIM_H
#define SMC_SHIM_H

#include "model.h"

#define ALL_STATES (StateInstantiated | StateInitializationMode | StateStepMode | \
                    StateTerminated | StateError)
#define MASK_GET (StateInitializationMode | StateStepMode | StateTerminated | StateError)
#define MASK_SET (StateInstantiated | StateInitializationMode | StateStepMode)

#define BEGIN(fname, mask)                                                   \
    ModelInstance *inst = (ModelInstance *)SHIM_HANDLE;                      \
    Status status = OK;                                                      \
    if (!inst) return SHIM_ERROR;                                            \
    if (!checkState(inst, #fname, (mask))) return SHIM_ERROR;
#define CALL(expr)                                                           \
    do {                                                                     \
        Status s_ = (expr);                                                  \
        if (s_ > status) status = s_;                                        \
        if (status >= Error) goto END;                                       \
    } while (0)
#define FINISH goto END; END: return (SHIM_STATUS)status;

#endif
