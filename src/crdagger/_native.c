/* The 500 Hz arithmetic of the simulated loop, compiled: the admittance step, the servo's
 * lag and joint targets, and the F/T sensor readout (crdagger._native).
 *
 * Why: in Python these three cost ~55 µs of a ~80 µs closed control step whose physics
 * (mj_step) takes ~9 µs (benchmarks/bench_control.py). Each function here is a line-by-line
 * port of its Python reference (crdagger.control.admittance._step_python, the _*_python
 * functions of crdagger.sim.robot and crdagger.control.buffer): the same float
 * operations in the same order, on the same libm, built without FMA contraction
 * (-ffp-contract=off) and without builtins (no sin/cos -> sincos fusion), so both give the
 * same bits; tests/control/test_native.py checks that on every path. Edit both together.
 *
 * State lives in float64 arrays owned by Python (offsets in crdagger.control.admittance and
 * crdagger.sim.robot); every argument must be a C-contiguous float64 buffer of at least its
 * size, checked here (anything else raises TypeError, BufferError or ValueError).
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>

/* Admittance state offsets (crdagger.control.admittance.ST_*). */
enum {
    A_P = 0, A_R = 3, A_V = 12, A_PREF = 18, A_RREF = 21, A_HAVE = 30, A_JOG = 31,
    A_K = 32, A_D = 38, A_IM = 44, A_LO = 50, A_HI = 53, A_MSF = 56, A_MST = 57,
    A_MSP = 58, A_MAS = 59, A_MWF = 60, A_MWT = 61, A_MJM = 62, A_MJR = 63, A_DT = 64,
    A_EQ2 = 65, A_STEPS = 66, A_DIAG = 67, A_SIZE = 69
};
/* Servo state offsets (crdagger.sim.robot.SV_*). */
enum { S_S = 0, S_QT = 16, S_FF = 22, S_ACT = 28, S_A = 34, S_DT = 35, S_F = 36, S_SIZE = 52 };
/* Sensor parameter offsets (crdagger.sim.robot.SN_*). */
enum { N_FADR = 0, N_TADR = 1, N_SITE = 2, N_BODY = 3, N_MASS = 4, N_G = 5, N_W = 8,
       N_SIZE = 44 };

/* Python's max(a, b) and min(a, b) on floats: the first argument unless the second is
 * strictly greater (smaller). */
static inline double py_max(double a, double b) { return b > a ? b : a; }
static inline double py_min(double a, double b) { return b < a ? b : a; }

/* Python's float %: the result takes the sign of the divisor. */
static double py_mod(double vx, double wx) {
    double mod = fmod(vx, wx);
    if (mod != 0.0) {
        if ((wx < 0) != (mod < 0)) mod += wx;
    } else {
        mod = copysign(0.0, wx);
    }
    return mod;
}

/* R (3x3 row-major) -> rotation vector, as control.so3.log_so3 / admittance._log. */
static void log3(const double *R, double *out) {
    double vx = R[7] - R[5], vy = R[2] - R[6], vz = R[3] - R[1];
    double c = py_max(-1.0, py_min(1.0, 0.5 * (R[0] + R[4] + R[8] - 1.0)));
    double s = 0.5 * sqrt(vx * vx + vy * vy + vz * vz);
    double th = atan2(s, c), k;
    if (th < 1e-6) {
        k = 0.5 + th * th / 12.0;
    } else if (th < M_PI - 1e-4) {
        k = th / (2.0 * s);
    } else {
        /* Near pi the antisymmetric part vanishes: the axis from the symmetric part. */
        double B[9], ax[3], n;
        int i = 0;
        for (int j = 0; j < 9; j++) B[j] = (R[j] + (j % 4 == 0 ? 1.0 : 0.0)) / 2.0;
        if (B[4] > B[0]) i = 1;
        if (B[8] > B[4 * i]) i = 2;
        double d = sqrt(py_max(B[4 * i], 1e-12));
        for (int j = 0; j < 3; j++) ax[j] = B[3 * i + j] / d;
        if (ax[0] * vx + ax[1] * vy + ax[2] * vz < 0) {
            for (int j = 0; j < 3; j++) ax[j] = -ax[j];
        }
        n = sqrt(ax[0] * ax[0] + ax[1] * ax[1] + ax[2] * ax[2]);
        for (int j = 0; j < 3; j++) out[j] = th * ax[j] / n;
        return;
    }
    out[0] = k * vx;
    out[1] = k * vy;
    out[2] = k * vz;
}

