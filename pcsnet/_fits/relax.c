/* The steps of one iteration of pcsnet.relax's loop for one block of rows [lo, hi), in
 * float32: the same operations in the same order as the NumPy steps there, so the same
 * results to the bit (the module is compiled without contraction into fused multiply-adds).
 * One row per point: positions (m, 3), the neighbour table (m, k) int64, the block's
 * distances and weights (hi - lo, k), and a record of REC values per point: its surface
 * (centroid, two tangents, normal, six coefficients), its start, its wanted relative spacing
 * s, and the rim hold's share free and outward direction.
 *
 * relax_refresh: each row's k nearest of its candidates, in candidate order.
 * relax_near: the lengths d of each row's offsets to its k neighbours, d / s into rel (d
 * when s is None), and the smallest per row.
 * relax_move: with the weights w = exp(-(rel / h)²) (NumPy's exp), the push (a weighted mean
 * of the unit directions away from the neighbours, its normal part removed), the move of
 * step·h·s along it, the rim hold (outward travel from the start cut to its share of the
 * limit), the move put back on the point's height field, and the shift from the start cut
 * to the limit. */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <stdint.h>

#include "grid.h"

enum { C0 = 0, T0 = 3, T1 = 6, NRM = 9, COEF = 12, START = 18, SCALE = 21, FREE = 22, OUT = 23,
       REC = 26 };

/* NumPy's maximum: NaN wins */
static inline float np_max(float a, float b) { return (a >= b || a != a) ? a : b; }

/* 0 when 0 <= lo <= hi <= m and k >= 1, else -1 with a ValueError naming the step */
static int check_rows(Py_ssize_t lo, Py_ssize_t hi, Py_ssize_t m, Py_ssize_t k,
                      const char *name) {
    if (lo >= 0 && hi >= lo && hi <= m && k >= 1) return 0;
    PyErr_Format(PyExc_ValueError, "%s: need 0 <= lo <= hi <= m and k >= 1", name);
    return -1;
}

/* the n views released; None (a new reference), or NULL with a ValueError naming the step
 * when an index was bad */
static PyObject *release(Py_buffer *v, int n, int bad, const char *name) {
    for (int i = 0; i < n; ++i) PyBuffer_Release(&v[i]);
    if (!bad) {
        Py_INCREF(Py_None);
        return Py_None;
    }
    PyErr_Format(PyExc_ValueError, "%s: a neighbour index outside the points", name);
    return NULL;
}

/* the offset of row i (at pi) from its neighbour q and its length; -1 when q is not a row
 * of the m points */
static inline int away(const float *p, Py_ssize_t m, const float *pi, int64_t q, float off[3],
                       float *d) {
    if (q < 0 || q >= m) return -1;
    const float *pq = p + 3 * q;
    off[0] = pi[0] - pq[0], off[1] = pi[1] - pq[1], off[2] = pi[2] - pq[2];
    *d = sqrtf(off[0] * off[0] + off[1] * off[1] + off[2] * off[2]);
    return 0;
}

/* relax_near(lo, hi, m, k, p, idx, s, rel, mins): s may be None */
PyObject *relax_near(PyObject *self, PyObject *args) {
    (void)self;
    Py_ssize_t lo, hi, m, k;
    PyObject *o_p, *o_idx, *o_s, *o_rel, *o_min;
    if (!PyArg_ParseTuple(args, "nnnnOOOOO", &lo, &hi, &m, &k, &o_p, &o_idx, &o_s, &o_rel,
                          &o_min))
        return NULL;
    if (check_rows(lo, hi, m, k, "relax_near") < 0) return NULL;
    Py_ssize_t r = hi - lo;
    int scaled = o_s != Py_None;
    PyObject *objs[5] = {o_p, o_idx, o_rel, o_min, scaled ? o_s : o_min};
    const Py_ssize_t want[5] = {3 * m * 4, m * k * 8, r * k * 4, r * 4, scaled ? m * 4 : r * 4};
    const int writable[5] = {0, 0, 1, 1, 0};
    Py_buffer v[5];
    if (get_views(objs, v, want, writable, 5, "relax_near") < 0) return NULL;
    int bad = 0;
    Py_BEGIN_ALLOW_THREADS
    const float *p = (const float *)v[0].buf, *s = (const float *)v[4].buf;
    const int64_t *idx = (const int64_t *)v[1].buf;
    float *rel = (float *)v[2].buf, *mins = (float *)v[3].buf;
    for (Py_ssize_t i = lo; i < hi && !bad; ++i) {
        const float *pi = p + 3 * i;
        const int64_t *ix = idx + k * i;
        float *ri = rel + k * (i - lo), mn = 0.0f;
        for (Py_ssize_t j = 0; j < k; ++j) {
            float off[3], d;
            if (away(p, m, pi, ix[j], off, &d) < 0) {
                bad = 1;
                break;
            }
            float e = scaled ? d / s[i] : d;
            ri[j] = e;
            if (j == 0 || (mn == mn && !(e >= mn))) mn = e;
        }
        mins[i - lo] = mn;
    }
    Py_END_ALLOW_THREADS
    return release(v, 5, bad, "relax_near");
}

