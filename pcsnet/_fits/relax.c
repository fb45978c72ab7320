/* The two steps of one iteration of pcsnet.relax's loop for one block of rows [lo, hi), in
 * float32: the same operations in the same order as the NumPy version there, so the same
 * results to the bit (the module is compiled without contraction into fused multiply-adds).
 * Positions and the per-point surfaces are coordinate rows (3, m); the neighbour table is
 * (k, m); the block's distances and weights are (k, hi - lo).
 *
 * relax_near: each row's offsets to its k neighbours, their lengths d, d / s (the wanted
 * relative spacing, when given) into rel, and the smallest of them per row.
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

/* NumPy's minimum and maximum: NaN wins */
static inline float np_max(float a, float b) { return (a >= b || a != a) ? a : b; }

/* relax_near(lo, hi, m, k, p, idx, s, rel, mins): s may be None */
PyObject *relax_near(PyObject *self, PyObject *args) {
    (void)self;
    Py_ssize_t lo, hi, m, k;
    PyObject *o_p, *o_idx, *o_s, *o_rel, *o_min;
    if (!PyArg_ParseTuple(args, "nnnnOOOOO", &lo, &hi, &m, &k, &o_p, &o_idx, &o_s, &o_rel,
                          &o_min))
        return NULL;
    if (lo < 0 || hi < lo || hi > m || k < 1) {
        PyErr_SetString(PyExc_ValueError, "relax_near: need 0 <= lo <= hi <= m and k >= 1");
        return NULL;
    }
    Py_ssize_t r = hi - lo;
    int scaled = o_s != Py_None;
    PyObject *objs[5] = {o_p, o_idx, o_rel, o_min, scaled ? o_s : o_p};
    const Py_ssize_t want[5] = {3 * m * 4, k * m * 8, k * r * 4, r * 4, scaled ? m * 4 : 3 * m * 4};
    const int writable[5] = {0, 0, 1, 1, 0};
    Py_buffer v[5];
    if (get_views(objs, v, want, writable, 5, "relax_near") < 0) return NULL;
    int bad = 0;
    Py_BEGIN_ALLOW_THREADS
    const float *p = (const float *)v[0].buf, *s = (const float *)v[4].buf;
    const int64_t *idx = (const int64_t *)v[1].buf;
    float *rel = (float *)v[2].buf, *mins = (float *)v[3].buf;
    const float *x = p, *y = p + m, *z = p + 2 * m;
    for (Py_ssize_t i = lo; i < hi && !bad; ++i) {
        float mn = 0.0f;
        for (Py_ssize_t j = 0; j < k; ++j) {
            int64_t q = idx[j * m + i];
            if (q < 0 || q >= m) {
                bad = 1;
                break;
            }
            float o0 = x[i] - x[q], o1 = y[i] - y[q], o2 = z[i] - z[q];
            float d = sqrtf(o0 * o0 + o1 * o1 + o2 * o2);
            float e = scaled ? d / s[i] : d;
            rel[j * r + (i - lo)] = e;
            if (j == 0 || (mn == mn && !(e >= mn))) mn = e;
        }
        mins[i - lo] = mn;
    }
    Py_END_ALLOW_THREADS
    for (int i = 0; i < 5; ++i) PyBuffer_Release(&v[i]);
    if (bad) {
        PyErr_SetString(PyExc_ValueError, "relax_near: a neighbour index outside the points");
        return NULL;
    }
    Py_RETURN_NONE;
}

/* relax_move(lo, hi, m, k, step_h, p, idx, w, s, centroid, t0, t1, normal, coef, start,
 * limit, outward, free, out): step_h = float32(step·h); outward and free may be None (no
 * rim hold); out receives the block's new positions. */
