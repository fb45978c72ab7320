/* Weighted quadratic height-field fits of point neighbourhoods: the arithmetic of
 * pcsnet.project._fit, one neighbourhood at a time in C, the GIL released; and the fit
 * averaging's heights (heights, below).
 *
 * For each neighbourhood of k points with weights w: the weighted centroid, the weighted
 * covariance's eigenvectors (cyclic Jacobi, ascending eigenvalues, as columns: the normal
 * first), the points' heights h and tangential coordinates u, v in that frame, and the
 * coefficients of h = a·u² + b·uv + c·v² + d·u + e·v + f by weighted least squares with the
 * same small ridge as the NumPy version. With a query point, also the spread: the standard
 * deviation of the fitted height there for independent noise of variance noise_j at each
 * neighbour (Σ_j (w_j x_j·y)² noise_j, y = G⁻¹ x_at). The 6 × 6 systems are solved by
 * Gaussian elimination with partial pivoting (as LAPACK's gesv does).
 *
 * Only the buffer protocol is used: the caller passes C-contiguous float64 arrays, the
 * outputs preallocated.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <string.h>

#include "grid.h"

static void jacobi3(double a[3][3], double evals[3], double vecs[3][3]) {
    /* eigen-decomposition of the symmetric a (destroyed); vecs[r][c]: column c is the
     * eigenvector of evals[c]; sorted ascending */
    double v[3][3] = {{1, 0, 0}, {0, 1, 0}, {0, 0, 1}};
    for (int sweep = 0; sweep < 50; ++sweep) {
        double off = fabs(a[0][1]) + fabs(a[0][2]) + fabs(a[1][2]);
        double diag = fabs(a[0][0]) + fabs(a[1][1]) + fabs(a[2][2]);
        if (off == 0.0 || off <= 1e-300 || (sweep > 0 && off <= 1e-17 * diag)) break;
        for (int p = 0; p < 2; ++p) {
            for (int q = p + 1; q < 3; ++q) {
                double apq = a[p][q];
                if (apq == 0.0) continue;
                double theta = (a[q][q] - a[p][p]) / (2.0 * apq);
                double t = (theta >= 0 ? 1.0 : -1.0) / (fabs(theta) + sqrt(theta * theta + 1.0));
                double c = 1.0 / sqrt(t * t + 1.0), s = t * c;
                for (int r = 0; r < 3; ++r) { /* a <- a J */
                    double arp = a[r][p], arq = a[r][q];
                    a[r][p] = c * arp - s * arq;
                    a[r][q] = s * arp + c * arq;
                }
                for (int r = 0; r < 3; ++r) { /* a <- Jᵀ a */
                    double apr = a[p][r], aqr = a[q][r];
                    a[p][r] = c * apr - s * aqr;
                    a[q][r] = s * apr + c * aqr;
                }
                a[p][q] = a[q][p] = 0.0;
                for (int r = 0; r < 3; ++r) {
                    double vrp = v[r][p], vrq = v[r][q];
                    v[r][p] = c * vrp - s * vrq;
                    v[r][q] = s * vrp + c * vrq;
                }
            }
        }
    }
    int order[3] = {0, 1, 2};
    double d[3] = {a[0][0], a[1][1], a[2][2]};
    for (int i = 0; i < 2; ++i)
        for (int j = i + 1; j < 3; ++j)
            if (d[order[j]] < d[order[i]]) {
                int t = order[i];
                order[i] = order[j];
                order[j] = t;
            }
    for (int c = 0; c < 3; ++c) {
        evals[c] = d[order[c]];
        for (int r = 0; r < 3; ++r) vecs[r][c] = v[r][order[c]];
    }
}

