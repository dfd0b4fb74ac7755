/* The compiled closed loop: plant and controller of `smc-hil simulate` stepped in C, one call
 * per run (bridge/sim/compiled_loop.py fills the spec from the scenario and reads the series).
 *
 * The cycle is simulate's sequential (controller, then plant) or parallel (Jacobi) coupling,
 * bridge/sim/simulate.py: in cycle k the plant's outputs y(t_k) and the measured command go to
 * the controller, which steps once at t_k = k dt; its command acts over [t_k, t_k+1) (parallel:
 * the command of cycle k-1).  Row k of the series: t_k, y(t_k), the command that acts, the
 * controller's signals after its step k. */
#ifndef SMC_LOOP_H
#define SMC_LOOP_H

#include <stddef.h>

/* One side's wiring: parameters (value references and values), inputs, outputs read. */
typedef struct {
    const unsigned int *par_vr;
    const double *par;
    size_t n_par;
    const unsigned int *in_vr;     /* plant: the commands' inputs; controller: its inputs */
    size_t n_in;
    const unsigned int *out_vr;    /* plant: measured outputs; controller: commands then signals */
    size_t n_out;
} LoopSide;

typedef struct {
    LoopSide plant, ctl;
    /* Source of each controller input: i >= 0 the plant output i, i < 0 the command -1 - i
     * (the measured command: the adaptive law's u2). */
    const int *ctl_in_src;
    size_t n_cmd;                  /* the controller's first n_cmd outputs are the commands */
    long n_steps;                  /* rows = n_steps + 1 */
    double dt;                     /* control period [s] */
    int parallel;                  /* 0 sequential, 1 parallel (module text) */
    double *series;                /* (1 + plant n_out + ctl n_out) columns of n_steps + 1 rows */
    char *error;                   /* why the run stopped early ("" after a full run) */
    size_t error_size;
    /* Actuation phase, sequential only (bridge/core/cycle.py sub_steps): 0 < phase < 1 steps
     * [t_k, t_k + phase dt) with the previous command and the rest with u_k; 0: one step. */
    double phase;
} LoopSpec;

/* Run the loop; returns the number of complete rows (n_steps + 1 after a full run, fewer with
 * the reason in spec->error: a side that refused a parameter or a step). */
long smcLoopRun(const LoopSpec *spec);

#endif