/* Rotation vector -> R (3x3 row-major), as control.so3.exp_so3 / admittance._exp. */
static void exp3(double x, double y, double z, double *E) {
    double th2 = x * x + y * y + z * z, a, b;
    if (th2 < 1e-16) {
        a = 1.0 - th2 / 6.0;
        b = 0.5 - th2 / 24.0;
    } else {
        double th = sqrt(th2);
        a = sin(th) / th;
        b = (1.0 - cos(th)) / th2;
    }
    E[0] = 1.0 - b * (y * y + z * z);
    E[1] = -a * z + b * x * y;
    E[2] = a * y + b * x * z;
    E[3] = a * z + b * x * y;
    E[4] = 1.0 - b * (x * x + z * z);
    E[5] = -a * x + b * y * z;
    E[6] = -a * y + b * x * z;
    E[7] = a * x + b * y * z;
    E[8] = 1.0 - b * (x * x + y * y);
}

/* C = A B, C = A^T B, y = A x, y = A^T x on 3x3 row-major (strides sa, sb: row lengths). */
static void mm3(const double *A, int sa, const double *B, int sb, double *C) {
    for (int i = 0; i < 3; i++)
        for (int j = 0; j < 3; j++)
            C[3 * i + j] = A[sa * i] * B[j] + A[sa * i + 1] * B[sb + j] + A[sa * i + 2] * B[2 * sb + j];
}
static void mtm3(const double *A, int sa, const double *B, int sb, double *C) {
    for (int i = 0; i < 3; i++)
        for (int j = 0; j < 3; j++)
            C[3 * i + j] = A[i] * B[j] + A[sa + i] * B[sb + j] + A[2 * sa + i] * B[2 * sb + j];
}
static void mv3(const double *A, const double *x, double *y) {
    for (int i = 0; i < 3; i++) y[i] = A[3 * i] * x[0] + A[3 * i + 1] * x[1] + A[3 * i + 2] * x[2];
}
static void mtv3(const double *A, const double *x, double *y) {
    for (int i = 0; i < 3; i++) y[i] = A[i] * x[0] + A[3 + i] * x[1] + A[6 + i] * x[2];
}

/* Buffers: every argument must be a C-contiguous float64 buffer (numpy arrays are) of at
 * least the size given; anything else raises, so nothing is ever misread. */
/* T (4x4 row-major) = [R x; 0 0 0 1]. */
static void put_pose(double *T, const double *R, const double *x) {
    for (int r = 0; r < 3; r++) {
        T[4 * r] = R[3 * r];
        T[4 * r + 1] = R[3 * r + 1];
        T[4 * r + 2] = R[3 * r + 2];
        T[4 * r + 3] = x[r];
    }
    T[12] = T[13] = T[14] = 0.0;
    T[15] = 1.0;
}

static int check(Py_buffer *b, Py_ssize_t n, const char *name) {
    if (n < 0 || n > b->len / (Py_ssize_t)sizeof(double)) {
        PyErr_Format(PyExc_ValueError, "%s: need %zd float64 values, got %zd bytes", name, n,
                     b->len);
        return 0;
    }
    return 1;
}

static int get(PyObject *o, Py_buffer *b, int writable, const char *name) {
    if (PyObject_GetBuffer(o, b, PyBUF_C_CONTIGUOUS | PyBUF_FORMAT |
                                     (writable ? PyBUF_WRITABLE : 0)) < 0)
        return 0;
    const char *f = b->format ? b->format : "B";
    if (f[0] == '<' || f[0] == '=' || f[0] == '@') f++;
    if (b->itemsize != 8 || f[0] != 'd' || f[1] != 0) {
        PyErr_Format(PyExc_TypeError, "%s must be float64, got format '%s'", name, f);
        PyBuffer_Release(b);
        return 0;
    }
    return 1;
}

