/* Per-model configuration of FrictionDrive1D: identifier, token and value references come from the
 * generated vars.h (fmu_src/variables.py is the one table); the model data is the value
 * array indexed by value reference plus the stick/slip integrator state. */
#ifndef SMC_CONFIG_H
#define SMC_CONFIG_H

#include "vars.h"
#include "stickslip.h"

typedef struct {
    double v[N_VR];     /* every variable, indexed by value reference (v[0] unused: time) */
    SwitchState s;      /* position [m], velocity [m/s], stick/slip mode */
} ModelData;

#endif
