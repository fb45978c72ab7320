/* Exact k-nearest-neighbour search over a uniform grid of cells (pcsnet.neighbours.Grid).
 *
 * The build groups the points by cell (edge h; a dense array over the points' box holds each
 * cell's index, at most a given number of cells), so that each cell's points lie side by
 * side, the cells in raster order. A query
 * visits the cells around its own in the order of a lower bound of the distance to any
 * point in them (precomputed offsets, sorted by max(|d| - 1, 0)·h per axis), keeps the
 * (squared distance, row) pairs within the k-th best seen so far (cut back to the k best by
 * a quickselect whenever they reach 4k), skips a cell whose bound for this query exceeds
 * that k-th best, and stops at the first offset whose bound does. The answer is the
 * k smallest pairs in (squared distance, row) order, whatever the cell size: the same
 * neighbours as any exact search, ties broken by the smaller row. The squared distance is
 * summed axis by axis from zero, as scipy's cKDTree sums it, so the distances agree to the
 * bit. A query whose k-th neighbour lies beyond the precomputed offsets (a point far from
 * every cell) is reported unresolved; the caller answers it another way.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

#include "grid.h"

/* a bound this much below a distance still counts as reaching it: the build's floor() and
 * the query's bounds round differently by an ulp or so */
#define MARGIN (1.0 - 1e-9)
#define GUESS 1.25 /* a query's first bound: this times the previous query's k-th distance */

typedef struct {
    int32_t d[3];
    double bound2; /* (Σ max(|d_a| - 1, 0)²), in units of h² */
} offset_t;

typedef struct {
    int64_t start; /* the cell's first grouped point */
    int64_t count; /* its points */
} cell_t;

typedef struct {
    int64_t n, cells, dims[3];
    double h, origin[3];
    double *pts;    /* n × 3, grouped by cell, the cells in raster order */
    int64_t *row;   /* each grouped point's row in the caller's array */
    int32_t *dense; /* each cell of the points' box: its index in cell, or -1 when empty */
    cell_t *cell;
    offset_t *offsets;
    int64_t n_offsets;
    double reach2; /* every point within sqrt(reach2)·h of a query is in the offsets' cells */
} grid_t;

static void grid_free(grid_t *g) {
    if (g == NULL) return;
    free(g->pts);
    free(g->row);
    free(g->dense);
    free(g->cell);
    free(g->offsets);
    free(g);
}

static int cmp_offset(const void *a, const void *b) {
    double x = ((const offset_t *)a)->bound2, y = ((const offset_t *)b)->bound2;
    return (x > y) - (x < y);
}

static int make_offsets(grid_t *g, int reach) {
    int64_t side = 2 * reach + 3, n = 0;
    g->offsets = (offset_t *)malloc((size_t)(side * side * side) * sizeof(offset_t));
    if (g->offsets == NULL) return -1;
    for (int i = -reach - 1; i <= reach + 1; ++i)
        for (int j = -reach - 1; j <= reach + 1; ++j)
            for (int k = -reach - 1; k <= reach + 1; ++k) {
                int d[3] = {i, j, k};
                double b = 0.0;
                for (int a = 0; a < 3; ++a) {
                    int gap = abs(d[a]) - 1;
                    if (gap > 0) b += (double)gap * gap;
                }
                if (b > (double)reach * reach) continue;
                offset_t *o = &g->offsets[n++];
                o->d[0] = i, o->d[1] = j, o->d[2] = k, o->bound2 = b;
            }
    qsort(g->offsets, (size_t)n, sizeof(offset_t), cmp_offset);
    g->n_offsets = n;
    g->reach2 = (double)reach * reach;
    return 0;
}

/* the box cell of a point of the grid (floor((p - origin) / h) per axis, kept in the box
 * against rounding at its far faces) */
static inline int64_t box_index(const grid_t *g, const double *p) {
    int64_t c[3];
    for (int a = 0; a < 3; ++a) {
        int64_t x = (int64_t)floor((p[a] - g->origin[a]) / g->h);
        c[a] = x < 0 ? 0 : x >= g->dims[a] ? g->dims[a] - 1 : x;
    }
    return (c[0] * g->dims[1] + c[1]) * g->dims[2] + c[2];
}

