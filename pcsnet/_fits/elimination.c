/* The rounds of pcsnet.sampling.eliminate (weighted sample elimination), one pass over the
 * pairs each: which points lose to a living neighbour, and the pairs of two living points
 * kept with the weights summed afresh over them, in the order NumPy's bincount sums them
 * (the same weights to the bit). */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <stdint.h>
#include <stdlib.h>

#include "grid.h"

/* elim_losers(p, c, a, b, w, a_later, top): for each pair, the point that does not outrank
 * the other (weight, then a_later: a is the later of the two) is no local maximum:
 * top[loser] = 0. */
PyObject *elim_losers(PyObject *self, PyObject *args) {
    (void)self;
    Py_ssize_t p, c;
    PyObject *o[5];
    if (!PyArg_ParseTuple(args, "nnOOOOO", &p, &c, &o[0], &o[1], &o[2], &o[3], &o[4]))
        return NULL;
    Py_buffer v[5];
    const Py_ssize_t want[5] = {p * 8, p * 8, c * 8, p, c};
    const int writable[5] = {0, 0, 0, 0, 1};
    if (p < 0 || c < 0 || get_views(o, v, want, writable, 5, "elim_losers") < 0) return NULL;
    const int64_t *a = (const int64_t *)v[0].buf, *b = (const int64_t *)v[1].buf;
    const double *w = (const double *)v[2].buf;
    const uint8_t *later = (const uint8_t *)v[3].buf;
    uint8_t *top = (uint8_t *)v[4].buf;
    int bad = 0;
    Py_BEGIN_ALLOW_THREADS
    for (Py_ssize_t i = 0; i < p; ++i) {
        int64_t x = a[i], y = b[i];
        if (x < 0 || x >= c || y < 0 || y >= c) {
            bad = 1;
            break;
        }
        double wa = w[x], wb = w[y];
        int a_wins = wa > wb || (wa == wb && later[i]);
        top[a_wins ? y : x] = 0;
    }
    Py_END_ALLOW_THREADS
    for (int i = 0; i < 5; ++i) PyBuffer_Release(&v[i]);
    if (bad) {
        PyErr_SetString(PyExc_ValueError, "elim_losers: a pair index outside the points");
        return NULL;
    }
    Py_RETURN_NONE;
}

/* elim_compact(p, c, a, b, wv, a_later, alive, w) -> kept pairs: the pairs of two living
 * points moved to the front in their order, and w = Σ_a wv + Σ_b wv over them (two sums
 * from zero in pair order, then added, as np.bincount(a, wv, c) + np.bincount(b, wv, c)). */
PyObject *elim_compact(PyObject *self, PyObject *args) {
    (void)self;
    Py_ssize_t p, c;
    PyObject *o[6];
    if (!PyArg_ParseTuple(args, "nnOOOOOO", &p, &c, &o[0], &o[1], &o[2], &o[3], &o[4], &o[5]))
        return NULL;
    Py_buffer v[6];
    const Py_ssize_t want[6] = {p * 8, p * 8, p * 8, p, c, c * 8};
    const int writable[6] = {1, 1, 1, 1, 0, 1};
    if (p < 0 || c < 0 || get_views(o, v, want, writable, 6, "elim_compact") < 0) return NULL;
    int64_t *a = (int64_t *)v[0].buf, *b = (int64_t *)v[1].buf;
    double *wv = (double *)v[2].buf, *w = (double *)v[5].buf;
    uint8_t *later = (uint8_t *)v[3].buf;
    const uint8_t *alive = (const uint8_t *)v[4].buf;
    double *sb = (double *)calloc((size_t)(c > 0 ? c : 1), sizeof(double));
    if (sb == NULL) {
        for (int i = 0; i < 6; ++i) PyBuffer_Release(&v[i]);
        return PyErr_NoMemory();
    }
    Py_ssize_t kept = 0;
    int bad = 0;
    Py_BEGIN_ALLOW_THREADS
    for (Py_ssize_t x = 0; x < c; ++x) w[x] = 0.0;
    for (Py_ssize_t i = 0; i < p; ++i) {
        int64_t x = a[i], y = b[i];
        if (x < 0 || x >= c || y < 0 || y >= c) {
            bad = 1;
            break;
        }
        if (!(alive[x] && alive[y])) continue;
        a[kept] = x, b[kept] = y, wv[kept] = wv[i], later[kept] = later[i];
        w[x] += wv[kept];
        sb[y] += wv[kept];
        ++kept;
    }
    for (Py_ssize_t x = 0; x < c; ++x) w[x] = w[x] + sb[x];
    Py_END_ALLOW_THREADS
    free(sb);
    for (int i = 0; i < 6; ++i) PyBuffer_Release(&v[i]);
    if (bad) {
        PyErr_SetString(PyExc_ValueError, "elim_compact: a pair index outside the points");
        return NULL;
    }
    return PyLong_FromSsize_t(kept);
}
