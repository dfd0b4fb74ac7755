/* Benchmark driver: the bare C cost of one communication step, without any FMI layer.
 * Compiled (by benchmarks/bench_fmu_step.py) with the same model and cosim sources as the FMU.
 * Usage: driver N STEP [u1 u2]; prints the mean wall time of one doStep in nanoseconds. */
#define _POSIX_C_SOURCE 199309L   /* clock_gettime under -std=c99 */
#include <stdio.h>
#include <stdlib.h>
#include <time.h>
#include "model.h"

int main(int argc, char **argv) {
    long n = argc > 1 ? atol(argv[1]) : 10000;
    double h = argc > 2 ? atof(argv[2]) : 1e-3;
    ModelInstance *inst = createInstance("bench", NULL, NULL, NULL, 0);
    if (!inst || enterInitialization(inst, 0.0) != OK || exitInitialization(inst) != OK) return 1;
    for (int i = 3; i < argc && i - 2 < N_VR; i++) inst->md.v[i - 2] = atof(argv[i]);  /* inputs */
    struct timespec t0, t1;
    clock_gettime(CLOCK_MONOTONIC, &t0);
    for (long k = 0; k < n; k++) {
        if (doStep(inst, (double)k * h, h) != OK) return 2;
        modelOutputs(&inst->md);
    }
    clock_gettime(CLOCK_MONOTONIC, &t1);
    double ns = ((double)(t1.tv_sec - t0.tv_sec) * 1e9 + (double)(t1.tv_nsec - t0.tv_nsec)) / (double)n;
    printf("%.1f %.17g\n", ns, inst->md.s.x);
    freeInstance(inst);
    return 0;
}