/* relax_move(lo, hi, m, k, step_h, held, p, idx, w, rec, limit, out): step_h =
 * float32(step·h); held: whether the rim hold applies; out receives the block's new
 * positions. */
PyObject *relax_move(PyObject *self, PyObject *args) {
    (void)self;
    Py_ssize_t lo, hi, m, k;
    float sh;
    int held;
    PyObject *o[6];
    if (!PyArg_ParseTuple(args, "nnnnfpOOOOOO", &lo, &hi, &m, &k, &sh, &held, &o[0], &o[1],
                          &o[2], &o[3], &o[4], &o[5]))
        return NULL;
    if (check_rows(lo, hi, m, k, "relax_move") < 0) return NULL;
    Py_ssize_t r = hi - lo;
    const Py_ssize_t want[6] = {3 * m * 4, m * k * 8, r * k * 4, m * REC * 4, m * 4, 3 * m * 4};
    const int writable[6] = {0, 0, 0, 0, 0, 1};
    Py_buffer v[6];
    if (get_views(o, v, want, writable, 6, "relax_move") < 0) return NULL;
    int bad = 0;
    Py_BEGIN_ALLOW_THREADS
    const float *p = (const float *)v[0].buf, *w = (const float *)v[2].buf;
    const int64_t *idx = (const int64_t *)v[1].buf;
    const float *rec = (const float *)v[3].buf, *limit = (const float *)v[4].buf;
    float *out = (float *)v[5].buf;
    for (Py_ssize_t i = lo; i < hi && !bad; ++i) {
        const float *pi = p + 3 * i, *wi = w + k * (i - lo), *ri = rec + REC * i;
        const int64_t *ix = idx + k * i;
        float wsum = 0.0f, push[3] = {0.0f, 0.0f, 0.0f};
        for (Py_ssize_t j = 0; j < k; ++j) {
            float off[3], d;
            if (away(p, m, pi, ix[j], off, &d) < 0) {
                bad = 1;
                break;
            }
            float wn = wi[j] / np_max(d, 1e-12f);
            wsum = j == 0 ? wi[j] : wsum + wi[j];
            for (int e = 0; e < 3; ++e) push[e] = j == 0 ? wn * off[e] : push[e] + wn * off[e];
        }
        if (bad) break;
        wsum = np_max(wsum, 1e-12f);
        for (int e = 0; e < 3; ++e) push[e] = push[e] / wsum;
        const float *c = ri + C0, *a = ri + T0, *b = ri + T1, *nv = ri + NRM, *f = ri + COEF;
        const float *st = ri + START;
        float along = push[0] * nv[0] + push[1] * nv[1] + push[2] * nv[2];
        for (int e = 0; e < 3; ++e) push[e] = push[e] - along * nv[e];
        float moved[3], gain = sh * ri[SCALE];
        for (int e = 0; e < 3; ++e) moved[e] = (pi[e] + gain * push[e]) - c[e];
        if (held) {
            const float *g = ri + OUT;
            float t[3];
            for (int e = 0; e < 3; ++e) t[e] = ((moved[e] + c[e]) - st[e]) * g[e];
            float excess = (t[0] + t[1] + t[2]) - ri[FREE] * limit[i];
            excess = np_max(excess, 0.0f);
            for (int e = 0; e < 3; ++e) moved[e] = moved[e] - excess * g[e];
        }
        float u = moved[0] * a[0] + moved[1] * a[1] + moved[2] * a[2];
        float vv = moved[0] * b[0] + moved[1] * b[1] + moved[2] * b[2];
        float height = f[0] * u * u + f[1] * u * vv + f[2] * vv * vv + f[3] * u + f[4] * vv;
        height = height + f[5];
        float qv[3], shift[3];
        for (int e = 0; e < 3; ++e) {
            qv[e] = c[e] + u * a[e] + vv * b[e] + height * nv[e];
            shift[e] = qv[e] - st[e];
        }
        float norm = sqrtf(shift[0] * shift[0] + shift[1] * shift[1] + shift[2] * shift[2]);
        if (norm > limit[i]) {
            float cut = limit[i] / norm;
            for (int e = 0; e < 3; ++e) qv[e] = st[e] + shift[e] * cut;
        }
        for (int e = 0; e < 3; ++e) out[3 * i + e] = qv[e];
    }
    Py_END_ALLOW_THREADS
    return release(v, 6, bad, "relax_move");
}

