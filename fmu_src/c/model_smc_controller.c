/* SmcController: the sampled controllers of law.c as a co-simulation model.
 *
 * Timing (the sampled law of `smc-hil simulate`): doStep(t_k, h) samples the inputs (the
 * measurement y(t_k)), runs the law once at t = t_k with dt = h and sets the outputs to the
 * command u_k, which they hold until the next doStep (zero-order hold): the communication step
 * is the control period.  Before the first doStep the outputs are u(0) (gravity compensation
 * and u2_start; the drive's u_start), as Python's initial_command().  Outputs depend on no
 * input directly (no feedthrough), so a master may step the controller first and the plant
 * after it with u_k, which is simulate's order.
 *
 * This file maps the variable table onto law.h; the law itself is in law.c. */
#include <math.h>
#include <stdio.h>
#include "model.h"

/* LawConfig of the parameters (cheap: built once per step, so the law never sees v[]). */
static void lawConfig(const ModelData *md, LawConfig *c) {
    c->family = (int)P(family);
    c->adaptive = P(adaptive) != 0.0;
    c->decoupling = P(decoupling) != 0.0;
    c->m1 = P(m1); c->m2 = P(m2); c->gamma = P(gamma); c->g = P(g); c->c = P(c);
    c->gamma_m = P(gamma_m); c->gamma_g = P(gamma_g);
    c->ref_kind = (int)P(ref_kind);
    c->q_f = P(q_f); c->w = P(w); c->q_0 = P(q_0); c->amplitude = P(amplitude); c->frequency = P(frequency);
    c->lambda_kind = (int)P(lambda_kind);
    c->lambda_d = P(lambda_d); c->lambda_end = P(lambda_end); c->t_change = P(t_change); c->rate = P(rate);
    c->x_ref = P(x_ref);
    const double n1[] = {P(V_M1), P(alpha_star1), P(beta1), P(K1), P(k1_1), P(k2_1), P(kp1), P(ki1),
                         P(kd1), P(u1_min), P(u1_max)};
    const double n2[] = {P(V_M2), P(alpha_star2), P(beta2), P(K2), P(k1_2), P(k2_2), P(kp2), P(ki2),
                         P(kd2), P(u2_min), P(u2_max)};
    const double *n[2] = {n1, n2};
    for (int i = 0; i < 2; i++) {
        ChannelConfig *ch = &c->ch[i];
        ch->kind = (int)P(controller_kind);
        ch->direction = i == 0 ? 1.0 : -1.0;     /* u2 decreases s2'' */
        ch->V_M = n[i][0]; ch->alpha_star = n[i][1]; ch->beta = n[i][2]; ch->K = n[i][3];
        ch->k1 = n[i][4]; ch->k2 = n[i][5]; ch->kp = n[i][6]; ch->ki = n[i][7]; ch->kd = n[i][8];
        ch->lo = n[i][9]; ch->hi = n[i][10];
    }
    if (c->family == family_robot) {
        c->u_start[0] = lawGravityCompensation(c);
        c->u_start[1] = P(u2_start);
    } else {
        c->u_start[0] = P(u_start);
        c->u_start[1] = 0.0;
    }
}

/* The law's output into the variables of the family (the other family's stay 0). */
static void writeOutputs(ModelData *md, const LawOutput *o) {
    for (int vr = 1; vr < N_VR; vr++)
        if (VARS[vr].kind == 'o') md->v[vr] = 0.0;
    if ((int)P(family) == family_robot) {
        P(u1) = o->u1; P(u2) = o->u2; P(s1) = o->s1; P(s2) = o->s2;
        P(q1_ref) = o->q1_ref; P(lambda_ref) = o->lambda_ref;
        P(mbar_hat) = md->s.mbar_hat; P(gbar_hat) = md->s.gbar_hat;
    } else {
        P(u) = o->u1; P(s) = o->s1; P(x1_ref) = o->q1_ref;
    }
}

/* The channels the chosen law uses (the drive: channel 1 only). */
static int channels(const ModelData *md) { return (int)P(family) == family_robot ? 2 : 1; }

