/* The compiled closed loop (loop.h): the two sides of side.c stepped in simulate's order. */
#include <stdio.h>
#include <string.h>
#include "loop.h"

#define LOOP_API __attribute__((visibility("default")))
#define MAX_SIGNALS 32   /* the widest side has 8 outputs read per cycle */

/* The side API of side.c, once per side (plant_*, ctl_*). */
#define SIDE_DECLARE(S)                                                                    \
    void *S##_create(const unsigned int *vr, size_t n, const double *values, int *status); \
    int S##_set(void *h, const unsigned int *vr, size_t n, const double *values);          \
    int S##_get(void *h, const unsigned int *vr, size_t n, double *values);                \
    int S##_step(void *h, double t, double dt);                                            \
    const char *S##_message(void *h);                                                      \
    void S##_free(void *h);
SIDE_DECLARE(plant)
SIDE_DECLARE(ctl)

enum { ST_OK = 0, ST_WARNING = 1 };   /* model.h's Status: above Warning is a failure */

static void fail(const LoopSpec *s, const char *side, const char *what, long k, const char *msg) {
    snprintf(s->error, s->error_size, "%s: %s at cycle %ld: %s", side, what, k,
             msg && msg[0] ? msg : "no log message");
}

/* Row k: t_k, the plant's outputs, the commands that act, the controller's signals (one
 * column per signal, column-major: each column is one contiguous numpy array). */
static void record(const LoopSpec *s, long k, double t, const double *y, const double *cmd,
                   const double *cout) {
    size_t rows = (size_t)s->n_steps + 1, c = 0;
    double *col = s->series + (size_t)k;
    col[rows * c++] = t;
    for (size_t i = 0; i < s->plant.n_out; i++) col[rows * c++] = y[i];
    for (size_t i = 0; i < s->n_cmd; i++) col[rows * c++] = cmd[i];
    for (size_t i = s->n_cmd; i < s->ctl.n_out; i++) col[rows * c++] = cout[i];
}

/* The controller's inputs: plant outputs and the measured command (module text of loop.h). */
static void gather(const LoopSpec *s, const double *y, const double *echo, double *in) {
    for (size_t i = 0; i < s->ctl.n_in; i++) {
        int src = s->ctl_in_src[i];
        in[i] = src >= 0 ? y[src] : echo[-1 - src];
    }
}

/* The plant's steps of cycle k (bridge/core/cycle.py sub_steps): one of dt with `acting`, or
 * at a phase [t_k, a_k) with `held` then [a_k, t_k+1) with `acting`, a_k = t_k + phase dt. */
static int step_plant(const LoopSpec *s, void *plant, long k, double t, const double *held,
                      const double *acting) {
    size_t nc = s->n_cmd;
    if (s->phase > 0.0 && !s->parallel) {
        double h = s->phase * s->dt, a = t + h;
        if (plant_set(plant, s->plant.in_vr, nc, held) > ST_WARNING ||
            plant_step(plant, t, h) > ST_WARNING)
            return 0;
        t = a;
        h = (double)(k + 1) * s->dt - a;
        return plant_set(plant, s->plant.in_vr, nc, acting) <= ST_WARNING &&
               plant_step(plant, t, h) <= ST_WARNING;
    }
    return plant_set(plant, s->plant.in_vr, nc, acting) <= ST_WARNING &&
           plant_step(plant, t, s->dt) <= ST_WARNING;
}

static long run(const LoopSpec *s, void *plant, void *ctl) {
    double y[MAX_SIGNALS], cout[MAX_SIGNALS], in[MAX_SIGNALS];
    double applied[MAX_SIGNALS], pending[MAX_SIGNALS], held[MAX_SIGNALS];
    size_t nc = s->n_cmd;
    /* u(0): the controller's outputs before its first step act at t0 (lambda feeds through) */
    if (ctl_get(ctl, s->ctl.out_vr, nc, applied) > ST_WARNING) {
        fail(s, "controller", "get u(0)", 0, ctl_message(ctl));
        return 0;
    }
    memcpy(pending, applied, nc * sizeof *applied);
    if (plant_set(plant, s->plant.in_vr, nc, applied) > ST_WARNING ||
        plant_get(plant, s->plant.out_vr, s->plant.n_out, y) > ST_WARNING) {
        fail(s, "plant", "set u(0)", 0, plant_message(plant));
        return 0;
    }
    const double *echo = s->parallel ? pending : applied;
    for (long k = 0; k <= s->n_steps; k++) {
        double t = (double)k * s->dt;             /* t_k = k dt, never a running sum */
        gather(s, y, echo, in);
        if (ctl_set(ctl, s->ctl.in_vr, s->ctl.n_in, in) > ST_WARNING ||
            ctl_step(ctl, t, s->dt) > ST_WARNING ||
            ctl_get(ctl, s->ctl.out_vr, s->ctl.n_out, cout) > ST_WARNING) {
            fail(s, "controller", "step", k, ctl_message(ctl));
            return k;
        }
        const double *acting = cout;
        memcpy(held, applied, nc * sizeof *applied);   /* in force over [t_k, a_k) */
        if (s->parallel) {                       /* u_k acts one period later (Jacobi step) */
            memcpy(applied, pending, nc * sizeof *applied);
            memcpy(pending, cout, nc * sizeof *cout);
            acting = applied;
        } else {
            memcpy(applied, cout, nc * sizeof *cout);
        }
        record(s, k, t, y, acting, cout);
        if (k == s->n_steps) break;
        if (!step_plant(s, plant, k, t, held, acting) ||
            plant_get(plant, s->plant.out_vr, s->plant.n_out, y) > ST_WARNING) {
            fail(s, "plant", "doStep", k, plant_message(plant));
            return k + 1;
        }
    }
    return s->n_steps + 1;
}

LOOP_API long smcLoopRun(const LoopSpec *s) {
    int st = ST_OK;
    s->error[0] = '\0';
    if (s->plant.n_out > MAX_SIGNALS || s->ctl.n_out > MAX_SIGNALS || s->ctl.n_in > MAX_SIGNALS) {
        snprintf(s->error, s->error_size, "more than %d signals on a side", MAX_SIGNALS);
        return 0;
    }
    void *plant = plant_create(s->plant.par_vr, s->plant.n_par, s->plant.par, &st);
    if (!plant || st > ST_WARNING) {
        fail(s, "plant", "initialization", 0, plant ? plant_message(plant) : "out of memory");
        plant_free(plant);
        return 0;
    }
    void *ctl = ctl_create(s->ctl.par_vr, s->ctl.n_par, s->ctl.par, &st);
    long rows = 0;
    if (!ctl || st > ST_WARNING)
        fail(s, "controller", "initialization", 0, ctl ? ctl_message(ctl) : "out of memory");
    else
        rows = run(s, plant, ctl);
    ctl_free(ctl);
    plant_free(plant);
    return rows;
}