/* relax_refresh(lo, hi, m, c, k, p, cand, idx, tied) -> ties: for each row of [lo, hi) the
 * k of its c candidates (cand: (m, c) int32) nearest its position, in candidate order:
 * those whose squared distance is at most the row's k-th smallest, written to its row of
 * idx. A row where more than k candidates reach that distance (a tie) is left for the
 * caller: its index goes to tied and the count of such rows is returned. */
PyObject *relax_refresh(PyObject *self, PyObject *args) {
    (void)self;
    Py_ssize_t lo, hi, m, c, k;
    PyObject *o_p, *o_cand, *o_idx, *o_tied;
    if (!PyArg_ParseTuple(args, "nnnnnOOOO", &lo, &hi, &m, &c, &k, &o_p, &o_cand, &o_idx,
                          &o_tied))
        return NULL;
    if (check_rows(lo, hi, m, k, "relax_refresh") < 0) return NULL;
    if (c < k || c > 4096) {
        PyErr_SetString(PyExc_ValueError, "relax_refresh: need k <= c <= 4096 candidates");
        return NULL;
    }
    PyObject *objs[4] = {o_p, o_cand, o_idx, o_tied};
    const Py_ssize_t want[4] = {3 * m * 4, m * c * 4, m * k * 8, (hi - lo) * 8};
    const int writable[4] = {0, 0, 1, 1};
    Py_buffer v[4];
    if (get_views(objs, v, want, writable, 4, "relax_refresh") < 0) return NULL;
    Py_ssize_t ties = 0;
    int bad = 0;
    float gap[4096], sorted[4096];
    Py_BEGIN_ALLOW_THREADS
    const float *p = (const float *)v[0].buf;
    const int32_t *cand = (const int32_t *)v[1].buf;
    int64_t *idx = (int64_t *)v[2].buf, *tied = (int64_t *)v[3].buf;
    for (Py_ssize_t i = lo; i < hi && !bad; ++i) {
        const int32_t *ci = cand + c * i;
        const float *pi = p + 3 * i;
        for (Py_ssize_t j = 0; j < c; ++j) {
            int32_t q = ci[j];
            if (q < 0 || q >= m) {
                bad = 1;
                break;
            }
            const float *pq = p + 3 * (Py_ssize_t)q;
            float d0 = pi[0] - pq[0], d1 = pi[1] - pq[1], d2 = pi[2] - pq[2];
            gap[j] = d0 * d0 + d1 * d1 + d2 * d2;
        }
        if (bad) break;
        /* the k smallest, by insertion into a sorted prefix of length k */
        Py_ssize_t held = 0;
        for (Py_ssize_t j = 0; j < c; ++j) {
            float g = gap[j];
            if (held == k && !(g < sorted[k - 1])) continue;
            Py_ssize_t at = held < k ? held++ : k - 1;
            while (at > 0 && sorted[at - 1] > g) {
                sorted[at] = sorted[at - 1];
                --at;
            }
            sorted[at] = g;
        }
        float kth = sorted[k - 1];
        Py_ssize_t found = 0;
        for (Py_ssize_t j = 0; j < c; ++j) found += gap[j] <= kth;
        if (found != k) {
            tied[ties++] = i;
            continue;
        }
        int64_t *row = idx + k * i;
        found = 0;
        for (Py_ssize_t j = 0; j < c; ++j)
            if (gap[j] <= kth) row[found++] = ci[j];
    }
    Py_END_ALLOW_THREADS
    PyObject *none = release(v, 4, bad, "relax_refresh");
    if (none == NULL) return NULL;
    Py_DECREF(none);
    return PyLong_FromSsize_t(ties);
}