Status modelCheckParameters(ModelInstance *inst) {
    const ModelData *md = &inst->md;
    Status status = OK;
    /* The declared ranges are checked by cosim.c; here the open bounds and the relations
     * (those of controller.suboptimal.SubOptimalParams and the scenario's limits). */
    int sub = (int)P(controller_kind) == controller_kind_suboptimal;
    REQUIRE(!sub || P(V_M1) > 0.0, V_M1, "must be > 0");
    REQUIRE(!sub || P(alpha_star1) > 0.0, alpha_star1, "must be in (0, 1]");
    REQUIRE(!sub || P(beta1) < 1.0, beta1, "must be in [0, 1)");
    REQUIRE(P(u1_max) > P(u1_min), u1_max, "must be > u1_min");
    if (channels(md) == 2) {
        REQUIRE(!sub || P(V_M2) > 0.0, V_M2, "must be > 0");
        REQUIRE(!sub || P(alpha_star2) > 0.0, alpha_star2, "must be in (0, 1]");
        REQUIRE(!sub || P(beta2) < 1.0, beta2, "must be in [0, 1)");
        REQUIRE(P(u2_max) > P(u2_min), u2_max, "must be > u2_min");
    }
    return status;
}

/* Start of a run: the law reset and the outputs u(0). */
void modelInitialize(ModelData *md) {
    LawConfig cfg;
    LawOutput out;
    lawConfig(md, &cfg);
    lawReset(&cfg, &md->s);
    lawInitialOutput(&cfg, &md->s, &out);
    writeOutputs(md, &out);
}

/* The outputs change only in doStep (no direct feedthrough): nothing to recompute. */
void modelOutputs(ModelData *md) { (void)md; }

/* ---- the family hooks of model.h --------------------------------------------------------- */

Status familyStep(ModelInstance *inst, double tc, double step, char *why, size_t size) {
    ModelData *md = &inst->md;
    LawConfig cfg;
    LawOutput out;
    (void)why; (void)size;   /* a non-finite result is caught by cosim.c's output check */
    lawConfig(md, &cfg);
    if (cfg.family == family_robot)
        lawRobotStep(&cfg, &md->s, tc, P(q1), P(q1_dot), P(lambda), P(u2_applied), step, &out);
    else
        lawDriveStep(&cfg, &md->s, P(x1), P(x2), step, &out);
    writeOutputs(md, &out);
    inst->nSteps++;
    return OK;
}

size_t familyStateSize(void) { return LAW_STATE_FIELDS; }

void familySaveState(const ModelInstance *inst, double *b) { lawSave(&inst->md.s, b); }

/* The flags must be 0 or 1; the values are checked by familyStateValid. */
int familyLoadState(ModelInstance *inst, const double *b) {
    LawState s;
    lawLoad(&s, b);
    if ((s.has_prev != 0.0 && s.has_prev != 1.0) || (s.ch[0].has_prev != 0.0 && s.ch[0].has_prev != 1.0) ||
        (s.ch[1].has_prev != 0.0 && s.ch[1].has_prev != 1.0))
        return 0;
    inst->md.s = s;
    return 1;
}

/* Every field finite, and each command inside its channel's limits (the law clips it there). */
Status familyStateValid(ModelInstance *inst, const char *what) {
    const ModelData *md = &inst->md;
    double b[LAW_STATE_FIELDS];
    lawSave(&md->s, b);
    for (int i = 0; i < LAW_STATE_FIELDS; i++)
        if (!isfinite(b[i])) {
            logError(inst, "%s: FMU state is inconsistent: field %d of the law's memory is %g", what, i, b[i]);
            return Error;
        }
    const double lo[2] = {P(u1_min), P(u2_min)}, hi[2] = {P(u1_max), P(u2_max)};
    for (int i = 0; i < channels(md); i++) {
        double u = md->s.ch[i].u;
        if (inst->state & (StateStepMode | StateTerminated) && !(u >= lo[i] && u <= hi[i])) {
            logError(inst, "%s: FMU state is inconsistent: command of channel %d = %.17g outside "
                     "[%g, %g]", what, i + 1, u, lo[i], hi[i]);
            return Error;
        }
    }
    return OK;
}
