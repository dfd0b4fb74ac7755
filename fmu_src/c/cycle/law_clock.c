/* Linked into the cycle library's law (the ctl side of fmu_src/c/loop/side.c, build.py): a
 * realtime plant skips the cycles it missed, so the measurement after a gap is that of t_k,
 * not of the law's next communication point; the law's clock moves to t_k before its step, as
 * the Python controller is simply called with t_k (cosim.c's doStep insists on the match). */
#include "model.h"

__attribute__((visibility("default"))) void ctl_move_to(void *h, double t) { ((ModelInstance *)h)->time = t; }