/* 0, -1 out of memory, -2 more cells than the box may have */
static int build(grid_t *g, const double *pts, const double *hi, int reach, int64_t most) {
    int64_t total = 1;
    for (int a = 0; a < 3; ++a) {
        double span = floor((hi[a] - g->origin[a]) / g->h) + 1.0;
        if (!(span >= 1.0 && span * (double)total <= (double)most)) return -2;
        g->dims[a] = (int64_t)span;
        total *= g->dims[a];
    }
    g->dense = (int32_t *)calloc((size_t)total, sizeof(int32_t));
    g->pts = (double *)malloc((size_t)(3 * g->n) * sizeof(double));
    g->row = (int64_t *)malloc((size_t)g->n * sizeof(int64_t));
    if (g->dense == NULL || g->pts == NULL || g->row == NULL) return -1;
    for (int64_t i = 0; i < g->n; ++i) g->dense[box_index(g, pts + 3 * i)] += 1;
    for (int64_t b = 0; b < total; ++b) g->cells += g->dense[b] > 0;
    g->cell = (cell_t *)malloc((size_t)(g->cells > 0 ? g->cells : 1) * sizeof(cell_t));
    if (g->cell == NULL) return -1;
    int64_t first = 0, id = 0;
    for (int64_t b = 0; b < total; ++b) {
        int32_t count = g->dense[b];
        if (count == 0) {
            g->dense[b] = -1;
            continue;
        }
        g->cell[id].start = first;
        g->cell[id].count = 0; /* counted again as the points are placed */
        first += count;
        g->dense[b] = (int32_t)id++;
    }
    for (int64_t i = 0; i < g->n; ++i) {
        cell_t *c = &g->cell[g->dense[box_index(g, pts + 3 * i)]];
        int64_t at = c->start + c->count++;
        memcpy(g->pts + 3 * at, pts + 3 * i, 3 * sizeof(double));
        g->row[at] = i;
    }
    return make_offsets(g, reach);
}

/* candidates: (squared distance, row), ordered by distance, then row */
typedef struct {
    double d;
    int64_t r;
} cand_t;

static inline int before(const cand_t *a, const cand_t *b) {
    return a->d < b->d || (a->d == b->d && a->r < b->r);
}

static inline void swap(cand_t *a, cand_t *b) {
    cand_t t = *a;
    *a = *b;
    *b = t;
}

/* reorders a[0..n) so that a[0..k) are its k first in order (unsorted), a[k - 1] the last
 * of them (quickselect, median-of-three pivots) */
static void select_k(cand_t *a, int64_t n, int64_t k) {
    int64_t lo = 0, hi = n - 1, want = k - 1;
    while (hi > lo) {
        int64_t mid = lo + (hi - lo) / 2;
        if (before(&a[mid], &a[lo])) swap(&a[mid], &a[lo]);
        if (before(&a[hi], &a[lo])) swap(&a[hi], &a[lo]);
        if (before(&a[hi], &a[mid])) swap(&a[hi], &a[mid]);
        cand_t pivot = a[mid];
        int64_t i = lo, j = hi;
        while (i <= j) {
            while (before(&a[i], &pivot)) ++i;
            while (before(&pivot, &a[j])) --j;
            if (i <= j) swap(&a[i++], &a[j--]);
        }
        if (want <= j) hi = j;
        else if (want >= i) lo = i;
        else return;
    }
}

static void sort_small(cand_t *a, int64_t n) { /* insertion sort: n is k, a few dozen */
    for (int64_t i = 1; i < n; ++i) {
        cand_t x = a[i];
        int64_t j = i - 1;
        while (j >= 0 && before(&x, &a[j])) {
            a[j + 1] = a[j];
            --j;
        }
        a[j + 1] = x;
    }
}

typedef struct {
    cand_t *a;
    int64_t cap;
} buffer_t;

/* the k nearest of q into out (ascending); 0 when unresolved, -1 out of memory. The
 * candidates within the current bound t are kept: t0 at first (+inf, or a bound the caller
 * expects to hold k points; fewer than k within it leaves the query unresolved), then the
 * k-th best of those seen, whenever past 4k they are cut back to the k best. */
