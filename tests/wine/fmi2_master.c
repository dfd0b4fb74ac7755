/* A minimal FMI 2.0 co-simulation master for the win64 DLL of an FMU, run under wine64 by
 * tests/system/test_interop_wine.py: loads the DLL, instantiates it, and steps it over the input
 * sequence of a binary file, writing every output after every step as raw doubles -- so the
 * test compares the Windows binary's numbers with the Linux binary's bit for bit.
 *
 * usage: fmi2_master.exe DLL GUID RESOURCE_URI STEP_S N_IN IN_VR... N_OUT OUT_VR... IN.bin OUT.bin
 * IN.bin: per step N_IN doubles; OUT.bin: per step (outputs after the inputs are set at t0,
 * then after each step) N_OUT doubles. Exit status 0, or 1 with a message on stderr. */
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <windows.h>
#include "fmi2Functions.h"

static void logger(fmi2ComponentEnvironment env, fmi2String name, fmi2Status status,
                   fmi2String category, fmi2String message, ...) {
    va_list args;
    (void)env; (void)status;
    fprintf(stderr, "%s [%s]: ", name, category);
    va_start(args, message);
    vfprintf(stderr, message, args);
    va_end(args);
    fputc('\n', stderr);
}

static FARPROC need(HMODULE dll, const char *name) {
    FARPROC f = GetProcAddress(dll, name);
    if (!f) { fprintf(stderr, "missing export %s\n", name); exit(1); }
    return f;
}

#define CHECK(call) do { if ((call) > fmi2Warning) { fprintf(stderr, "%s failed\n", #call); return 1; } } while (0)

int main(int argc, char **argv) {
    int a = 1;
    const char *dll_path = argv[a++], *guid = argv[a++], *resources = argv[a++];
    double h = atof(argv[a++]);
    size_t n_in = (size_t)atoi(argv[a++]), n_out, i;
    fmi2ValueReference in_vr[16], out_vr[16];
    double in[16], out[16], t = 0.0;
    long k = 0;
    for (i = 0; i < n_in; i++) in_vr[i] = (fmi2ValueReference)atoi(argv[a++]);
    n_out = (size_t)atoi(argv[a++]);
    for (i = 0; i < n_out; i++) out_vr[i] = (fmi2ValueReference)atoi(argv[a++]);
    FILE *fin = fopen(argv[a++], "rb"), *fout = fopen(argv[a++], "wb");
    if (!fin || !fout || argc != a) { fprintf(stderr, "bad arguments or files\n"); return 1; }

    HMODULE dll = LoadLibraryA(dll_path);
    if (!dll) { fprintf(stderr, "LoadLibrary failed: %lu\n", GetLastError()); return 1; }
    fmi2InstantiateTYPE *instantiate = (fmi2InstantiateTYPE *)need(dll, "fmi2Instantiate");
    fmi2SetupExperimentTYPE *setup = (fmi2SetupExperimentTYPE *)need(dll, "fmi2SetupExperiment");
    fmi2EnterInitializationModeTYPE *enter = (fmi2EnterInitializationModeTYPE *)need(dll, "fmi2EnterInitializationMode");
    fmi2ExitInitializationModeTYPE *leave = (fmi2ExitInitializationModeTYPE *)need(dll, "fmi2ExitInitializationMode");
    fmi2SetRealTYPE *set_real = (fmi2SetRealTYPE *)need(dll, "fmi2SetReal");
    fmi2GetRealTYPE *get_real = (fmi2GetRealTYPE *)need(dll, "fmi2GetReal");
    fmi2DoStepTYPE *do_step = (fmi2DoStepTYPE *)need(dll, "fmi2DoStep");
    fmi2TerminateTYPE *terminate = (fmi2TerminateTYPE *)need(dll, "fmi2Terminate");
    fmi2FreeInstanceTYPE *free_instance = (fmi2FreeInstanceTYPE *)need(dll, "fmi2FreeInstance");

    fmi2CallbackFunctions cb = {logger, calloc, free, NULL, NULL};
    fmi2Component c = instantiate("wine", fmi2CoSimulation, guid, resources, &cb, fmi2False, fmi2False);
    if (!c) { fprintf(stderr, "fmi2Instantiate failed\n"); return 1; }
    CHECK(setup(c, fmi2False, 0.0, 0.0, fmi2False, 0.0));
    CHECK(enter(c));
    CHECK(leave(c));
    while (fread(in, sizeof(double), n_in, fin) == n_in) {
        CHECK(set_real(c, in_vr, n_in, in));
        if (k == 0) {  /* the outputs at t0, after the inputs at t0 are set */
            CHECK(get_real(c, out_vr, n_out, out));
            fwrite(out, sizeof(double), n_out, fout);
        }
        CHECK(do_step(c, t, h, fmi2True));
        k++;
        t = k * h;  /* time is start + k h, never accumulated */
        CHECK(get_real(c, out_vr, n_out, out));
        fwrite(out, sizeof(double), n_out, fout);
    }
    CHECK(terminate(c));
    free_instance(c);
    fclose(fin);
    fclose(fout);
    return 0;
}
