/* The bouncing ball, FMI 2.0 Model Exchange, written independently of liftmon: a state event
   (event indicator h) at each impact, where v <- -e v. States h (m), v (m/s); parameters g, e, h0.
   Outputs: ball.h (m), ball.v (m/s). Analytic: impacts at t1 = sqrt(2 h0 / g), then every
   2 e^k t1 later; apex k at e^(2k) h0. */
#include <math.h>
#include <stdlib.h>
#include <string.h>
#include "fmi2Functions.h"

enum { H, V, DH, DV, OH, OV, PG, PE, PH0, NR };
typedef struct { double r[NR]; double t; int init; } M;

static void update(M *m)
{
    double *r = m->r;
    r[DH] = r[V];
    r[DV] = -r[PG];
    r[OH] = r[H];
    r[OV] = r[V];
}

const char *fmi2GetTypesPlatform(void) { return fmi2TypesPlatform; }
const char *fmi2GetVersion(void) { return fmi2Version; }
fmi2Status fmi2SetDebugLogging(fmi2Component c, fmi2Boolean o, size_t n, const fmi2String x[]) { (void)c; (void)o; (void)n; (void)x; return fmi2OK; }
fmi2Component fmi2Instantiate(fmi2String name, fmi2Type type, fmi2String guid, fmi2String res,
                              const fmi2CallbackFunctions *cb, fmi2Boolean vis, fmi2Boolean log)
{
    M *m;
    (void)name; (void)guid; (void)res; (void)cb; (void)vis; (void)log;
    if (type != fmi2ModelExchange) return NULL;
    m = calloc(1, sizeof(M));
    m->r[PG] = 9.81; m->r[PE] = 0.8; m->r[PH0] = 1.0;
    return m;
}
void fmi2FreeInstance(fmi2Component c) { free(c); }
fmi2Status fmi2SetupExperiment(fmi2Component c, fmi2Boolean a, fmi2Real b, fmi2Real t0, fmi2Boolean d, fmi2Real e)
{ (void)a; (void)b; (void)d; (void)e; ((M *)c)->t = t0; return fmi2OK; }
fmi2Status fmi2EnterInitializationMode(fmi2Component c) { (void)c; return fmi2OK; }
fmi2Status fmi2ExitInitializationMode(fmi2Component c)
{ M *m = c; m->r[H] = m->r[PH0]; m->r[V] = 0.0; update(m); return fmi2OK; }
fmi2Status fmi2Terminate(fmi2Component c) { (void)c; return fmi2OK; }
fmi2Status fmi2Reset(fmi2Component c) { (void)c; return fmi2Error; }
fmi2Status fmi2GetReal(fmi2Component c, const fmi2ValueReference vr[], size_t n, fmi2Real v[])
{ M *m = c; size_t i; update(m); for (i = 0; i < n; ++i) { if (vr[i] >= NR) return fmi2Error; v[i] = m->r[vr[i]]; } return fmi2OK; }
fmi2Status fmi2SetReal(fmi2Component c, const fmi2ValueReference vr[], size_t n, const fmi2Real v[])
{ M *m = c; size_t i; for (i = 0; i < n; ++i) { if (vr[i] >= NR) return fmi2Error; m->r[vr[i]] = v[i]; } return fmi2OK; }
#define NONE(fn, T, q) fmi2Status fn(fmi2Component c, const fmi2ValueReference vr[], size_t n, q T v[]) \
    { (void)c; (void)vr; (void)v; return n ? fmi2Error : fmi2OK; }
NONE(fmi2GetInteger, fmi2Integer, ) NONE(fmi2GetBoolean, fmi2Boolean, ) NONE(fmi2GetString, fmi2String, )
NONE(fmi2SetInteger, fmi2Integer, const) NONE(fmi2SetBoolean, fmi2Boolean, const) NONE(fmi2SetString, fmi2String, const)
fmi2Status fmi2GetFMUstate(fmi2Component c, fmi2FMUstate *s) { (void)c; (void)s; return fmi2Error; }
fmi2Status fmi2SetFMUstate(fmi2Component c, fmi2FMUstate s) { (void)c; (void)s; return fmi2Error; }
fmi2Status fmi2FreeFMUstate(fmi2Component c, fmi2FMUstate *s) { (void)c; (void)s; return fmi2Error; }
fmi2Status fmi2SerializedFMUstateSize(fmi2Component c, fmi2FMUstate s, size_t *n) { (void)c; (void)s; (void)n; return fmi2Error; }
fmi2Status fmi2SerializeFMUstate(fmi2Component c, fmi2FMUstate s, fmi2Byte b[], size_t n) { (void)c; (void)s; (void)b; (void)n; return fmi2Error; }
fmi2Status fmi2DeSerializeFMUstate(fmi2Component c, const fmi2Byte b[], size_t n, fmi2FMUstate *s) { (void)c; (void)s; (void)b; (void)n; return fmi2Error; }
fmi2Status fmi2GetDirectionalDerivative(fmi2Component c, const fmi2ValueReference a[], size_t na,
    const fmi2ValueReference b[], size_t nb, const fmi2Real d[], fmi2Real e[])
{ (void)c; (void)a; (void)na; (void)b; (void)nb; (void)d; (void)e; return fmi2Error; }
fmi2Status fmi2EnterEventMode(fmi2Component c) { (void)c; return fmi2OK; }
fmi2Status fmi2NewDiscreteStates(fmi2Component c, fmi2EventInfo *e)
{
    M *m = c;
    memset(e, 0, sizeof *e);
    if (m->r[H] <= 0.0 && m->r[V] < 0.0) {  /* impact: reflect, and put the ball back on the floor */
        m->r[H] = 0.0;
        m->r[V] = -m->r[PE] * m->r[V];
        e->valuesOfContinuousStatesChanged = fmi2True;
    }
    return fmi2OK;
}
fmi2Status fmi2EnterContinuousTimeMode(fmi2Component c) { (void)c; return fmi2OK; }
fmi2Status fmi2CompletedIntegratorStep(fmi2Component c, fmi2Boolean a, fmi2Boolean *e, fmi2Boolean *t)
{ (void)c; (void)a; *e = fmi2False; *t = fmi2False; return fmi2OK; }
fmi2Status fmi2SetTime(fmi2Component c, fmi2Real t) { ((M *)c)->t = t; return fmi2OK; }
fmi2Status fmi2SetContinuousStates(fmi2Component c, const fmi2Real x[], size_t n)
{ if (n != 2) return fmi2Error; memcpy(((M *)c)->r, x, 2 * sizeof(double)); return fmi2OK; }
fmi2Status fmi2GetDerivatives(fmi2Component c, fmi2Real dx[], size_t n)
{ M *m = c; if (n != 2) return fmi2Error; update(m); dx[0] = m->r[DH]; dx[1] = m->r[DV]; return fmi2OK; }
fmi2Status fmi2GetEventIndicators(fmi2Component c, fmi2Real z[], size_t n)
{ if (n != 1) return fmi2Error; z[0] = ((M *)c)->r[H]; return fmi2OK; }
fmi2Status fmi2GetContinuousStates(fmi2Component c, fmi2Real x[], size_t n)
{ if (n != 2) return fmi2Error; memcpy(x, ((M *)c)->r, 2 * sizeof(double)); return fmi2OK; }
fmi2Status fmi2GetNominalsOfContinuousStates(fmi2Component c, fmi2Real x[], size_t n)
{ size_t i; (void)c; for (i = 0; i < n; ++i) x[i] = 1.0; return fmi2OK; }
