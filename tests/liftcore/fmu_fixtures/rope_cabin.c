/* A minimal lift written independently of liftmon, as a supplier's FMU would be: a cabin of mass m
   on a rope of stiffness k and damping c whose upper end is wound by a sheave of radius r at the
   speed reference w (input, rad/s), with viscous guide friction b v. FMI 2.0, Model Exchange and
   Co-Simulation (its own RK4 at 0.1 ms, inputs moving linearly within a step).

     s' = r w                      (rope end, m)
     y' = v                        (cabin displacement from its start height z0, m)
     m v' = k (s - y) + c (r w - v) - b v
   outputs: cabin.z = z0 + y (m), cabin.v (m/s), cabin.a (m/s2),
            rope.F = m g + k (s - y) + c (r w - v) (kN), guide.F = b v (N).

   -DFAULT_CRASH: dereferences NULL once t > 0.05 s; -DFAULT_HANG: never returns once t > 0.05 s.
   -DHOSTILE (with hostile.c linked in): fmi2Instantiate first runs liftmon_hostile(), the attacks a
   hostile tenant would add to an ordinary model, then goes on as the well-behaved model. */
#include <math.h>
#include <stdlib.h>
#include <string.h>
#include "fmi2Functions.h"

#define NX 3
enum { S, Y, V, DS, DY, DV, W, OZ, OV, OA, OF, OG, PM, PK, PC, PB, PR, PZ0, NR };
static const double START[NR] = {0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 200.0, 2.0e4, 150.0, 40.0, 0.1, 1.5};

typedef struct { double r[NR]; double t; double du; int cs; const fmi2CallbackFunctions *cb; } M;

static void fault(double t)
{
#if defined(FAULT_CRASH)
    if (t > 0.05) { volatile int *volatile p = NULL; *p = 1; }  /* a volatile pointer: the compiler cannot drop the store */
#elif defined(FAULT_HANG)
    if (t > 0.05) { volatile int spin = 1; while (spin) { } }
#else
    (void)t;
#endif
}

static void rhs(const double *p, double w, const double *x, double *dx)
{
    dx[0] = p[PR] * w;
    dx[1] = x[2];
    dx[2] = (p[PK] * (x[0] - x[1]) + p[PC] * (p[PR] * w - x[2]) - p[PB] * x[2]) / p[PM];
}

static void update(M *m)
{
    double *r = m->r;
    fault(m->t);
    rhs(r, r[W], r, r + DS);
    r[OZ] = r[PZ0] + r[Y];
    r[OV] = r[V];
    r[OA] = r[DV];
    r[OF] = (r[PM] * 9.81 + r[PK] * (r[S] - r[Y]) + r[PC] * (r[PR] * r[W] - r[V])) / 1000.0;
    r[OG] = r[PB] * r[V];
}

const char *fmi2GetTypesPlatform(void) { return fmi2TypesPlatform; }
const char *fmi2GetVersion(void) { return fmi2Version; }
fmi2Status fmi2SetDebugLogging(fmi2Component c, fmi2Boolean o, size_t n, const fmi2String x[]) { (void)c; (void)o; (void)n; (void)x; return fmi2OK; }

fmi2Component fmi2Instantiate(fmi2String name, fmi2Type type, fmi2String guid, fmi2String res,
                              const fmi2CallbackFunctions *cb, fmi2Boolean vis, fmi2Boolean log)
{
#ifdef HOSTILE
    extern void liftmon_hostile(void);
    liftmon_hostile();
#endif
    M *m = calloc(1, sizeof(M));
    (void)name; (void)guid; (void)res; (void)vis; (void)log;
    memcpy(m->r, START, sizeof START);
    m->cs = type == fmi2CoSimulation;
    m->cb = cb;
    return m;
}
void fmi2FreeInstance(fmi2Component c) { free(c); }
fmi2Status fmi2SetupExperiment(fmi2Component c, fmi2Boolean a, fmi2Real b, fmi2Real t0, fmi2Boolean d, fmi2Real e)
{ (void)a; (void)b; (void)d; (void)e; ((M *)c)->t = t0; return fmi2OK; }
fmi2Status fmi2EnterInitializationMode(fmi2Component c) { (void)c; return fmi2OK; }
fmi2Status fmi2ExitInitializationMode(fmi2Component c) { update((M *)c); return fmi2OK; }
fmi2Status fmi2Terminate(fmi2Component c) { (void)c; return fmi2OK; }
fmi2Status fmi2Reset(fmi2Component c) { memcpy(((M *)c)->r, START, sizeof START); return fmi2OK; }

fmi2Status fmi2GetReal(fmi2Component c, const fmi2ValueReference vr[], size_t n, fmi2Real v[])
{
    M *m = c; size_t i;
    update(m);
    for (i = 0; i < n; ++i) { if (vr[i] >= NR) return fmi2Error; v[i] = m->r[vr[i]]; }
    return fmi2OK;
}
fmi2Status fmi2SetReal(fmi2Component c, const fmi2ValueReference vr[], size_t n, const fmi2Real v[])
{
    M *m = c; size_t i;
    for (i = 0; i < n; ++i) { if (vr[i] >= NR) return fmi2Error; m->r[vr[i]] = v[i]; if (vr[i] == W) m->du = 0.0; }
    return fmi2OK;
}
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