static int query_one(const grid_t *g, const double *q, int64_t k, double t0, buffer_t *buf,
                     cand_t **out) {
    double f[3];
    int64_t c[3], n = 0;
    for (int a = 0; a < 3; ++a) {
        double x = (q[a] - g->origin[a]) / g->h, cx = floor(x);
        if (!(cx >= -1e15 && cx <= 1e15)) return 0;
        c[a] = (int64_t)cx;
        f[a] = x - cx;
    }
    const double h2 = g->h * g->h;
    double t = t0;
    int resolved = 0;
    for (int64_t o = 0; o < g->n_offsets; ++o) {
        const offset_t *off = &g->offsets[o];
        if (off->bound2 * h2 * MARGIN > t) {
            resolved = 1;
            break;
        }
        double lb = 0.0;
        int64_t cc[3];
        int outside = 0;
        for (int a = 0; a < 3; ++a) {
            int32_t da = off->d[a];
            double gap = da > 0 ? (double)da - f[a] : da < 0 ? (double)(-da - 1) + f[a] : 0.0;
            lb += gap * gap;
            cc[a] = c[a] + da;
            if (cc[a] < 0 || cc[a] >= g->dims[a]) outside = 1;
        }
        if (outside || lb * h2 * MARGIN > t) continue;
        int32_t id = g->dense[(cc[0] * g->dims[1] + cc[1]) * g->dims[2] + cc[2]];
        if (id < 0) continue;
        const cell_t *cell = &g->cell[id];
        int64_t count = cell->count;
        if (n + count > buf->cap) {
            int64_t cap = 2 * (n + count) + 64;
            cand_t *grown = (cand_t *)realloc(buf->a, (size_t)cap * sizeof(cand_t));
            if (grown == NULL) return -1;
            buf->a = grown, buf->cap = cap;
        }
        const double *p = g->pts + 3 * cell->start;
        const int64_t *rows = g->row + cell->start;
        cand_t *a = buf->a;
        for (int64_t j = 0; j < count; ++j, p += 3) {
            double s2 = 0.0, e;
            e = q[0] - p[0], s2 += e * e;
            e = q[1] - p[1], s2 += e * e;
            e = q[2] - p[2], s2 += e * e;
            if (s2 <= t) {
                a[n].d = s2;
                a[n].r = rows[j];
                ++n;
            }
        }
        if (n >= 4 * k || (n >= k && t == INFINITY)) {
            select_k(a, n, k);
            n = k;
            t = a[k - 1].d;
        }
    }
    if (n < k) return 0;
    if (n > k) select_k(buf->a, n, k);
    t = buf->a[k - 1].d;
    for (int64_t j = 0; j < k; ++j)
        if (buf->a[j].d > t) t = buf->a[j].d;
    if (!resolved) resolved = t <= g->reach2 * h2 * MARGIN;
    if (!resolved) return 0;
    sort_small(buf->a, k);
    *out = buf->a;
    return 1;
}

/* C-contiguous views of objs[0..n) (writable where asked), each of want[i] bytes; on a
 * failure the views taken are released and -1 returned with the error set (name: the
 * caller, for the message). */
int get_views(PyObject **objs, Py_buffer *v, const Py_ssize_t *want, const int *writable, int n,
              const char *name) {
    for (int i = 0; i < n; ++i) {
        int flags = PyBUF_C_CONTIGUOUS | (writable[i] ? PyBUF_WRITABLE : 0);
        if (PyObject_GetBuffer(objs[i], &v[i], flags) < 0) {
            for (int j = 0; j < i; ++j) PyBuffer_Release(&v[j]);
            return -1;
        }
        if (v[i].len != want[i]) {
            for (int j = 0; j <= i; ++j) PyBuffer_Release(&v[j]);
            PyErr_Format(PyExc_ValueError, "%s: a buffer of the wrong size", name);
            return -1;
        }
    }
    return 0;
}

static void destroy(PyObject *capsule) {
    grid_free((grid_t *)PyCapsule_GetPointer(capsule, "pcsnet.grid"));
}

