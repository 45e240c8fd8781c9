/* The reference run's loop in C: `hil.harness.reference.run_reference`'s fast path.
 *
 * The paper's law (src/ecu/c/law.c, the C ECU's transcription of ecu.controller and
 * ecu.observer) for every carriage, and the ideal train's RK4 step (a transcription of
 * plant.rk4's generated code, which is plant.model's list code written out), stepped in
 * one loop that writes the trace's rows and checks for a runaway as
 * hil.harness.runaway does. Every expression is the Python one, operand for operand
 * and in the same order, built with -ffp-contract=off: the trace is the same doubles
 * (tests/unit/test_fastref.py holds it equal to the pure-Python path, array by array).
 *
 * What it does not cover stays in Python (run_reference decides): real brakes, the
 * predictive law, a quantising link, any controller other than the paper's law on the
 * complete velocity graph.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>

#include <math.h>
#include <stdbool.h>
#include <string.h>

#include "law.h"

#define GRAVITY 9.81

typedef struct {
    PyObject_HEAD
    int n, points;
    double dt;
    double *gap, *kappa, *eps;           /* per coupler (n - 1) */
    double *c0, *c1, *c2, *inv_mass;     /* per carriage */
    double *mg, *cm, *mass;              /* m g, 0.004 m and m of each carriage */
    double *track_pos;                   /* points */
    double *seg;                         /* (points - 1) x 6: start, length, g0, dg, c0, dc */
    double *fixed;                       /* n x (points + 1): the region's term, or NaN */
    unsigned char *is_fixed;             /* n x (points + 1) */
    double *base_mu;                     /* NaN: unlimited */
    unsigned char *has_mu;
    int events;
    int *ev_car;
    double *ev_start, *ev_duration, *ev_mu;
    double v_limit, max_deformation;
    rb_law *laws;
    double *x, *v;                       /* the state */
    unsigned char *limited;              /* last period's adhesion flags */
    double *dl_last;                     /* the last period's couplers (for the error) */
    void *block;                         /* every array above, one allocation */
} Reference;

/* bisect.bisect_right(a, x) */
static int bisect_right(const double *a, int len, double x)
{
    int lo = 0, hi = len;
    while (lo < hi) {
        int mid = (lo + hi) / 2;
        if (x < a[mid]) {
            hi = mid;
        } else {
            lo = mid + 1;
        }
    }
    return lo;
}

/* TrainModel._track_term(x, i) */
static double track_term(const Reference *r, double x, int i)
{
    int region = bisect_right(r->track_pos, r->points, x);
    int at = i * (r->points + 1) + region;
    if (r->is_fixed[at]) {
        return r->fixed[at];
    }
    const double *s = r->seg + 6 * (region - 1);
    double w = (x - s[0]) / s[1];
    return r->mg[i] * (s[2] + w * s[3]) + r->cm[i] * (s[4] + w * s[5]);
}

/* One RK4 stage: the accelerations a at (xs, vs), with disturbances d; on the first
 * stage (C, D, P not NULL) also the coupler forces C, deformations D and phi P. The
 * Python writes the first stage as P = ahead - behind - R + d, a = (P - b) / m and the
 * others as one expression: the same operations in the same order. */
static void stage(const Reference *r, const double *xs, const double *vs, const double *b,
                  const double *d, double *a, double *C, double *D, double *P)
{
    int n = r->n;
    double cpl[64];
    double *c = (C != NULL) ? C : cpl;
    for (int j = 0; j < n - 1; j++) {
        double z = xs[j] - xs[j + 1] - r->gap[j];
        if (D != NULL) {
            D[j] = z;
        }
        c[j] = r->kappa[j] * (1.0 + r->eps[j] * z * z) * z;
    }
    for (int i = 0; i < n; i++) {
        double vel = vs[i];
        double s = fabs(vel);
        double running = (vel != 0.0) ? copysign(r->c0[i] + r->c1[i] * s + r->c2[i] * s * s, vel)
                                      : 0.0;
        double ahead = (i > 0) ? c[i - 1] : 0.0;
        double behind = (i < n - 1) ? c[i] : 0.0;
        double phi = ahead - behind - (running + track_term(r, xs[i], i)) + d[i];
        if (P != NULL) {
            P[i] = phi;
        }
        a[i] = (phi - b[i]) * r->inv_mass[i];
    }
}

