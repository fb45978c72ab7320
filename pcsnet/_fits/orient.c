/* The normals' orientation of pcsnet.attributes (Hoppe et al. 1992): consistent signs along
 * the minimum spanning tree of the outputs' kNN graph, edge weight 1 - |n_i · n_j|.
 *
 * Kruskal's algorithm: the edges sorted by weight (an LSD radix sort of the weights' float32
 * bits, which order as the weights do for weights >= 0; ties in edge order), joined by a
 * union-find that also keeps each node's parity against its root: a tree edge between
 * disagreeing normals (n_i · n_j < 0) makes exactly one side flip. A node then flips when
 * the edges on its tree path to the root of its part disagree an odd number of times, the
 * same signs as a walk of the tree from that root gives.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

#include "grid.h"

#define RADIX 65536

static double dot3(const double *a, const double *b) {
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
}

/* the root of x, its parity against that root in *parity; the path compressed */
static int64_t find(int64_t *parent, uint8_t *par, int64_t x, uint8_t *parity) {
    int64_t r = x;
    uint8_t acc = 0;
    while (parent[r] != r) {
        acc ^= par[r];
        r = parent[r];
    }
    *parity = acc;
    /* each node on the path pointed at the root, with its own parity against it */
    int64_t y = x;
    uint8_t a = acc;
    while (parent[y] != y) {
        int64_t next = parent[y];
        uint8_t old = par[y];
        parent[y] = r;
        par[y] = a;
        a ^= old;
        y = next;
    }
    return r;
}

/* orient(m, k, idx, normals, flip, part) -> parts: idx (m, k) int64, the k nearest nodes of
 * each node, itself first (the edges: columns 1 .. k - 1); normals (m, 3) float64; flip (m,)
 * uint8 and part (m,) int64 written: whether each node's normal flips, and its connected
 * part (0 .. parts - 1, numbered in the order of their lowest node). At most 2^32 - 1
 * edges. */
PyObject *orient(PyObject *self, PyObject *args) {
    (void)self;
    Py_ssize_t m, k;
    PyObject *o[4];
    if (!PyArg_ParseTuple(args, "nnOOOO", &m, &k, &o[0], &o[1], &o[2], &o[3])) return NULL;
    if (m < 0 || k < 1 || (double)m * (double)(k - 1) >= 4294967295.0) {
        PyErr_SetString(PyExc_ValueError, "orient: sizes out of range");
        return NULL;
    }
    const Py_ssize_t kk = k - 1;
    Py_buffer v[4];
    const Py_ssize_t want[4] = {m * k * 8, m * 3 * 8, m, m * 8};
    const int writable[4] = {0, 0, 1, 1};
    if (get_views(o, v, want, writable, 4, "orient") < 0) return NULL;
    const int64_t *idx = (const int64_t *)v[0].buf;
    const double *nrm = (const double *)v[1].buf;
    uint8_t *flip = (uint8_t *)v[2].buf;
    int64_t *part = (int64_t *)v[3].buf;
    /* edge e: node e / kk to its neighbour in column 1 + e % kk */
    const size_t e_count = (size_t)m * (size_t)kk;
#define TARGET(e) idx[((e) / (size_t)kk) * (size_t)k + 1 + (e) % (size_t)kk]
    uint32_t *key = (uint32_t *)malloc((e_count ? e_count : 1) * sizeof(uint32_t));
    uint32_t *order = (uint32_t *)malloc((e_count ? e_count : 1) * sizeof(uint32_t));
    uint32_t *spare = (uint32_t *)malloc((e_count ? e_count : 1) * sizeof(uint32_t));
    size_t *count = (size_t *)malloc((RADIX + 1) * sizeof(size_t));
    int64_t *parent = (int64_t *)malloc((m ? m : 1) * sizeof(int64_t));
    uint8_t *par = (uint8_t *)malloc(m ? m : 1);
    uint8_t *rank = (uint8_t *)malloc(m ? m : 1);
    if (!key || !order || !spare || !count || !parent || !par || !rank) {
        free(key), free(order), free(spare), free(count), free(parent), free(par), free(rank);
        for (int i = 0; i < 4; ++i) PyBuffer_Release(&v[i]);
        return PyErr_NoMemory();
    }
    int bad = 0;
    int64_t parts = 0;
    Py_BEGIN_ALLOW_THREADS
    for (size_t e = 0; e < e_count; ++e) {
        int64_t i = (int64_t)(e / (size_t)kk), j = TARGET(e);
        if (j < 0 || j >= m) {
            bad = 1;
            break;
        }
        float w = (float)(1.0 - fabs(dot3(nrm + 3 * i, nrm + 3 * j)));
        if (!(w > 0.0f)) w = 0.0f; /* rounding past |cos| = 1, or a NaN */
        memcpy(&key[e], &w, sizeof w);
    }
    if (!bad) {
        /* two stable counting passes, low then high 16 bits: the edges by weight */
        for (int pass = 0; pass < 2; ++pass) {
            const int shift = 16 * pass;
            memset(count, 0, (RADIX + 1) * sizeof(size_t));
            for (size_t e = 0; e < e_count; ++e) {
                size_t src = pass ? (size_t)spare[e] : e;
                ++count[((key[src] >> shift) & 0xFFFF) + 1];
            }
            for (size_t b = 1; b <= RADIX; ++b) count[b] += count[b - 1];
            uint32_t *dst = pass ? order : spare;
            for (size_t e = 0; e < e_count; ++e) {
                size_t src = pass ? (size_t)spare[e] : e;
                dst[count[(key[src] >> shift) & 0xFFFF]++] = (uint32_t)src;
            }
        }
        for (Py_ssize_t x = 0; x < m; ++x) parent[x] = x, par[x] = 0, rank[x] = 0;
        Py_ssize_t joined = 0;
        for (size_t t = 0; t < e_count && joined + 1 < m; ++t) {
            size_t e = (size_t)order[t];
            int64_t i = (int64_t)(e / (size_t)kk), j = TARGET(e);
            uint8_t pi, pj;
            int64_t ri = find(parent, par, i, &pi), rj = find(parent, par, j, &pj);
            if (ri == rj) continue;
            uint8_t disagree = dot3(nrm + 3 * i, nrm + 3 * j) < 0.0;
            if (rank[ri] < rank[rj]) {
                int64_t r = ri;
                ri = rj, rj = r;
            }
            /* flip_i ^ flip_j == disagree, with flip_rj = flip_ri ^ par[rj] */
            parent[rj] = ri;
            par[rj] = pi ^ pj ^ disagree;
            if (rank[ri] == rank[rj]) ++rank[ri];
            ++joined;
        }
        /* the parts numbered by their lowest node: a root's label waits in part[root] */
        for (Py_ssize_t x = 0; x < m; ++x) part[x] = -1;
        for (Py_ssize_t x = 0; x < m; ++x) {
            uint8_t p;
            int64_t r = find(parent, par, x, &p);
            flip[x] = p;
            if (part[r] < 0) part[r] = parts++;
            if (r != x) part[x] = part[r];
        }
    }
    Py_END_ALLOW_THREADS
#undef TARGET
    free(key), free(order), free(spare), free(count), free(parent), free(par), free(rank);
    for (int i = 0; i < 4; ++i) PyBuffer_Release(&v[i]);
    if (bad) {
        PyErr_SetString(PyExc_ValueError, "orient: a neighbour index outside the points");
        return NULL;
    }
    return PyLong_FromLongLong((long long)parts);
}