PyObject *grid_build(PyObject *self, PyObject *args) {
    (void)self;
    Py_ssize_t n;
    double h;
    int reach;
    PyObject *o_pts;
    Py_ssize_t most;
    if (!PyArg_ParseTuple(args, "Ondin", &o_pts, &n, &h, &reach, &most)) return NULL;
    if (n < 1 || !(h > 0.0) || !isfinite(h) || reach < 1 || reach > 64 || most < 1 ||
        most > INT32_MAX) {
        PyErr_SetString(PyExc_ValueError,
                        "need n >= 1, a finite h > 0, 1 <= reach <= 64, 1 <= most < 2^31");
        return NULL;
    }
    Py_buffer view;
    if (PyObject_GetBuffer(o_pts, &view, PyBUF_C_CONTIGUOUS) < 0) return NULL;
    if (view.len != n * 3 * (Py_ssize_t)sizeof(double)) {
        PyBuffer_Release(&view);
        PyErr_SetString(PyExc_ValueError, "points: expected n × 3 float64 values");
        return NULL;
    }
    grid_t *g = (grid_t *)calloc(1, sizeof(grid_t));
    if (g == NULL) {
        PyBuffer_Release(&view);
        return PyErr_NoMemory();
    }
    const double *pts = (const double *)view.buf;
    g->n = n, g->h = h;
    double hi[3];
    for (int a = 0; a < 3; ++a) g->origin[a] = hi[a] = pts[a];
    for (Py_ssize_t i = 1; i < n; ++i)
        for (int a = 0; a < 3; ++a) {
            double x = pts[3 * i + a];
            if (x < g->origin[a]) g->origin[a] = x;
            if (x > hi[a]) hi[a] = x;
        }
    int err;
    Py_BEGIN_ALLOW_THREADS
    err = build(g, pts, hi, reach, (int64_t)most);
    Py_END_ALLOW_THREADS
    PyBuffer_Release(&view);
    if (err < 0) {
        grid_free(g);
        if (err == -2) {
            PyErr_SetString(PyExc_ValueError, "more cells than allowed: a larger cell is needed");
            return NULL;
        }
        return PyErr_NoMemory();
    }
    PyObject *capsule = PyCapsule_New(g, "pcsnet.grid", destroy);
    if (capsule == NULL) {
        grid_free(g);
        return NULL;
    }
    return Py_BuildValue("(Nn)", capsule, (Py_ssize_t)g->cells);
}

PyObject *grid_query(PyObject *self, PyObject *args) {
    (void)self;
    PyObject *o_grid, *o_q, *o_d, *o_r, *o_ok;
    Py_ssize_t m, k;
    if (!PyArg_ParseTuple(args, "OOnnOOO", &o_grid, &o_q, &m, &k, &o_d, &o_r, &o_ok))
        return NULL;
    grid_t *g = (grid_t *)PyCapsule_GetPointer(o_grid, "pcsnet.grid");
    if (g == NULL) return NULL;
    if (m < 0 || k < 1 || k > g->n) {
        PyErr_SetString(PyExc_ValueError, "need m >= 0 and 1 <= k <= the grid's points");
        return NULL;
    }
    Py_buffer v[4]; /* queries, distances, rows, resolved */
    PyObject *objs[4] = {o_q, o_d, o_r, o_ok};
    const Py_ssize_t want[4] = {m * 3 * 8, m * k * 8, m * k * 8, m};
    const int writable[4] = {0, 1, 1, 1};
    if (get_views(objs, v, want, writable, 4, "grid_query") < 0) return NULL;
    Py_ssize_t unresolved = 0;
    int failed = 0;
    Py_BEGIN_ALLOW_THREADS
    const double *pq = (const double *)v[0].buf;
    double *pd = (double *)v[1].buf;
    int64_t *pr = (int64_t *)v[2].buf;
    uint8_t *pok = (uint8_t *)v[3].buf;
    buffer_t buf = {NULL, 0};
    const double *prev = NULL;
    double prev_r = 0.0;
    for (Py_ssize_t i = 0; i < m && !failed; ++i) {
        const double *qi = pq + 3 * i;
        cand_t *best = NULL;
        /* the previous query's k-th distance, a little widened, is a first guess of this
         * one's (the queries come in spatial order and that distance varies slowly); when
         * fewer than k points fall within it, the previous query's k nearest bound it
         * (they all lie within prev_r + |q - prev|); then no bound at all */
        int got = 0;
        if (prev != NULL) {
            double e0 = qi[0] - prev[0], e1 = qi[1] - prev[1], e2 = qi[2] - prev[2];
            double far = prev_r + sqrt(e0 * e0 + e1 * e1 + e2 * e2), near = GUESS * prev_r;
            if (near < far) got = query_one(g, qi, k, near * near, &buf, &best);
            if (got == 0 && far < 4.0 * near) /* a query far from the previous one: none */
                got = query_one(g, qi, k, far * far * (1.0 + 1e-9), &buf, &best);
        }
        if (got == 0) got = query_one(g, qi, k, INFINITY, &buf, &best);
        if (got < 0) failed = 1;
        pok[i] = (uint8_t)(got > 0);
        if (got > 0) {
            for (Py_ssize_t j = 0; j < k; ++j) {
                pd[k * i + j] = sqrt(best[j].d);
                pr[k * i + j] = best[j].r;
            }
            prev = qi;
            prev_r = pd[k * i + k - 1];
        } else {
            ++unresolved;
            prev = NULL;
        }
    }
    free(buf.a);
    Py_END_ALLOW_THREADS
    for (int i = 0; i < 4; ++i) PyBuffer_Release(&v[i]);
    if (failed) return PyErr_NoMemory();
    return PyLong_FromSsize_t(unresolved);
}