static int solve6(double g[6][6], double rhs[6][2], int nrhs) {
    /* g x = rhs in place (rhs <- x), partial pivoting; 0 on success, 1 when singular */
    for (int col = 0; col < 6; ++col) {
        int piv = col;
        for (int r = col + 1; r < 6; ++r)
            if (fabs(g[r][col]) > fabs(g[piv][col])) piv = r;
        if (g[piv][col] == 0.0) return 1;
        if (piv != col) {
            for (int c = 0; c < 6; ++c) {
                double t = g[col][c];
                g[col][c] = g[piv][c];
                g[piv][c] = t;
            }
            for (int c = 0; c < nrhs; ++c) {
                double t = rhs[col][c];
                rhs[col][c] = rhs[piv][c];
                rhs[piv][c] = t;
            }
        }
        for (int r = col + 1; r < 6; ++r) {
            double f = g[r][col] / g[col][col];
            if (f == 0.0) continue;
            for (int c = col; c < 6; ++c) g[r][c] -= f * g[col][c];
            for (int c = 0; c < nrhs; ++c) rhs[r][c] -= f * rhs[col][c];
        }
    }
    for (int col = 5; col >= 0; --col)
        for (int c = 0; c < nrhs; ++c) {
            double s = rhs[col][c];
            for (int j = col + 1; j < 6; ++j) s -= g[col][j] * rhs[j][c];
            rhs[col][c] = s / g[col][col];
        }
    return 0;
}

static int fit_one(const double *nb, const double *w, const double *at, const double *noise,
                   Py_ssize_t k, double *centroid, double *vecs_out, double *coef,
                   double *spread, double *scratch) {
    double wsum = 0.0;
    for (Py_ssize_t j = 0; j < k; ++j) wsum += w[j];
    double c[3] = {0, 0, 0};
    for (Py_ssize_t j = 0; j < k; ++j) {
        double wn = w[j] / wsum;
        for (int d = 0; d < 3; ++d) c[d] += wn * nb[3 * j + d];
    }
    double cov[3][3] = {{0}};
    for (Py_ssize_t j = 0; j < k; ++j) {
        double wn = w[j] / wsum;
        double p[3] = {nb[3 * j] - c[0], nb[3 * j + 1] - c[1], nb[3 * j + 2] - c[2]};
        for (int r = 0; r < 3; ++r)
            for (int s = r; s < 3; ++s) cov[r][s] += wn * p[r] * p[s];
    }
    cov[1][0] = cov[0][1];
    cov[2][0] = cov[0][2];
    cov[2][1] = cov[1][2];
    double evals[3], v[3][3];
    jacobi3(cov, evals, v);
    double g[6][6] = {{0}}, rhs[6][2] = {{0}};
    double *xs = scratch; /* (k, 6): the monomials, kept for the spread */
    for (Py_ssize_t j = 0; j < k; ++j) {
        double p[3] = {nb[3 * j] - c[0], nb[3 * j + 1] - c[1], nb[3 * j + 2] - c[2]};
        double h = p[0] * v[0][0] + p[1] * v[1][0] + p[2] * v[2][0];
        double u = p[0] * v[0][1] + p[1] * v[1][1] + p[2] * v[2][1];
        double vv = p[0] * v[0][2] + p[1] * v[1][2] + p[2] * v[2][2];
        double *x = xs + 6 * j;
        x[0] = u * u;
        x[1] = u * vv;
        x[2] = vv * vv;
        x[3] = u;
        x[4] = vv;
        x[5] = 1.0;
        for (int r = 0; r < 6; ++r) {
            double wx = w[j] * x[r];
            for (int s = r; s < 6; ++s) g[r][s] += wx * x[s];
            rhs[r][0] += wx * h;
        }
    }
    for (int r = 0; r < 6; ++r)
        for (int s = 0; s < r; ++s) g[r][s] = g[s][r];
    double scale2 = (g[3][3] + g[4][4]) / wsum;
    if (!(scale2 > 1e-30)) scale2 = 1e-30;
    for (int d = 0; d < 3; ++d) g[d][d] += 1e-6 * scale2 * scale2 * wsum;
    g[3][3] += 1e-9 * scale2 * wsum;
    g[4][4] += 1e-9 * scale2 * wsum;
    g[5][5] += 1e-12 * wsum;
    int nrhs = 1;
    if (at != NULL) {
        double q[3] = {at[0] - c[0], at[1] - c[1], at[2] - c[2]};
        double pu = q[0] * v[0][1] + q[1] * v[1][1] + q[2] * v[2][1];
        double pv = q[0] * v[0][2] + q[1] * v[1][2] + q[2] * v[2][2];
        double xa[6] = {pu * pu, pu * pv, pv * pv, pu, pv, 1.0};
        for (int r = 0; r < 6; ++r) rhs[r][1] = xa[r];
        nrhs = 2;
    }
    if (solve6(g, rhs, nrhs)) return 1;
    for (int d = 0; d < 3; ++d) centroid[d] = c[d];
    for (int r = 0; r < 3; ++r)
        for (int s = 0; s < 3; ++s) vecs_out[3 * r + s] = v[r][s];
    for (int r = 0; r < 6; ++r) coef[r] = rhs[r][0];
    if (at != NULL) {
        double var = 0.0;
        for (Py_ssize_t j = 0; j < k; ++j) {
            const double *x = xs + 6 * j;
            double lever = 0.0;
            for (int r = 0; r < 6; ++r) lever += x[r] * rhs[r][1];
            lever *= w[j];
            var += lever * lever * (noise != NULL ? noise[j] : 1.0);
        }
        *spread = sqrt(var);
    }
    return 0;
}