/* Acquire n buffers (flags[i] 'w' writable, 'r' read-only) or none, raising. */
static int get_all(PyObject *const *objs, Py_buffer *bufs, const char *flags, const char *const *names,
                   int n) {
    for (int i = 0; i < n; i++) {
        if (!get(objs[i], &bufs[i], flags[i] == 'w', names[i])) {
            for (int j = 0; j < i; j++) PyBuffer_Release(&bufs[j]);
            return 0;
        }
    }
    return 1;
}

/* A 4x4 transform argument must be shaped (4, 4), not merely 16 values long. */
static int check44(Py_buffer *b, const char *name) {
    if (b->ndim != 2 || b->shape[0] != 4 || b->shape[1] != 4) {
        PyErr_Format(PyExc_ValueError, "%s must be a (4, 4) transform", name);
        return 0;
    }
    return 1;
}

/* An index read from a float64 parameter array: a whole number in [0, 2^31). */
static int index_of(double v, Py_ssize_t *out, const char *name) {
    if (!(v >= 0.0 && v < 2147483648.0) || v != floor(v)) {
        PyErr_Format(PyExc_ValueError, "params: %s index must be a whole number >= 0", name);
        return 0;
    }
    *out = (Py_ssize_t)v;
    return 1;
}

static void release_all(Py_buffer *bufs, int n) {
    for (int i = 0; i < n; i++) PyBuffer_Release(&bufs[i]);
}

/* adm_step(state, T_ref (16), w_ext (6), w_ref (6), T_out (16)) -> code
 * 0 ok, -1 ok and re-orthonormalise R now (every 500 steps), 1 non-finite external wrench,
 * 2 external wrench out of range, 3 non-finite reference wrench, 4 non-finite reference pose,
 * 5 reference jumped. On a fault nothing is changed; DIAG holds the squared norms. */