PyObject *relax_move(PyObject *self, PyObject *args) {
    (void)self;
    Py_ssize_t lo, hi, m, k;
    float sh;
    PyObject *o[15];
    if (!PyArg_ParseTuple(args, "nnnnfOOOOOOOOOOOOOO", &lo, &hi, &m, &k, &sh, &o[0], &o[1],
                          &o[2], &o[3], &o[4], &o[5], &o[6], &o[7], &o[8], &o[9], &o[10],
                          &o[11], &o[12], &o[13]))
        return NULL;
    if (lo < 0 || hi < lo || hi > m || k < 1) {
        PyErr_SetString(PyExc_ValueError, "relax_move: need 0 <= lo <= hi <= m and k >= 1");
        return NULL;
    }
    Py_ssize_t r = hi - lo;
    int held = o[11] != Py_None && o[12] != Py_None;
    if (!held) o[11] = o[12] = NULL;
    /* p, idx, w, s, centroid, t0, t1, normal, coef, start, limit, [outward, free], out */
    PyObject *objs[14];
    Py_ssize_t want[14];
    int writable[14];
    const Py_ssize_t sizes[14] = {3 * m * 4, k * m * 8, k * r * 4, m * 4, 3 * m * 4, 3 * m * 4,
                                  3 * m * 4, 3 * m * 4, 6 * m * 4, 3 * m * 4, m * 4, 3 * m * 4,
                                  m * 4, 3 * m * 4};
    int n = 0;
    for (int i = 0; i < 14; ++i) {
        if (o[i] == NULL) continue;
        objs[n] = o[i];
        want[n] = sizes[i];
        writable[n] = i == 13;
        ++n;
    }
    Py_buffer v[14];
    if (get_views(objs, v, want, writable, n, "relax_move") < 0) return NULL;
    const float *p = (const float *)v[0].buf, *w = (const float *)v[2].buf;
    const int64_t *idx = (const int64_t *)v[1].buf;
    const float *s = (const float *)v[3].buf, *c = (const float *)v[4].buf;
    const float *a = (const float *)v[5].buf, *b = (const float *)v[6].buf;
    const float *nr = (const float *)v[7].buf, *f = (const float *)v[8].buf;
    const float *st = (const float *)v[9].buf, *limit = (const float *)v[10].buf;
    const float *g = held ? (const float *)v[11].buf : NULL;
    const float *fr = held ? (const float *)v[12].buf : NULL;
    float *out = (float *)v[n - 1].buf;
    int bad = 0;
    Py_BEGIN_ALLOW_THREADS
    for (Py_ssize_t i = lo; i < hi && !bad; ++i) {
        float wsum = 0.0f, push[3] = {0.0f, 0.0f, 0.0f};
        for (Py_ssize_t j = 0; j < k; ++j) {
            int64_t q = idx[j * m + i];
            if (q < 0 || q >= m) {
                bad = 1;
                break;
            }
            float off[3] = {p[i] - p[q], p[m + i] - p[m + q], p[2 * m + i] - p[2 * m + q]};
            float d = sqrtf(off[0] * off[0] + off[1] * off[1] + off[2] * off[2]);
            float wj = w[j * r + (i - lo)];
            float wn = wj / np_max(d, 1e-12f);
            wsum = j == 0 ? wj : wsum + wj;
            for (int e = 0; e < 3; ++e) push[e] = j == 0 ? wn * off[e] : push[e] + wn * off[e];
        }
        if (bad) break;
        wsum = np_max(wsum, 1e-12f);
        for (int e = 0; e < 3; ++e) push[e] = push[e] / wsum;
        float nv[3] = {nr[i], nr[m + i], nr[2 * m + i]};
        float along = push[0] * nv[0] + push[1] * nv[1] + push[2] * nv[2];
        for (int e = 0; e < 3; ++e) push[e] = push[e] - along * nv[e];
        float moved[3], gain = sh * s[i];
        for (int e = 0; e < 3; ++e) moved[e] = (p[e * m + i] + gain * push[e]) - c[e * m + i];
        if (g != NULL) {
            float go[3] = {g[i], g[m + i], g[2 * m + i]}, t[3];
            for (int e = 0; e < 3; ++e) t[e] = ((moved[e] + c[e * m + i]) - st[e * m + i]) * go[e];
            float excess = (t[0] + t[1] + t[2]) - fr[i] * limit[i];
            excess = np_max(excess, 0.0f);
            for (int e = 0; e < 3; ++e) moved[e] = moved[e] - excess * go[e];
        }
        float av[3] = {a[i], a[m + i], a[2 * m + i]}, bv[3] = {b[i], b[m + i], b[2 * m + i]};
        float u = moved[0] * av[0] + moved[1] * av[1] + moved[2] * av[2];
        float vv = moved[0] * bv[0] + moved[1] * bv[1] + moved[2] * bv[2];
        const float *fi = f + i;
        float height = fi[0] * u * u + fi[m] * u * vv + fi[2 * m] * vv * vv + fi[3 * m] * u +
                       fi[4 * m] * vv;
        height = height + fi[5 * m];
        float qv[3], shift[3];
        for (int e = 0; e < 3; ++e) {
            qv[e] = c[e * m + i] + u * av[e] + vv * bv[e] + height * nv[e];
            shift[e] = qv[e] - st[e * m + i];
        }
        float norm = sqrtf(shift[0] * shift[0] + shift[1] * shift[1] + shift[2] * shift[2]);
        if (norm > limit[i]) {
            float cut = limit[i] / norm;
            for (int e = 0; e < 3; ++e) qv[e] = st[e * m + i] + shift[e] * cut;
        }
        for (int e = 0; e < 3; ++e) out[e * m + i] = qv[e];
    }
    Py_END_ALLOW_THREADS
    for (int i = 0; i < n; ++i) PyBuffer_Release(&v[i]);
    if (bad) {
        PyErr_SetString(PyExc_ValueError, "relax_move: a neighbour index outside the points");
        return NULL;
    }
    Py_RETURN_NONE;
}

