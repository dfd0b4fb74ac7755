/* Benchmark driver: the bare C cost of one SmcController law step (doStep of the controller
 * without any FMI layer), compiled by benchmarks/bench_controller_fmu.py with the FMU's own
 * sources.  Usage: law_driver N DT ADAPTIVE; prints the mean wall time of one doStep [ns]
 * and the last u1 (so the loop cannot be optimized away). */
#define _POSIX_C_SOURCE 199309L   /* clock_gettime under -std=c99 */
#include <stdio.h>
#include <stdlib.h>
#include <time.h>
#include "model.h"

int main(int argc, char **argv) {
    long n = argc > 1 ? atol(argv[1]) : 100000;
    double h = argc > 2 ? atof(argv[2]) : 1e-4;
    ModelInstance *inst = createInstance("bench", NULL, NULL, NULL, 0);
    if (!inst) return 1;
    inst->md.v[vr_adaptive] = argc > 3 ? atof(argv[3]) : 0.0;
    if (enterInitialization(inst, 0.0) != OK || exitInitialization(inst) != OK) return 1;
    struct timespec t0, t1;
    clock_gettime(CLOCK_MONOTONIC, &t0);
    for (long k = 0; k < n; k++) {
        double t = (double)k * h;
        inst->md.v[vr_q1] = 0.001 * (double)(k % 100);    /* a moving measurement */
        inst->md.v[vr_q1_dot] = 0.01;
        inst->md.v[vr_lambda] = 6.0 + 0.001 * (double)(k % 7);
        inst->md.v[vr_u2_applied] = inst->md.v[vr_u2];
        if (doStep(inst, t, h) != OK) return 2;
    }
    clock_gettime(CLOCK_MONOTONIC, &t1);
    double ns = ((double)(t1.tv_sec - t0.tv_sec) * 1e9 + (double)(t1.tv_nsec - t0.tv_nsec)) / (double)n;
    printf("%.1f %.17g\n", ns, inst->md.v[vr_u1]);
    freeInstance(inst);
    return 0;
}