static int get(PyObject *obj, Py_buffer *view, int writable, Py_ssize_t want, const char *name) {
    int flags = PyBUF_C_CONTIGUOUS | (writable ? PyBUF_WRITABLE : 0);
    if (PyObject_GetBuffer(obj, view, flags) < 0) return -1;
    if (view->len != want * (Py_ssize_t)sizeof(double)) {
        PyErr_Format(PyExc_ValueError, "%s: expected %zd float64 values, got %zd bytes", name,
                     want, view->len);
        PyBuffer_Release(view);
        return -1;
    }
    return 0;
}

/* One buffer argument: its object (Py_None allowed where optional), the view to fill, and
 * what get() checks. */
typedef struct {
    PyObject *obj;
    Py_buffer *view;
    int writable, optional;
    Py_ssize_t want;
    const char *name;
} arg_t;

static void release_all(arg_t *a, int n) {
    for (int i = 0; i < n; ++i)
        if (a[i].view->obj != NULL) PyBuffer_Release(a[i].view);
}

/* get() for each argument in turn (an optional Py_None leaves its view's buf NULL); on a
 * failure the views already taken are released and -1 returned. */
static int get_all(arg_t *a, int n) {
    for (int i = 0; i < n; ++i) {
        a[i].view->obj = NULL;
        a[i].view->buf = NULL;
    }
    for (int i = 0; i < n; ++i) {
        if (a[i].optional && a[i].obj == Py_None) continue;
        if (get(a[i].obj, a[i].view, a[i].writable, a[i].want, a[i].name) < 0) {
            release_all(a, i);
            return -1;
        }
    }
    return 0;
}

static PyObject *fit(PyObject *self, PyObject *args) {
    (void)self;
    Py_ssize_t b, k;
    PyObject *o_nb, *o_w, *o_at, *o_noise, *o_c, *o_v, *o_coef, *o_spread;
    if (!PyArg_ParseTuple(args, "nnOOOOOOOO", &b, &k, &o_nb, &o_w, &o_at, &o_noise, &o_c, &o_v,
                          &o_coef, &o_spread))
        return NULL;
    if (b < 0 || k < 1) {
        PyErr_SetString(PyExc_ValueError, "need b >= 0 and k >= 1");
        return NULL;
    }
    Py_buffer nb, w, at, noise, c, v, coef, spread;
    int have_at = o_at != Py_None, have_noise = o_noise != Py_None;
    arg_t a[] = {
        {o_nb, &nb, 0, 0, b * k * 3, "nb"},     {o_w, &w, 0, 0, b * k, "w"},
        {o_at, &at, 0, 1, b * 3, "at"},         {o_noise, &noise, 0, 1, b * k, "noise"},
        {o_c, &c, 1, 0, b * 3, "centroid"},     {o_v, &v, 1, 0, b * 9, "vecs"},
        {o_coef, &coef, 1, 0, b * 6, "coef"},   {o_spread, &spread, 1, 0, b, "spread"},
    };
    const int n_args = (int)(sizeof(a) / sizeof(a[0]));
    if (get_all(a, n_args) < 0) return NULL;
    double *scratch = (double *)PyMem_RawMalloc((size_t)k * 6 * sizeof(double));
    if (scratch == NULL) {
        release_all(a, n_args);
        return PyErr_NoMemory();
    }
    Py_ssize_t singular = 0;
    Py_BEGIN_ALLOW_THREADS
    const double *pnb = (const double *)nb.buf, *pw = (const double *)w.buf;
    for (Py_ssize_t i = 0; i < b; ++i) {
        singular += fit_one(pnb + 3 * k * i, pw + k * i,
                            have_at ? (const double *)at.buf + 3 * i : NULL,
                            have_noise ? (const double *)noise.buf + k * i : NULL, k,
                            (double *)c.buf + 3 * i, (double *)v.buf + 9 * i,
                            (double *)coef.buf + 6 * i, (double *)spread.buf + i, scratch);
    }
    Py_END_ALLOW_THREADS
    PyMem_RawFree(scratch);
    release_all(a, n_args);
    return PyLong_FromSsize_t(singular);
}