static void Reference_dealloc(Reference *self)
{
    PyMem_Free(self->block);
    Py_TYPE(self)->tp_free((PyObject *)self);
}

/* A sequence of n floats into out; -1 with an exception naming `what`. */
static int read_doubles(PyObject *seq, Py_ssize_t n, double *out, const char *what)
{
    PyObject *fast = PySequence_Fast(seq, what);
    if (fast == NULL) {
        return -1;
    }
    if (PySequence_Fast_GET_SIZE(fast) != n) {
        PyErr_Format(PyExc_ValueError, "%s: %zd values, not %zd", what,
                     PySequence_Fast_GET_SIZE(fast), n);
        Py_DECREF(fast);
        return -1;
    }
    for (Py_ssize_t k = 0; k < n; k++) {
        PyObject *item = PySequence_Fast_GET_ITEM(fast, k);
        if (item == Py_None) {
            out[k] = NAN;
            continue;
        }
        out[k] = PyFloat_AsDouble(item);
        if (out[k] == -1.0 && PyErr_Occurred()) {
            Py_DECREF(fast);
            return -1;
        }
    }
    Py_DECREF(fast);
    return 0;
}

static int count_of(PyObject *seq, const char *what)
{
    Py_ssize_t size = PySequence_Size(seq);
    if (size < 0) {
        PyErr_Format(PyExc_TypeError, "%s: not a sequence", what);
        return -1;
    }
    return (int)size;
}

static int Reference_fill(Reference *self, int n, int points, int nev, double dt,
                          double v_limit, double max_deformation, PyObject *couplers,
                          PyObject *carriages, PyObject *masses, PyObject *mass_terms,
                          PyObject *track_pos, PyObject *segments, PyObject *regions,
                          PyObject *base_mu, PyObject *events, PyObject *laws, PyObject *x0,
                          PyObject *v0);

/* Reference(dt, couplers, carriages, masses, mass_terms, track_pos, segments, regions,
 *           base_mu, events, laws, x0, v0, v_limit, max_deformation)
 *   couplers: (gaps, stiffness, hardening); carriages: (c0, c1, c2, inv_mass);
 *   mass_terms: (mg, cm); segments: flat 6 per segment; regions: n lists of points+1
 *   terms or None; base_mu: n values or None; events: flat (carriage, start, duration,
 *   mu) x E; laws: n tuples (index, mass, v0, decel, gap_ahead, gap_behind, gains(13),
 *   terms(4)). */
static int Reference_init(Reference *self, PyObject *args, PyObject *kwds)
{
    (void)kwds;
    double dt, v_limit, max_deformation;
    PyObject *couplers, *carriages, *masses, *mass_terms, *track_pos, *segments, *regions;
    PyObject *base_mu, *events, *laws, *x0, *v0;
    if (!PyArg_ParseTuple(args, "dOOOOOOOOOOOOdd", &dt, &couplers, &carriages, &masses,
                          &mass_terms, &track_pos, &segments, &regions, &base_mu, &events,
                          &laws, &x0, &v0, &v_limit, &max_deformation)) {
        return -1;
    }
    int n = count_of(masses, "masses");
    int points = count_of(track_pos, "track positions");
    int nev = count_of(events, "events");
    if (n < 0 || points < 0 || nev < 0) {
        return -1;
    }
    if (n < 2 || n > 64 || points < 1 || nev % 4 != 0) {
        PyErr_Format(PyExc_ValueError, "fast reference: n = %d (2..64), %d track points, "
                     "%d event values", n, points, nev);
        return -1;
    }
    nev /= 4;
    size_t doubles = 3 * (size_t)(n - 1) + 7 * (size_t)n + (size_t)points
                     + 6 * (size_t)(points - 1) + (size_t)n * (points + 1) + (size_t)n
                     + 3 * (size_t)nev + 3 * (size_t)n;
    size_t bytes = doubles * sizeof(double) + (size_t)n * sizeof(rb_law)
                   + (size_t)nev * sizeof(int) + (size_t)n * (points + 1) + 2 * (size_t)n + 16;
    PyMem_Free(self->block);
    self->block = PyMem_Calloc(1, bytes);
    if (self->block == NULL) {
        PyErr_NoMemory();
        return -1;
    }
    if (Reference_fill(self, n, points, nev, dt, v_limit, max_deformation, couplers,
                       carriages, masses, mass_terms, track_pos, segments, regions, base_mu,
                       events, laws, x0, v0) < 0) {
        PyMem_Free(self->block);
        self->block = NULL;
        return -1;
    }
    return 0;
}