static int adm_step_c(double *st, const double *T, const double *we, const double *wr,
                      double *out) {
    double w[6];
    double f2 = we[0] * we[0] + we[1] * we[1] + we[2] * we[2];
    double t2 = we[3] * we[3] + we[4] * we[4] + we[5] * we[5];
    if (!(isfinite(f2) && isfinite(t2))) return 1;
    if (f2 > pow(st[A_MWF], 2.0) || t2 > pow(st[A_MWT], 2.0)) {
        st[A_DIAG] = f2;
        st[A_DIAG + 1] = t2;
        return 2;
    }
    if (!isfinite(wr[0] * wr[0] + wr[1] * wr[1] + wr[2] * wr[2] + wr[3] * wr[3] + wr[4] * wr[4] +
                  wr[5] * wr[5]))
        return 3;
    for (int i = 0; i < 6; i++) w[i] = we[i] - wr[i];
    /* sum(r0) + sum(r1) + sum(r2), Python's left-to-right sum from 0 */
    double s0 = 0.0, s1 = 0.0, s2 = 0.0;
    for (int j = 0; j < 4; j++) s0 += T[j];
    for (int j = 0; j < 4; j++) s1 += T[4 + j];
    for (int j = 0; j < 4; j++) s2 += T[8 + j];
    if (!isfinite(s0 + s1 + s2)) return 4;
    double p_ref[3] = {T[3], T[7], T[11]};
    double R_ref[9] = {T[0], T[1], T[2], T[4], T[5], T[6], T[8], T[9], T[10]};

    double *R = st + A_R, *p = st + A_P, *v = st + A_V;
    const double *K = st + A_K, *D = st + A_D, *iM = st + A_IM;
    double dt = st[A_DT];
    double acc[6];
    for (int i = 0; i < 6; i++) acc[i] = w[i] * iM[i];
    if (st[A_JOG] == 0.0) {
        double e[3] = {p_ref[0] - p[0], p_ref[1] - p[1], p_ref[2] - p[2]};
        double sp[3], sf[3], er[3], st_[3], M[9];
        mtv3(R, e, sp);
        for (int i = 0; i < 3; i++) sf[i] = K[i] * sp[i];
        mtm3(R, 3, R_ref, 3, M);
        log3(M, er);
        for (int i = 0; i < 3; i++) st_[i] = K[3 + i] * er[i];
        double fs = sqrt(sf[0] * sf[0] + sf[1] * sf[1] + sf[2] * sf[2]);
        if (fs > st[A_MSF]) {
            double k = st[A_MSF] / fs;
            for (int i = 0; i < 3; i++) sf[i] = sf[i] * k;
        }
        double ts = sqrt(st_[0] * st_[0] + st_[1] * st_[1] + st_[2] * st_[2]);
        if (ts > st[A_MST]) {
            double k = st[A_MST] / ts;
            for (int i = 0; i < 3; i++) st_[i] = st_[i] * k;
        }
        double dv[6];
        for (int i = 0; i < 6; i++) dv[i] = -v[i];
        if (st[A_HAVE] != 0.0) {
            const double *pp = st + A_PREF, *Rp = st + A_RREF;
            double dp[3] = {p_ref[0] - pp[0], p_ref[1] - pp[1], p_ref[2] - pp[2]};
            double dth[3];
            mtm3(Rp, 3, R_ref, 3, M);
            log3(M, dth);
            double dp2 = dp[0] * dp[0] + dp[1] * dp[1] + dp[2] * dp[2];
            double dth2 = dth[0] * dth[0] + dth[1] * dth[1] + dth[2] * dth[2];
            if (dp2 > pow(st[A_MJM], 2.0) || dth2 > pow(st[A_MJR], 2.0)) {
                st[A_DIAG] = dp2;
                st[A_DIAG + 1] = dth2;
                return 5;
            }
            if (st[A_EQ2] != 0.0) {
                double vt[3], wt[3], tmp[3];
                mtv3(R, dp, vt);
                mv3(Rp, dth, tmp);
                mtv3(R, tmp, wt);
                double idt = 1.0 / dt;
                for (int i = 0; i < 3; i++) dv[i] += vt[i] * idt;
                for (int i = 0; i < 3; i++) dv[3 + i] += wt[i] * idt;
            }
        }
        for (int i = 0; i < 3; i++) st[A_PREF + i] = p_ref[i];
        for (int i = 0; i < 9; i++) st[A_RREF + i] = R_ref[i];
        st[A_HAVE] = 1.0;
        for (int i = 0; i < 3; i++) acc[i] += (sf[i] + D[i] * dv[i]) * iM[i];
        for (int i = 0; i < 3; i++) acc[3 + i] += (st_[i] + D[3 + i] * dv[3 + i]) * iM[3 + i];
    } else {
        for (int i = 0; i < 6; i++) acc[i] -= D[i] * v[i] * iM[i];
    }
    double nv[6];
    for (int i = 0; i < 6; i++) nv[i] = v[i] + acc[i] * dt;
    double sp2 = sqrt(nv[0] * nv[0] + nv[1] * nv[1] + nv[2] * nv[2]);
    if (sp2 > st[A_MSP]) {
        double k = st[A_MSP] / sp2;
        for (int i = 0; i < 3; i++) nv[i] = nv[i] * k;
    }
    double wn = sqrt(nv[3] * nv[3] + nv[4] * nv[4] + nv[5] * nv[5]);
    if (wn > st[A_MAS]) {
        double k = st[A_MAS] / wn;
        for (int i = 3; i < 6; i++) nv[i] = nv[i] * k;
    }
    double dpw[3], np_[3];
    mv3(R, nv, dpw);
    for (int i = 0; i < 3; i++) np_[i] = p[i] + dpw[i] * dt;
    const double *lo = st + A_LO, *hi = st + A_HI;
    if (np_[0] < lo[0] || np_[0] > hi[0] || np_[1] < lo[1] || np_[1] > hi[1] || np_[2] < lo[2] ||
        np_[2] > hi[2]) {
        for (int i = 0; i < 3; i++) np_[i] = py_min(py_max(np_[i], lo[i]), hi[i]);
        nv[0] = nv[1] = nv[2] = 0.0;
    }
    for (int i = 0; i < 3; i++) p[i] = np_[i];
    for (int i = 0; i < 6; i++) v[i] = nv[i];
    double E[9], Rn[9];
    exp3(nv[3] * dt, nv[4] * dt, nv[5] * dt, E);
    mm3(R, 3, E, 3, Rn);
    for (int i = 0; i < 9; i++) R[i] = Rn[i];
    st[A_STEPS] += 1.0;
    put_pose(out, R, p);
    return fmod(st[A_STEPS], 500.0) == 0.0 ? -1 : 0;
}