/* The fits of pcsnet.project.fit_at straight from the neighbour search: for row i, the
 * first k of its neighbours idx[i] (rows of surf, stride values a row) at distances
 * dist[i], Gaussian weights exp(-d² / h²) with h the k-th distance (h² at least 1e-24), times
 * counts[j] when counts are given (each neighbour then carries 1 / counts[j] of the noise
 * variance), times the band weight exp(-(o / b)²) about an anchor when anchors are given
 * (rows of centroid, normal and largest curvature κ: o the neighbour's offset from the
 * anchor's plane, b = band + κ/2 · its squared distance along the plane, at least 1e-12),
 * then fit_one. The neighbourhoods are read from surf as they are fitted, never copied out
 * whole. */
static PyObject *fit_near(PyObject *self, PyObject *args) {
    (void)self;
    Py_ssize_t b, k, stride, n;
    double band;
    PyObject *o_surf, *o_idx, *o_dist, *o_counts, *o_anchor, *o_at, *o_c, *o_v, *o_coef,
        *o_spread;
    if (!PyArg_ParseTuple(args, "nnnnOOOOOdOOOOO", &b, &k, &stride, &n, &o_surf, &o_idx,
                          &o_dist, &o_counts, &o_anchor, &band, &o_at, &o_c, &o_v, &o_coef,
                          &o_spread))
        return NULL;
    if (b < 0 || k < 1 || stride < k || n < 1) {
        PyErr_SetString(PyExc_ValueError, "need b >= 0, 1 <= k <= stride and n >= 1");
        return NULL;
    }
    Py_buffer surf, idx, dist, counts, anchor, at, c, v, coef, spread;
    int have_counts = o_counts != Py_None, have_anchor = o_anchor != Py_None;
    int have_at = o_at != Py_None;
    arg_t a[] = {
        {o_surf, &surf, 0, 0, n * 3, "surf"},
        {o_idx, &idx, 0, 0, b * stride, "idx"}, /* int64: 8 bytes a value, as float64 */
        {o_dist, &dist, 0, 0, b * stride, "dist"},
        {o_counts, &counts, 0, 1, n, "counts"},
        {o_anchor, &anchor, 0, 1, b * 7, "anchor"},
        {o_at, &at, 0, 1, b * 3, "at"},
        {o_c, &c, 1, 0, b * 3, "centroid"},
        {o_v, &v, 1, 0, b * 9, "vecs"},
        {o_coef, &coef, 1, 0, b * 6, "coef"},
        {o_spread, &spread, 1, 0, b, "spread"},
    };
    const int n_args = (int)(sizeof(a) / sizeof(a[0]));
    if (get_all(a, n_args) < 0) return NULL;
    double *scratch = (double *)PyMem_RawMalloc((size_t)k * 11 * sizeof(double));
    if (scratch == NULL) {
        release_all(a, n_args);
        return PyErr_NoMemory();
    }
    Py_ssize_t singular = 0, bad = 0;
    Py_BEGIN_ALLOW_THREADS
    double *nb = scratch + 6 * k, *w = nb + 3 * k, *noise = w + k;
    const double *ps = (const double *)surf.buf, *pd = (const double *)dist.buf;
    const double *pc = (const double *)counts.buf, *pa = (const double *)anchor.buf;
    const long long *pi = (const long long *)idx.buf;
    for (Py_ssize_t i = 0; i < b && !bad; ++i) {
        const long long *ix = pi + stride * i;
        const double *dd = pd + stride * i;
        double h2 = dd[k - 1] * dd[k - 1];
        if (!(h2 > 1e-24)) h2 = 1e-24;
        const double *an = have_anchor ? pa + 7 * i : NULL;
        for (Py_ssize_t j = 0; j < k; ++j) {
            long long r = ix[j];
            if (r < 0 || r >= n) {
                bad = 1;
                break;
            }
            const double *p = ps + 3 * r;
            nb[3 * j] = p[0], nb[3 * j + 1] = p[1], nb[3 * j + 2] = p[2];
            double wj = exp(-(dd[j] * dd[j]) / h2);
            if (have_counts) {
                wj *= pc[r];
                noise[j] = 1.0 / pc[r];
            }
            if (an != NULL) {
                double r0 = p[0] - an[0], r1 = p[1] - an[1], r2 = p[2] - an[2];
                double off = r0 * an[3] + r1 * an[4] + r2 * an[5];
                double along2 = (r0 * r0 + r1 * r1 + r2 * r2) - off * off;
                if (!(along2 > 0.0)) along2 = 0.0;
                double bb = band + 0.5 * an[6] * along2;
                double t = off / (bb > 1e-12 ? bb : 1e-12);
                wj *= exp(-(t * t));
            }
            w[j] = wj;
        }
        if (bad) break;
        singular += fit_one(nb, w, have_at ? (const double *)at.buf + 3 * i : NULL,
                            have_counts ? noise : NULL, k, (double *)c.buf + 3 * i,
                            (double *)v.buf + 9 * i, (double *)coef.buf + 6 * i,
                            (double *)spread.buf + i, scratch);
    }
    Py_END_ALLOW_THREADS
    PyMem_RawFree(scratch);
    release_all(a, n_args);
    if (bad) {
        PyErr_SetString(PyExc_ValueError, "idx: a neighbour row outside surf");
        return NULL;
    }
    return PyLong_FromSsize_t(singular);
}