/* Reference_init's second half: lay out the block and read every table into it. */
static int Reference_fill(Reference *self, int n, int points, int nev, double dt,
                          double v_limit, double max_deformation, PyObject *couplers,
                          PyObject *carriages, PyObject *masses, PyObject *mass_terms,
                          PyObject *track_pos, PyObject *segments, PyObject *regions,
                          PyObject *base_mu, PyObject *events, PyObject *laws, PyObject *x0,
                          PyObject *v0)
{
    rb_law *law_block = (rb_law *)self->block;
    double *p = (double *)(law_block + n);
    self->laws = law_block;
    self->gap = p; p += n - 1;
    self->kappa = p; p += n - 1;
    self->eps = p; p += n - 1;
    self->c0 = p; p += n;
    self->c1 = p; p += n;
    self->c2 = p; p += n;
    self->inv_mass = p; p += n;
    self->mg = p; p += n;
    self->cm = p; p += n;
    self->mass = p; p += n;
    self->track_pos = p; p += points;
    self->seg = p; p += 6 * (points - 1);
    self->fixed = p; p += (size_t)n * (points + 1);
    self->base_mu = p; p += n;
    self->ev_start = p; p += nev;
    self->ev_duration = p; p += nev;
    self->ev_mu = p; p += nev;
    self->x = p; p += n;
    self->v = p; p += n;
    self->dl_last = p; p += n;
    int *ip = (int *)p;
    self->ev_car = ip; ip += nev;
    unsigned char *bp = (unsigned char *)ip;
    self->is_fixed = bp; bp += (size_t)n * (points + 1);
    self->has_mu = bp; bp += n;
    self->limited = bp;
    self->n = n;
    self->points = points;
    self->events = nev;
    self->dt = dt;
    self->v_limit = v_limit;
    self->max_deformation = max_deformation;

    PyObject *parts[4];
    if (!PyArg_ParseTuple(couplers, "OOO", &parts[0], &parts[1], &parts[2])
        || read_doubles(parts[0], n - 1, self->gap, "gaps") < 0
        || read_doubles(parts[1], n - 1, self->kappa, "stiffness") < 0
        || read_doubles(parts[2], n - 1, self->eps, "hardening") < 0) {
        return -1;
    }
    if (!PyArg_ParseTuple(carriages, "OOOO", &parts[0], &parts[1], &parts[2], &parts[3])
        || read_doubles(parts[0], n, self->c0, "davis c0") < 0
        || read_doubles(parts[1], n, self->c1, "davis c1") < 0
        || read_doubles(parts[2], n, self->c2, "davis c2") < 0
        || read_doubles(parts[3], n, self->inv_mass, "1/m") < 0) {
        return -1;
    }
    if (read_doubles(masses, n, self->mass, "masses") < 0
        || !PyArg_ParseTuple(mass_terms, "OO", &parts[0], &parts[1])
        || read_doubles(parts[0], n, self->mg, "m g") < 0
        || read_doubles(parts[1], n, self->cm, "0.004 m") < 0
        || read_doubles(track_pos, points, self->track_pos, "track positions") < 0
        || read_doubles(segments, 6 * (points - 1), self->seg, "track segments") < 0
        || read_doubles(base_mu, n, self->base_mu, "base adhesion") < 0
        || read_doubles(x0, n, self->x, "x0") < 0 || read_doubles(v0, n, self->v, "v0") < 0) {
        return -1;
    }
    for (int i = 0; i < n; i++) {
        self->has_mu[i] = !isnan(self->base_mu[i]);
        PyObject *row = PySequence_GetItem(regions, i);
        if (row == NULL) {
            return -1;
        }
        PyObject *fast = PySequence_Fast(row, "regions");
        Py_DECREF(row);
        if (fast == NULL) {
            return -1;
        }
        if (PySequence_Fast_GET_SIZE(fast) != points + 1) {
            Py_DECREF(fast);
            PyErr_SetString(PyExc_ValueError, "regions: points + 1 terms per carriage");
            return -1;
        }
        for (int q = 0; q <= points; q++) {
            PyObject *item = PySequence_Fast_GET_ITEM(fast, q);
            int at = i * (points + 1) + q;
            self->is_fixed[at] = item != Py_None;
            if (item != Py_None) {
                self->fixed[at] = PyFloat_AsDouble(item);
                if (self->fixed[at] == -1.0 && PyErr_Occurred()) {
                    Py_DECREF(fast);
                    return -1;
                }
            }
        }
        Py_DECREF(fast);
    }
    double *ev = PyMem_Malloc(sizeof(double) * 4 * (size_t)(nev + 1));
    if (ev == NULL) {
        PyErr_NoMemory();
        return -1;
    }
    if (read_doubles(events, 4 * nev, ev, "events") < 0) {
        PyMem_Free(ev);
        return -1;
    }
    for (int e = 0; e < nev; e++) {
        self->ev_car[e] = (int)ev[4 * e];
        self->ev_start[e] = ev[4 * e + 1];
        self->ev_duration[e] = ev[4 * e + 2];
        self->ev_mu[e] = ev[4 * e + 3];
    }
    PyMem_Free(ev);
    if (count_of(laws, "laws") != n) {
        PyErr_SetString(PyExc_ValueError, "laws: one per carriage");
        return -1;
    }
    for (int i = 0; i < n; i++) {
        PyObject *spec = PySequence_GetItem(laws, i);
        if (spec == NULL) {
            return -1;
        }
        rb_law_setup setup;
        memset(&setup, 0, sizeof setup);
        rb_gains *g = &setup.gains;
        int consensus, potential, tracking, compensation;
        int ok = PyArg_ParseTuple(spec, "iddddd(ddddddddddddd)(pppp)", &setup.index,
                                  &setup.mass, &setup.curve_v0, &setup.curve_decel,
                                  &setup.gap_ahead, &setup.gap_behind, &g->alpha1,
                                  &g->alpha2, &g->delta, &g->k, &g->kd, &g->pinning,
                                  &g->theta1, &g->theta2, &g->length_unit, &g->gamma1,
                                  &g->gamma2, &g->barrier_margin, &g->layer_periods,
                                  &consensus, &potential, &tracking, &compensation);
        Py_DECREF(spec);
        if (!ok) {
            return -1;
        }
        setup.n = n;
        setup.dt = dt;
        setup.terms.consensus = consensus;
        setup.terms.potential = potential;
        setup.terms.tracking = tracking;
        setup.terms.compensation = compensation;
        char error[200];
        if (rb_law_init(&self->laws[i], &setup, error, sizeof error) != 0) {
            PyErr_Format(PyExc_ValueError, "carriage %d: %s", i + 1, error);
            return -1;
        }
    }
    return 0;
}