static PyObject *adm_step(PyObject *self, PyObject *args) {
    static const char *const names[] = {"state", "T_ref", "wrench_ext", "wrench_ref", "T_out"};
    PyObject *o[5];
    Py_buffer b[5];
    if (!PyArg_ParseTuple(args, "OOOOO", &o[0], &o[1], &o[2], &o[3], &o[4])) return NULL;
    if (!get_all(o, b, "wrrrw", names, 5)) return NULL;
    PyObject *res = NULL;
    if (check(&b[0], A_SIZE, names[0]) && check44(&b[1], names[1]) && check(&b[2], 6, names[2]) &&
        check(&b[3], 6, names[3]) && check44(&b[4], names[4]))
        res = PyLong_FromLong(adm_step_c(b[0].buf, b[1].buf, b[2].buf, b[3].buf, b[4].buf));
    release_all(b, 5);
    return res;
}

/* servo_step(state, target (16), ctrl (nu)): one period of the first-order lag towards the
 * released command, then the joint targets (closed form, unwrapped to the previous ones)
 * with velocity feed-forward written into ctrl. */
static void servo_c(double *st, const double *g, double *ctrl, Py_ssize_t nu) {
    double *S = st + S_S, *qt = st + S_QT;
    const double *ff = st + S_FF, *F = st + S_F;
    double a = st[S_A], dt = st[S_DT];
    for (int i = 0; i < 3; i++) S[4 * i + 3] = S[4 * i + 3] + a * (g[4 * i + 3] - S[4 * i + 3]);
    double M[9], w[3], E[9], Rn[9];
    mtm3(S, 4, g, 4, M);
    log3(M, w);
    exp3(a * w[0], a * w[1], a * w[2], E);
    mm3(S, 4, E, 3, Rn);
    for (int i = 0; i < 3; i++)
        for (int j = 0; j < 3; j++) S[4 * i + j] = Rn[3 * i + j];
    /* T = S @ F (4x4, sequential over k = 0..3, as numpy's portable dgemm) */
#define TT(i, j) (S[4 * (i)] * F[(j)] + S[4 * (i) + 1] * F[4 + (j)] + S[4 * (i) + 2] * F[8 + (j)] + S[4 * (i) + 3] * F[12 + (j)])
    double t02 = TT(0, 2), t22 = TT(2, 2), t12 = TT(1, 2), t10 = TT(1, 0), t11 = TT(1, 1);
    double q[6] = {TT(0, 3), TT(1, 3), TT(2, 3), 0, 0, 0};
#undef TT
    double ang[3] = {atan2(t02, t22), asin(py_min(1.0, py_max(-1.0, -t12))), atan2(t10, t11)};
    double two_pi = 2.0 * M_PI;
    for (int i = 0; i < 3; i++) {
        double pv = qt[3 + i];
        q[3 + i] = pv + py_mod(ang[i] - pv + M_PI, two_pi) - M_PI;
    }
    for (int i = 0; i < 6; i++) {
        Py_ssize_t act = (Py_ssize_t)st[S_ACT + i];
        if (act >= 0 && act < nu) ctrl[act] = q[i] + ff[i] * (q[i] - qt[i]) / dt;
    }
    for (int i = 0; i < 6; i++) qt[i] = q[i];
}