/* The fit averaging's heights (pcsnet.project.average_heights, one block of points): for
 * point i and each of its k neighbours j, the move fit j makes at the point along its own
 * normal n_j, (h_j(u, v) - w)·n_j (-w·n_j past the reach, none where |w| exceeds it too),
 * measured along axis_i, and |cos| between fit j's normal there and normal_i; the mean of
 * the heights that count (normal within cos_min, height within gate·noise·√(s_i² + s_j²)
 * where spreads are given, and always the point's own fit, row start + i). The table's rows
 * hold centroid, tangents, normal, six coefficients, reach and spread (20 values). */
static PyObject *heights(PyObject *self, PyObject *args) {
    (void)self;
    Py_ssize_t b, k, m, start;
    double noise, cos_min, gate;
    PyObject *o_table, *o_at, *o_axis, *o_normal, *o_spread, *o_near, *o_out;
    if (!PyArg_ParseTuple(args, "nnnOOOOOOndddO", &b, &k, &m, &o_table, &o_at, &o_axis,
                          &o_normal, &o_spread, &o_near, &start, &noise, &cos_min, &gate,
                          &o_out))
        return NULL;
    if (b < 0 || k < 1 || m < 0) {
        PyErr_SetString(PyExc_ValueError, "need b >= 0, k >= 1 and m >= 0");
        return NULL;
    }
    Py_buffer table, at, axis, normal, spread, near, out;
    int have_spread = o_spread != Py_None;
    arg_t a[] = {
        {o_table, &table, 0, 0, m * 20, "table"},  {o_at, &at, 0, 0, b * 3, "at"},
        {o_axis, &axis, 0, 0, b * 3, "axis"},      {o_normal, &normal, 0, 0, b * 3, "normal"},
        {o_spread, &spread, 0, 1, b, "spread"},
        {o_near, &near, 0, 0, b * k, "near"}, /* int64: 8 bytes a value, as float64 */
        {o_out, &out, 1, 0, b, "out"},
    };
    const int n_args = (int)(sizeof(a) / sizeof(a[0]));
    if (get_all(a, n_args) < 0) return NULL;
    Py_ssize_t bad = 0;
    Py_BEGIN_ALLOW_THREADS
    const double *tab = (const double *)table.buf;
    const long long *nb = (const long long *)near.buf;
    for (Py_ssize_t i = 0; i < b; ++i) {
        const double *p = (const double *)at.buf + 3 * i;
        const double *ax = (const double *)axis.buf + 3 * i;
        const double *nr = (const double *)normal.buf + 3 * i;
        double total = 0.0, count = 0.0;
        for (Py_ssize_t q = 0; q < k; ++q) {
            long long j = nb[k * i + q];
            if (j < 0 || j >= m) {
                bad = 1;
                continue;
            }
            const double *row = tab + 20 * j;
            const double *t1 = row + 3, *t2 = row + 6, *n = row + 9, *co = row + 12;
            double r0 = p[0] - row[0], r1 = p[1] - row[1], r2 = p[2] - row[2];
            double u = r0 * t1[0] + r1 * t1[1] + r2 * t1[2];
            double v = r0 * t2[0] + r1 * t2[1] + r2 * t2[2];
            double w = r0 * n[0] + r1 * n[1] + r2 * n[2];
            double a = co[0], bq = co[1], c = co[2], d = co[3], e = co[4], f = co[5];
            double reach = co[6], s_j = co[7];
            double move = a * u * u + bq * u * v + c * v * v + d * u + e * v + f - w;
            if (fabs(move) > reach) move = fabs(w) > reach ? 0.0 : -w;
            double hu = 2.0 * a * u + bq * v + d, hv = bq * u + 2.0 * c * v + e;
            double s0 = n[0] - hu * t1[0] - hv * t2[0];
            double s1 = n[1] - hu * t1[1] - hv * t2[1];
            double s2 = n[2] - hu * t1[2] - hv * t2[2];
            double cosine = fabs(s0 * nr[0] + s1 * nr[1] + s2 * nr[2]) /
                            sqrt(s0 * s0 + s1 * s1 + s2 * s2);
            double height = move * (n[0] * ax[0] + n[1] * ax[1] + n[2] * ax[2]);
            int counts = cosine > cos_min;
            if (have_spread) {
                double s_i = ((const double *)spread.buf)[i];
                counts = counts && fabs(height) <= gate * noise * sqrt(s_i * s_i + s_j * s_j);
            }
            if (j == start + i) counts = 1;
            if (counts) {
                total += height;
                count += 1.0;
            }
        }
        ((double *)out.buf)[i] = total / (count > 1.0 ? count : 1.0);
    }
    Py_END_ALLOW_THREADS
    release_all(a, n_args);
    if (bad) {
        PyErr_SetString(PyExc_ValueError, "near: a neighbour index outside the table");
        return NULL;
    }
    Py_RETURN_NONE;
}