typedef struct {
    Py_buffer view;
    bool held;
} Array;

static int get_array(PyObject *obj, Py_ssize_t rows, Py_ssize_t cols, Array *out,
                     const char *name)
{
    if (PyObject_GetBuffer(obj, &out->view, PyBUF_WRITABLE | PyBUF_C_CONTIGUOUS | PyBUF_FORMAT)
        < 0) {
        return -1;
    }
    out->held = true;
    Py_ssize_t want = rows * (cols > 0 ? cols : 1);
    if (strcmp(out->view.format, "d") != 0 || out->view.len != want * (Py_ssize_t)sizeof(double)) {
        PyErr_Format(PyExc_ValueError, "trace array %s: not %zd float64 values", name, want);
        return -1;
    }
    return 0;
}

/* run(k0, k1, arrays, d1, d2, d4): steps k0 <= k < k1 into the trace rows k;
 * arrays: (t, v_ref, v, x, phi, applied, limited, dl, coupler, u, phi_hat, u1, u2, u3)
 * with `steps` rows; d1, d2, d4: steps x n disturbances at t, t + dt/2, t + dt, or None.
 * Returns -1 when every step was in range, else the step that ran away (its row
 * written; `state()` then gives the new v, x and that period's couplers). */
static PyObject *Reference_run(Reference *self, PyObject *args)
{
    Py_ssize_t k0, k1;
    PyObject *arrays, *dist[3];
    if (!PyArg_ParseTuple(args, "nnOOOO", &k0, &k1, &arrays, &dist[0], &dist[1], &dist[2])) {
        return NULL;
    }
    if (self->block == NULL) {
        PyErr_SetString(PyExc_RuntimeError, "Reference.run before its __init__ succeeded");
        return NULL;
    }
    enum { A_T, A_VREF, A_V, A_X, A_PHI, A_APPLIED, A_LIMITED, A_DL, A_COUPLER, A_U, A_PHIHAT,
           A_U1, A_U2, A_U3, A_COUNT };
    static const char *names[A_COUNT] = {"t", "v_ref", "v", "x", "phi", "applied", "limited",
                                       "dl", "coupler", "u", "phi_hat", "u1", "u2", "u3"};
    int n = self->n;
    Array a[A_COUNT + 3];
    memset(a, 0, sizeof a);
    PyObject *result = NULL;
    if (!PyTuple_Check(arrays) || PyTuple_GET_SIZE(arrays) != A_COUNT) {
        PyErr_SetString(PyExc_ValueError, "run: 14 trace arrays");
        return NULL;
    }
    Py_ssize_t steps = 0;
    {
        PyObject *t_arr = PyTuple_GET_ITEM(arrays, A_T);
        Py_ssize_t len = PyObject_Length(t_arr);
        if (len < 0) {
            return NULL;
        }
        steps = len;
    }
    if (k0 < 0 || k1 > steps || k0 > k1) {
        PyErr_Format(PyExc_ValueError, "run: steps %zd..%zd outside the trace's %zd", k0, k1,
                     steps);
        return NULL;
    }
    for (int q = 0; q < A_COUNT; q++) {
        Py_ssize_t cols = (q == A_T || q == A_VREF) ? 0 : (q == A_DL || q == A_COUPLER) ? n - 1 : n;
        if (get_array(PyTuple_GET_ITEM(arrays, q), steps, cols, &a[q], names[q]) < 0) {
            goto done;
        }
    }
    bool disturbed = dist[0] != Py_None;
    if (disturbed) {
        static const char *dnames[3] = {"d1", "d2", "d4"};
        for (int q = 0; q < 3; q++) {
            if (get_array(dist[q], steps, n, &a[A_COUNT + q], dnames[q]) < 0) {
                goto done;
            }
        }
    }
    double *col[A_COUNT];
    for (int q = 0; q < A_COUNT; q++) {
        col[q] = (double *)a[q].view.buf;
    }
    const double zeros[64] = {0.0};
    double dt = self->dt, h2 = 0.5 * dt, h6 = dt / 6.0;
    double vs[64], xs[64], applied[64];
    double a1[64], a2[64], a3[64], a4[64], Xn[64], Vv[64];
    double D[64], C[64], P[64], V2[64], V3[64], V4[64], X2[64], X3[64], X4[64];
    Py_ssize_t stopped = -1;
    for (Py_ssize_t k = k0; k < k1; k++) {
        double t = (double)k * dt;
        memcpy(xs, self->x, sizeof(double) * n);
        memcpy(vs, self->v, sizeof(double) * n);
        double *row_u = col[A_U] + k * n, *row_phihat = col[A_PHIHAT] + k * n;
        double *row_u1 = col[A_U1] + k * n, *row_u2 = col[A_U2] + k * n, *row_u3 = col[A_U3] + k * n;
        for (int i = 0; i < n; i++) {
            rb_law_output o = rb_law_step(&self->laws[i], t, xs[i], vs[i], vs, xs,
                                          self->limited[i]);
            row_u[i] = o.u;
            row_u1[i] = o.u1;
            row_u2[i] = o.u2;
            row_u3[i] = o.u3;
            row_phihat[i] = o.phi_hat;
        }
        /* TrainModel.apply_adhesion at t */
        double *row_applied = col[A_APPLIED] + k * n, *row_limited = col[A_LIMITED] + k * n;
        for (int i = 0; i < n; i++) {
            bool has = self->has_mu[i];
            double mu = self->base_mu[i];
            for (int e = 0; e < self->events; e++) {
                if (self->ev_car[e] == i && self->ev_start[e] <= t
                    && t < self->ev_start[e] + self->ev_duration[e]) {
                    mu = self->ev_mu[e];
                    has = true;
                }
            }
            double f = row_u[i]; /* the demand */
            bool limited = false;
            if (has) {
                double cap = mu * self->mass[i] * GRAVITY;
                double low = -cap;
                if (low > f) {
                    f = low;
                }
                if (cap < f) {
                    f = cap;
                }
                limited = f != row_u[i];
            }
            applied[i] = f;
            self->limited[i] = limited;
            row_applied[i] = f;
            row_limited[i] = limited ? 1.0 : 0.0;
        }
        const double *d1 = disturbed ? (double *)a[A_COUNT].view.buf + k * n : zeros;
        const double *d2 = disturbed ? (double *)a[A_COUNT + 1].view.buf + k * n : zeros;
        const double *d4 = disturbed ? (double *)a[A_COUNT + 2].view.buf + k * n : zeros;
        /* plant.rk4 */
        stage(self, xs, vs, applied, d1, a1, C, D, P);
        for (int i = 0; i < n; i++) {
            X2[i] = xs[i] + h2 * vs[i];
            V2[i] = vs[i] + h2 * a1[i];
        }
        stage(self, X2, V2, applied, d2, a2, NULL, NULL, NULL);
        for (int i = 0; i < n; i++) {
            X3[i] = xs[i] + h2 * V2[i];
            V3[i] = vs[i] + h2 * a2[i];
        }
        stage(self, X3, V3, applied, d2, a3, NULL, NULL, NULL);
        for (int i = 0; i < n; i++) {
            X4[i] = xs[i] + dt * V3[i];
            V4[i] = vs[i] + dt * a3[i];
        }
        stage(self, X4, V4, applied, d4, a4, NULL, NULL, NULL);
        for (int i = 0; i < n; i++) {
            Xn[i] = xs[i] + h6 * (vs[i] + 2.0 * V2[i] + 2.0 * V3[i] + V4[i]);
            Vv[i] = vs[i] + h6 * (a1[i] + 2.0 * a2[i] + 2.0 * a3[i] + a4[i]);
        }
        col[A_T][k] = t;
        col[A_VREF][k] = rb_curve_velocity(self->laws[0].setup.curve_v0,
                                         self->laws[0].setup.curve_decel, t);
        memcpy(col[A_V] + k * n, vs, sizeof(double) * n);
        memcpy(col[A_X] + k * n, xs, sizeof(double) * n);
        memcpy(col[A_PHI] + k * n, P, sizeof(double) * n);
        memcpy(col[A_DL] + k * (n - 1), D, sizeof(double) * (n - 1));
        memcpy(col[A_COUPLER] + k * (n - 1), C, sizeof(double) * (n - 1));
        memcpy(self->x, Xn, sizeof(double) * n);
        memcpy(self->v, Vv, sizeof(double) * n);
        memcpy(self->dl_last, D, sizeof(double) * (n - 1));
        /* RunawayCheck.check: Python's min/max (the first of equals; NaN never replaces),
         * sums from 0.0 in order */
        double vmin = Vv[0], vmax = Vv[0], vsum = 0.0, xsum = 0.0;
        for (int i = 0; i < n; i++) {
            if (Vv[i] < vmin) {
                vmin = Vv[i];
            }
            if (Vv[i] > vmax) {
                vmax = Vv[i];
            }
            vsum += Vv[i];
            xsum += Xn[i];
        }
        double dmin = D[0], dmax = D[0];
        for (int j = 1; j < n - 1; j++) {
            if (D[j] < dmin) {
                dmin = D[j];
            }
            if (D[j] > dmax) {
                dmax = D[j];
            }
        }
        double lim = self->v_limit, rd = self->max_deformation;
        if (!(-lim < vmin && vmax < lim && isfinite(vsum) && isfinite(xsum) && dmin > -rd
              && dmax < rd)) {
            stopped = k;
            break;
        }
    }
    result = PyLong_FromSsize_t(stopped);
done:
    for (int q = 0; q < A_COUNT + 3; q++) {
        if (a[q].held) {
            PyBuffer_Release(&a[q].view);
        }
    }
    return result;
}

