/* Benchmark driver: the bare C cost of the plant alone on a closed-loop run's grid -- the
 * doStep + modelOutputs of driver.c, with the run's parameters and its commands replayed
 * (benchmarks/bench_compiled_loop.py writes them).  Usage: plant_replay FILE; FILE holds
 * doubles: n_par, n_in, n_steps, dt, then n_par (vr, value) pairs, n_in input vrs, and
 * n_steps x n_in inputs.  Prints the mean wall time of one step [ns] and the last position. */
#define _POSIX_C_SOURCE 199309L   /* clock_gettime under -std=c99 */
#include <stdio.h>
#include <stdlib.h>
#include <time.h>
#include "model.h"

static double *readAll(const char *path, long *n) {
    FILE *f = fopen(path, "rb");
    if (!f) return NULL;
    fseek(f, 0, SEEK_END);
    *n = ftell(f) / (long)sizeof(double);
    fseek(f, 0, SEEK_SET);
    double *b = malloc((size_t)*n * sizeof *b);
    if (b && fread(b, sizeof *b, (size_t)*n, f) != (size_t)*n) { free(b); b = NULL; }
    fclose(f);
    return b;
}

int main(int argc, char **argv) {
    long size;
    double *b = argc > 1 ? readAll(argv[1], &size) : NULL;
    if (!b || size < 4) return 1;
    long np = (long)b[0], ni = (long)b[1], n = (long)b[2];
    double h = b[3];
    const double *par = b + 4, *vin = par + 2 * np, *u = vin + ni;
    ModelInstance *inst = createInstance("bench", NULL, NULL, NULL, 0);
    if (!inst || enterInitialization(inst, 0.0) != OK) return 1;
    for (long i = 0; i < np; i++) inst->md.v[(int)par[2 * i]] = par[2 * i + 1];
    if (exitInitialization(inst) != OK) return 1;
    struct timespec t0, t1;
    clock_gettime(CLOCK_MONOTONIC, &t0);
    for (long k = 0; k < n; k++) {
        for (long i = 0; i < ni; i++) inst->md.v[(int)vin[i]] = u[k * ni + i];
        if (doStep(inst, (double)k * h, h) != OK) return 2;
        modelOutputs(&inst->md);
    }
    clock_gettime(CLOCK_MONOTONIC, &t1);
    double ns = ((double)(t1.tv_sec - t0.tv_sec) * 1e9 + (double)(t1.tv_nsec - t0.tv_nsec)) / (double)n;
    printf("%.1f %.17g\n", ns, inst->md.s.x);
    freeInstance(inst);
    free(b);
    return 0;
}