static PyObject *servo_step(PyObject *self, PyObject *args) {
    static const char *const names[] = {"state", "target", "ctrl"};
    PyObject *o[3];
    Py_buffer b[3];
    if (!PyArg_ParseTuple(args, "OOO", &o[0], &o[1], &o[2])) return NULL;
    if (!get_all(o, b, "wrw", names, 3)) return NULL;
    PyObject *res = NULL;
    if (check(&b[0], S_SIZE, names[0]) && check44(&b[1], names[1])) {
        servo_c(b[0].buf, b[1].buf, b[2].buf, b[2].len / (Py_ssize_t)sizeof(double));
        res = Py_NewRef(Py_None);
    }
    release_all(b, 3);
    return res;
}

/* sensor_wrench(params, sensordata, site_xmat, site_xpos, subtree_com, out (6)): the
 * external wrench on the subtree below a F/T site, gravity compensated, mapped by W. */
static PyObject *sensor_wrench(PyObject *self, PyObject *args) {
    static const char *const names[] = {"params", "sensordata", "site_xmat", "site_xpos",
                                        "subtree_com", "out"};
    PyObject *o[6];
    Py_buffer b[6];
    if (!PyArg_ParseTuple(args, "OOOOOO", &o[0], &o[1], &o[2], &o[3], &o[4], &o[5])) return NULL;
    if (!get_all(o, b, "rrrrrw", names, 6)) return NULL;
    Py_buffer *pb = &b[0], *sd = &b[1], *xm = &b[2], *xp = &b[3], *sc = &b[4], *ob = &b[5];
    PyObject *res = NULL;
    if (check(pb, N_SIZE, "params") && check(ob, 6, "out")) {
        const double *P = pb->buf;
        Py_ssize_t fa, ta, site, body;
        if (index_of(P[N_FADR], &fa, "force sensor") && index_of(P[N_TADR], &ta, "torque sensor") &&
            index_of(P[N_SITE], &site, "site") && index_of(P[N_BODY], &body, "body") &&
            check(sd, (fa > ta ? fa : ta) + 3, "sensordata") &&
            check(xm, 9 * (site + 1), "site_xmat") && check(xp, 3 * (site + 1), "site_xpos") &&
            check(sc, 3 * (body + 1), "subtree_com")) {
            const double *R = (const double *)xm->buf + 9 * site;
            const double *f = (const double *)sd->buf + fa, *t = (const double *)sd->buf + ta;
            const double *x = (const double *)xp->buf + 3 * site;
            const double *com = (const double *)sc->buf + 3 * body;
            const double *W = P + N_W;
            double mass = P[N_MASS], mg[3], d[3], c[3], w[6];
            double *out = ob->buf;
            mtv3(R, P + N_G, mg);
            for (int i = 0; i < 3; i++) mg[i] = mass * mg[i];
            for (int i = 0; i < 3; i++) d[i] = com[i] - x[i];
            mtv3(R, d, c);
            w[0] = -f[0] - mg[0];
            w[1] = -f[1] - mg[1];
            w[2] = -f[2] - mg[2];
            w[3] = -t[0] - (c[1] * mg[2] - c[2] * mg[1]);
            w[4] = -t[1] - (c[2] * mg[0] - c[0] * mg[2]);
            w[5] = -t[2] - (c[0] * mg[1] - c[1] * mg[0]);
            for (int i = 0; i < 6; i++) {
                double s = W[6 * i] * w[0];
                for (int j = 1; j < 6; j++) s = s + W[6 * i + j] * w[j];
                out[i] = s;
            }
            res = Py_NewRef(Py_None);
        }
    }
    release_all(b, 6);
    return res;
}