/* relax_refresh(lo, hi, m, c, k, p, cand, idx, tied) -> ties: for each row of [lo, hi) the
 * k of its c candidates (cand: (m, c) int32) nearest its position in p, in candidate order:
 * those whose squared distance is at most the row's k-th smallest, written to idx (k, m).
 * A row where more than k candidates reach that distance (a tie) is left for the caller:
 * its index goes to tied and the count of such rows is returned. */
PyObject *relax_refresh(PyObject *self, PyObject *args) {
    (void)self;
    Py_ssize_t lo, hi, m, c, k;
    PyObject *o_p, *o_cand, *o_idx, *o_tied;
    if (!PyArg_ParseTuple(args, "nnnnnOOOO", &lo, &hi, &m, &c, &k, &o_p, &o_cand, &o_idx,
                          &o_tied))
        return NULL;
    if (lo < 0 || hi < lo || hi > m || k < 1 || c < k || c > 4096) {
        PyErr_SetString(PyExc_ValueError,
                        "relax_refresh: need 0 <= lo <= hi <= m and 1 <= k <= c <= 4096");
        return NULL;
    }
    PyObject *objs[4] = {o_p, o_cand, o_idx, o_tied};
    const Py_ssize_t want[4] = {3 * m * 4, m * c * 4, k * m * 8, (hi - lo) * 8};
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
        for (Py_ssize_t j = 0; j < c; ++j) {
            int32_t q = ci[j];
            if (q < 0 || q >= m) {
                bad = 1;
                break;
            }
            float d0 = p[i] - p[q], d1 = p[m + i] - p[m + q], d2 = p[2 * m + i] - p[2 * m + q];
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
        found = 0;
        for (Py_ssize_t j = 0; j < c; ++j)
            if (gap[j] <= kth) idx[found++ * m + i] = ci[j];
    }
    Py_END_ALLOW_THREADS
    for (int i = 0; i < 4; ++i) PyBuffer_Release(&v[i]);
    if (bad) {
        PyErr_SetString(PyExc_ValueError, "relax_refresh: a candidate outside the points");
        return NULL;
    }
    return PyLong_FromSsize_t(ties);
}