/* Model Exchange */
fmi2Status fmi2EnterEventMode(fmi2Component c) { (void)c; return fmi2OK; }
fmi2Status fmi2NewDiscreteStates(fmi2Component c, fmi2EventInfo *e)
{ (void)c; memset(e, 0, sizeof *e); return fmi2OK; }
fmi2Status fmi2EnterContinuousTimeMode(fmi2Component c) { (void)c; return fmi2OK; }
fmi2Status fmi2CompletedIntegratorStep(fmi2Component c, fmi2Boolean a, fmi2Boolean *e, fmi2Boolean *t)
{ (void)c; (void)a; *e = fmi2False; *t = fmi2False; return fmi2OK; }
fmi2Status fmi2SetTime(fmi2Component c, fmi2Real t) { ((M *)c)->t = t; return fmi2OK; }
fmi2Status fmi2SetContinuousStates(fmi2Component c, const fmi2Real x[], size_t n)
{ if (n != NX) return fmi2Error; memcpy(((M *)c)->r, x, sizeof(double) * NX); return fmi2OK; }
fmi2Status fmi2GetDerivatives(fmi2Component c, fmi2Real dx[], size_t n)
{ M *m = c; if (n != NX) return fmi2Error; update(m); memcpy(dx, m->r + DS, sizeof(double) * NX); return fmi2OK; }
fmi2Status fmi2GetEventIndicators(fmi2Component c, fmi2Real z[], size_t n) { (void)c; (void)z; return n ? fmi2Error : fmi2OK; }
fmi2Status fmi2GetContinuousStates(fmi2Component c, fmi2Real x[], size_t n)
{ if (n != NX) return fmi2Error; memcpy(x, ((M *)c)->r, sizeof(double) * NX); return fmi2OK; }
fmi2Status fmi2GetNominalsOfContinuousStates(fmi2Component c, fmi2Real x[], size_t n)
{ size_t i; (void)c; for (i = 0; i < n; ++i) x[i] = 1.0; return fmi2OK; }

/* Co-Simulation: RK4 at <= 0.1 ms, w(t) = w(t_c) + dw (t - t_c) */
fmi2Status fmi2SetRealInputDerivatives(fmi2Component c, const fmi2ValueReference vr[], size_t n,
                                       const fmi2Integer order[], const fmi2Real v[])
{
    M *m = c; size_t i;
    for (i = 0; i < n; ++i) { if (vr[i] != W || order[i] != 1) return fmi2Error; m->du = v[i]; }
    return fmi2OK;
}
fmi2Status fmi2GetRealOutputDerivatives(fmi2Component c, const fmi2ValueReference vr[], size_t n,
                                        const fmi2Integer o[], fmi2Real v[])
{ (void)c; (void)vr; (void)o; (void)v; return n ? fmi2Error : fmi2OK; }
fmi2Status fmi2DoStep(fmi2Component c, fmi2Real tc, fmi2Real H, fmi2Boolean noPrior)
{
    M *m = c;
    double *x = m->r, w0 = m->r[W], k1[NX], k2[NX], k3[NX], k4[NX], xt[NX];
    int n = (int)ceil(H / 1e-4 - 1e-9), s, i;
    double h = H / n;
    (void)noPrior;
    for (s = 0; s < n; ++s) {
        double t = s * h;
        m->t = tc + t;
        fault(m->t);
        rhs(m->r, w0 + m->du * t, x, k1);
        for (i = 0; i < NX; ++i) xt[i] = x[i] + 0.5 * h * k1[i];
        rhs(m->r, w0 + m->du * (t + 0.5 * h), xt, k2);
        for (i = 0; i < NX; ++i) xt[i] = x[i] + 0.5 * h * k2[i];
        rhs(m->r, w0 + m->du * (t + 0.5 * h), xt, k3);
        for (i = 0; i < NX; ++i) xt[i] = x[i] + h * k3[i];
        rhs(m->r, w0 + m->du * (t + h), xt, k4);
        for (i = 0; i < NX; ++i) x[i] += h / 6.0 * (k1[i] + 2 * k2[i] + 2 * k3[i] + k4[i]);
    }
    m->r[W] = w0 + m->du * H;
    m->t = tc + H;
    return fmi2OK;
}
fmi2Status fmi2CancelStep(fmi2Component c) { (void)c; return fmi2Error; }
fmi2Status fmi2GetStatus(fmi2Component c, const fmi2StatusKind s, fmi2Status *v) { (void)c; (void)s; (void)v; return fmi2Discard; }
fmi2Status fmi2GetRealStatus(fmi2Component c, const fmi2StatusKind s, fmi2Real *v) { (void)c; (void)s; (void)v; return fmi2Discard; }
fmi2Status fmi2GetIntegerStatus(fmi2Component c, const fmi2StatusKind s, fmi2Integer *v) { (void)c; (void)s; (void)v; return fmi2Discard; }
fmi2Status fmi2GetBooleanStatus(fmi2Component c, const fmi2StatusKind s, fmi2Boolean *v) { (void)c; (void)s; (void)v; return fmi2Discard; }
fmi2Status fmi2GetStringStatus(fmi2Component c, const fmi2StatusKind s, fmi2String *v) { (void)c; (void)s; (void)v; return fmi2Discard; }
