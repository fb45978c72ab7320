/* The grid neighbour search and the cell ranks of aggregate (grid.c), the rounds of the
 * weighted sample elimination (elimination.c), the relaxation's steps (relax.c) and the
 * normals' orientation (orient.c), registered by the _fits module. */
#ifndef PCSNET_GRID_H
#define PCSNET_GRID_H
#include <Python.h>

int get_views(PyObject **objs, Py_buffer *v, const Py_ssize_t *want, const int *writable, int n,
              const char *name);
PyObject *grid_build(PyObject *self, PyObject *args);
PyObject *grid_query(PyObject *self, PyObject *args);
PyObject *cell_ranks(PyObject *self, PyObject *args);
PyObject *elim_losers(PyObject *self, PyObject *args);
PyObject *elim_compact(PyObject *self, PyObject *args);
PyObject *relax_near(PyObject *self, PyObject *args);
PyObject *relax_move(PyObject *self, PyObject *args);
PyObject *relax_refresh(PyObject *self, PyObject *args);
PyObject *orient(PyObject *self, PyObject *args);

#endif