static PyMethodDef methods[] = {
    {"fit", fit, METH_VARARGS,
     "fit(b, k, nb, w, at, noise, centroid, vecs, coef, spread) -> singular systems"},
    {"fit_near", fit_near, METH_VARARGS,
     "fit_near(b, k, stride, n, surf, idx, dist, counts, anchor, band, at, centroid, vecs, "
     "coef, spread) -> singular systems"},
    {"heights", heights, METH_VARARGS,
     "heights(b, k, m, table, at, axis, normal, spread, near, start, noise, cos_min, gate, "
     "out)"},
    {"grid_build", grid_build, METH_VARARGS,
     "grid_build(points, n, h, reach, most) -> (grid, cells): cells of edge h over points"},
    {"grid_query", grid_query, METH_VARARGS,
     "grid_query(grid, queries, m, k, dist, rows, resolved) -> unresolved queries"},
    {"elim_losers", elim_losers, METH_VARARGS,
     "elim_losers(p, c, a, b, w, a_later, top): top[loser of each pair] = 0"},
    {"elim_compact", elim_compact, METH_VARARGS,
     "elim_compact(p, c, a, b, wv, a_later, alive, w) -> pairs kept, w summed over them"},
    {"relax_near", relax_near, METH_VARARGS,
     "relax_near(lo, hi, m, k, p, idx, s, rel, mins): offsets' lengths of rows [lo, hi)"},
    {"relax_move", relax_move, METH_VARARGS,
     "relax_move(lo, hi, m, k, step_h, held, p, idx, w, rec, limit, out): the move of rows "
     "[lo, hi)"},
    {"relax_refresh", relax_refresh, METH_VARARGS,
     "relax_refresh(lo, hi, m, c, k, p, cand, idx, tied) -> ties: the k nearest candidates"},
    {"cell_ranks", cell_ranks, METH_VARARGS,
     "cell_ranks(points, n, ox, oy, oz, cell, d0, d1, d2, ranks) -> occupied cells"},
    {"orient", orient, METH_VARARGS,
     "orient(m, k, idx, normals, flip, part) -> parts: the normals' signs along the MST"},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_fits", NULL, -1, methods, NULL, NULL, NULL, NULL};

PyMODINIT_FUNC PyInit__fits(void) { return PyModule_Create(&module); }