/* cell_ranks: for aggregate (pcsnet.project): each point's cell, floor((p - origin) / cell)
 * per axis packed as (i·d1 + j)·d2 + k, ranked among the occupied cells in ascending order
 * of that key (np.unique's order). The (key, row) pairs are sorted by a least-significant-
 * digit radix sort (11-bit digits, as many passes as the largest key needs): every pass
 * reads and writes the pairs in sequence, where an argsort's comparisons jump about. */
typedef struct {
    uint64_t key;
    int64_t row;
} pair_t;

#define DIGIT_BITS 11
#define DIGITS (1 << DIGIT_BITS)

static int64_t rank_cells(const double *pts, int64_t n, const double *origin, double cell,
                          const int64_t *dims, int64_t *inverse) {
    if (n == 0) return 0;
    pair_t *a = (pair_t *)malloc((size_t)n * sizeof(pair_t));
    pair_t *b = (pair_t *)malloc((size_t)n * sizeof(pair_t));
    int64_t *hist = (int64_t *)malloc(DIGITS * sizeof(int64_t));
    if (a == NULL || b == NULL || hist == NULL) {
        free(a), free(b), free(hist);
        return -1;
    }
    uint64_t top = 0;
    for (int64_t i = 0; i < n; ++i) {
        int64_t c[3];
        for (int d = 0; d < 3; ++d) c[d] = (int64_t)floor((pts[3 * i + d] - origin[d]) / cell);
        uint64_t key = (uint64_t)((c[0] * dims[1] + c[1]) * dims[2] + c[2]);
        a[i].key = key, a[i].row = i;
        if (key > top) top = key;
    }
    for (int shift = 0; shift < 64 && (top >> shift) > 0; shift += DIGIT_BITS) {
        memset(hist, 0, DIGITS * sizeof(int64_t));
        for (int64_t i = 0; i < n; ++i) hist[(a[i].key >> shift) & (DIGITS - 1)] += 1;
        int64_t sum = 0;
        for (int d = 0; d < DIGITS; ++d) {
            int64_t h = hist[d];
            hist[d] = sum;
            sum += h;
        }
        for (int64_t i = 0; i < n; ++i) b[hist[(a[i].key >> shift) & (DIGITS - 1)]++] = a[i];
        pair_t *t = a;
        a = b, b = t;
    }
    int64_t rank = -1;
    for (int64_t i = 0; i < n; ++i) {
        if (i == 0 || a[i].key != a[i - 1].key) ++rank;
        inverse[a[i].row] = rank;
    }
    free(a), free(b), free(hist);
    return rank + 1;
}

PyObject *cell_ranks(PyObject *self, PyObject *args) {
    (void)self;
    PyObject *o_pts, *o_inv;
    Py_ssize_t n, d0, d1, d2;
    double ox, oy, oz, cell;
    if (!PyArg_ParseTuple(args, "OnddddnnnO", &o_pts, &n, &ox, &oy, &oz, &cell, &d0, &d1, &d2,
                          &o_inv))
        return NULL;
    if (n < 0 || !(cell > 0.0) || d0 < 1 || d1 < 1 || d2 < 1) {
        PyErr_SetString(PyExc_ValueError, "need n >= 0, cell > 0 and dims >= 1");
        return NULL;
    }
    Py_buffer v[2]; /* points, ranks */
    PyObject *objs[2] = {o_pts, o_inv};
    const Py_ssize_t want[2] = {n * 3 * 8, n * 8};
    const int writable[2] = {0, 1};
    if (get_views(objs, v, want, writable, 2, "cell_ranks") < 0) return NULL;
    const double origin[3] = {ox, oy, oz};
    const int64_t dims[3] = {d0, d1, d2};
    int64_t cells;
    Py_BEGIN_ALLOW_THREADS
    cells = rank_cells((const double *)v[0].buf, n, origin, cell, dims, (int64_t *)v[1].buf);
    Py_END_ALLOW_THREADS
    PyBuffer_Release(&v[0]);
    PyBuffer_Release(&v[1]);
    if (cells < 0) return PyErr_NoMemory();
    return PyLong_FromLongLong(cells);
}