/* frame_pose(xmat (n x 9), xpos (n x 3), index, out (16)): the 4x4 pose of frame ``index``. */
static PyObject *frame_pose(PyObject *self, PyObject *args) {
    static const char *const names[] = {"xmat", "xpos", "out"};
    PyObject *o[3];
    Py_buffer b[3];
    Py_ssize_t i;
    if (!PyArg_ParseTuple(args, "OOnO", &o[0], &o[1], &i, &o[2])) return NULL;
    if (i < 0 || i >= 0x7fffffff) {
        PyErr_SetString(PyExc_ValueError, "index must be in [0, 2^31)");
        return NULL;
    }
    if (!get_all(o, b, "rrw", names, 3)) return NULL;
    PyObject *res = NULL;
    if (check(&b[0], 9 * (i + 1), names[0]) && check(&b[1], 3 * (i + 1), names[1]) &&
        check44(&b[2], names[2])) {
        put_pose(b[2].buf, (const double *)b[0].buf + 9 * i, (const double *)b[1].buf + 3 * i);
        res = Py_NewRef(Py_None);
    }
    release_all(b, 3);
    return res;
}

/* segment_pose(segment (18: R0, p0, p1, w), s, out (16)): the pose a fraction s along a
 * control.buffer.pose_segment: linear in position, R0 exp(s w) in rotation. */
static PyObject *segment_pose(PyObject *self, PyObject *args) {
    static const char *const names[] = {"segment", "out"};
    PyObject *o[2];
    Py_buffer b[2];
    double s;
    if (!PyArg_ParseTuple(args, "OdO", &o[0], &s, &o[1])) return NULL;
    if (!get_all(o, b, "rw", names, 2)) return NULL;
    PyObject *res = NULL;
    if (check(&b[0], 18, names[0]) && check44(&b[1], names[1])) {
        const double *g = b[0].buf, *R0 = g, *p0 = g + 9, *p1 = g + 12, *w = g + 15;
        double E[9], R[9], x[3], r = 1.0 - s;
        exp3(s * w[0], s * w[1], s * w[2], E);
        mm3(R0, 3, E, 3, R);
        for (int i = 0; i < 3; i++) x[i] = r * p0[i] + s * p1[i];
        put_pose(b[1].buf, R, x);
        res = Py_NewRef(Py_None);
    }
    release_all(b, 2);
    return res;
}

/* compose(A (16), B (16), out (16)): out = A B of 4x4 transforms, each entry summed over
 * k = 0..3 in order. */
static PyObject *compose(PyObject *self, PyObject *args) {
    static const char *const names[] = {"A", "B", "out"};
    PyObject *o[3];
    Py_buffer b[3];
    if (!PyArg_ParseTuple(args, "OOO", &o[0], &o[1], &o[2])) return NULL;
    if (!get_all(o, b, "rrw", names, 3)) return NULL;
    PyObject *res = NULL;
    if (check44(&b[0], names[0]) && check44(&b[1], names[1]) && check44(&b[2], names[2])) {
        const double *A = b[0].buf, *B = b[1].buf;
        double C[16], *out = b[2].buf;
        for (int i = 0; i < 4; i++)
            for (int j = 0; j < 4; j++)
                C[4 * i + j] = A[4 * i] * B[j] + A[4 * i + 1] * B[4 + j] + A[4 * i + 2] * B[8 + j] +
                               A[4 * i + 3] * B[12 + j];
        for (int i = 0; i < 16; i++) out[i] = C[i];
        res = Py_NewRef(Py_None);
    }
    release_all(b, 3);
    return res;
}

static PyMethodDef methods[] = {
    {"adm_step", adm_step, METH_VARARGS, "One admittance step (see admittance._step_python)."},
    {"servo_step", servo_step, METH_VARARGS, "One servo period (see robot._servo_python)."},
    {"sensor_wrench", sensor_wrench, METH_VARARGS, "F/T readout (see robot._wrench_python)."},
    {"frame_pose", frame_pose, METH_VARARGS, "A frame's 4x4 pose (see robot._pose_python)."},
    {"segment_pose", segment_pose, METH_VARARGS, "A pose along a segment (buffer.segment_pose_python)."},
    {"compose", compose, METH_VARARGS, "A @ B of 4x4 transforms (see buffer.compose_python)."},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_native", NULL, -1, methods};

PyMODINIT_FUNC PyInit__native(void) { return PyModule_Create(&module); }