static PyObject *list_of(const double *values, int count)
{
    PyObject *list = PyList_New(count);
    if (list == NULL) {
        return NULL;
    }
    for (int i = 0; i < count; i++) {
        PyObject *f = PyFloat_FromDouble(values[i]);
        if (f == NULL) {
            Py_DECREF(list);
            return NULL;
        }
        PyList_SET_ITEM(list, i, f);
    }
    return list;
}

/* state() -> (v, x, couplers of the last period): what RunawayError names */
static PyObject *Reference_state(Reference *self, PyObject *Py_UNUSED(ignored))
{
    if (self->block == NULL) {
        PyErr_SetString(PyExc_RuntimeError, "Reference.state before its __init__ succeeded");
        return NULL;
    }
    return Py_BuildValue("(NNN)", list_of(self->v, self->n), list_of(self->x, self->n),
                         list_of(self->dl_last, self->n - 1));
}

static PyMethodDef Reference_methods[] = {
    {"run", (PyCFunction)Reference_run, METH_VARARGS, "run(k0, k1, arrays, d1, d2, d4)"},
    {"state", (PyCFunction)Reference_state, METH_NOARGS, "state() -> (v, x, dl)"},
    {NULL, NULL, 0, NULL},
};

static PyTypeObject ReferenceType = {
    PyVarObject_HEAD_INIT(NULL, 0)
    .tp_name = "hil.harness._fastref.Reference",
    .tp_basicsize = sizeof(Reference),
    .tp_flags = Py_TPFLAGS_DEFAULT,
    .tp_doc = "The reference loop of an ideal train under the paper's law (see the module).",
    .tp_new = PyType_GenericNew,
    .tp_init = (initproc)Reference_init,
    .tp_dealloc = (destructor)Reference_dealloc,
    .tp_methods = Reference_methods,
};

static struct PyModuleDef module = {
    PyModuleDef_HEAD_INIT, "_fastref",
    "The reference run's loop in C (hil.harness.reference's fast path).", -1, NULL,
    NULL, NULL, NULL, NULL,
};

PyMODINIT_FUNC PyInit__fastref(void)
{
    if (PyType_Ready(&ReferenceType) < 0) {
        return NULL;
    }
    PyObject *m = PyModule_Create(&module);
    if (m == NULL) {
        return NULL;
    }
    Py_INCREF(&ReferenceType);
    if (PyModule_AddObject(m, "Reference", (PyObject *)&ReferenceType) < 0) {
        Py_DECREF(&ReferenceType);
        Py_DECREF(m);
        return NULL;
    }
    return m;
}
