// pcsnet._co3ne: Co3Ne surface reconstruction (Boltcheva & Levy) over the static geogram
// library shipped in the geogram wheel.
//
// One function, reconstruct(points, radius, ...), every parameter explicit. geogram keeps its
// parameters in a process-wide command-line table, so calls are serialized by a mutex; the GIL
// is released while geogram works.

#define PY_SSIZE_T_CLEAN
#include <Python.h>

#define NPY_NO_DEPRECATED_API NPY_1_7_API_VERSION
#include <numpy/arrayobject.h>

#include <geogram/basic/assert.h>
#include <geogram/basic/command_line.h>
#include <geogram/basic/command_line_args.h>
#include <geogram/basic/common.h>
#include <geogram/basic/logger.h>
#include <geogram/basic/process.h>
#include <geogram/mesh/mesh.h>
#include <geogram/points/co3ne.h>

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <exception>
#include <mutex>
#include <stdexcept>
#include <string>
#include <vector>

// The wheel's library was built against a newer libstdc++ than some systems ship (Debian 12
// lacks this symbol); a local definition with the same behaviour satisfies the reference.
extern "C" __attribute__((visibility("hidden"))) void __cxa_call_terminate(void*) noexcept {
    std::terminate();
}

namespace {

std::mutex geogram_mutex;  // geogram's parameter table is global state

struct Co3neParams {
    double radius = 0.0;
    unsigned nb_neighbors = 30;
    unsigned nb_iterations = 0;
    bool repair = true;
    double max_n_angle = 60.0;
    double max_hole_area = 5.0;  // percent of total area
    unsigned max_hole_edges = 500;
    double min_comp_area = 0.01;  // percent of total area
    unsigned min_comp_facets = 10;
    bool t12 = true;
    bool strict = false;
    unsigned threads = 0;  // 0: all cores
};

struct Co3neOutput {
    std::vector<double> vertices;
    std::vector<std::int32_t> faces;
    std::string error;
};

void run_co3ne(const double* points, std::size_t n, const Co3neParams& p, Co3neOutput& out) {
    std::lock_guard<std::mutex> lock(geogram_mutex);
    try {
        // Co3Ne_smooth_and_reconstruct takes nb_neighbors as an argument, but with
        // nb_iterations == 0 it reads co3ne:nb_neighbors instead: set both.
        GEO::CmdLine::set_arg("co3ne:nb_neighbors", GEO::Numeric::int32(p.nb_neighbors));
        GEO::CmdLine::set_arg("co3ne:Psmooth_iter", GEO::Numeric::int32(p.nb_iterations));
        GEO::CmdLine::set_arg("co3ne:repair", p.repair);
        GEO::CmdLine::set_arg("co3ne:max_N_angle", p.max_n_angle);
        GEO::CmdLine::set_arg_percent("co3ne:max_hole_area", p.max_hole_area);
        GEO::CmdLine::set_arg("co3ne:max_hole_edges", GEO::Numeric::int32(p.max_hole_edges));
        GEO::CmdLine::set_arg_percent("co3ne:min_comp_area", p.min_comp_area);
        GEO::CmdLine::set_arg("co3ne:min_comp_facets", GEO::Numeric::int32(p.min_comp_facets));
        GEO::CmdLine::set_arg("co3ne:T12", p.t12);
        GEO::CmdLine::set_arg("co3ne:strict", p.strict);
        GEO::CmdLine::set_arg("co3ne:use_normals", false);
        GEO::Process::set_max_threads(
            p.threads == 0 ? GEO::Process::number_of_cores() : GEO::index_t(p.threads));

        GEO::Mesh mesh;
        mesh.vertices.assign_points(points, 3, GEO::index_t(n));
        GEO::Co3Ne_smooth_and_reconstruct(
            mesh, GEO::index_t(p.nb_neighbors), GEO::index_t(p.nb_iterations), p.radius);

        const GEO::index_t nv = mesh.vertices.nb();
        const GEO::index_t dim = mesh.vertices.dimension();
        out.vertices.resize(std::size_t(nv) * 3);
        for (GEO::index_t v = 0; v < nv; ++v) {
            const double* xyz = mesh.vertices.point_ptr(v);
            for (GEO::index_t c = 0; c < 3; ++c) {
                out.vertices[std::size_t(v) * 3 + c] = c < dim ? xyz[c] : 0.0;
            }
        }
        const GEO::index_t nf = mesh.facets.nb();
        out.faces.reserve(std::size_t(nf) * 3);
        for (GEO::index_t f = 0; f < nf; ++f) {
            const GEO::index_t k = mesh.facets.nb_vertices(f);
            // fan-triangulate any polygon (Co3Ne emits triangles; this is a safeguard)
            for (GEO::index_t lv = 1; lv + 1 < k; ++lv) {
                out.faces.push_back(std::int32_t(mesh.facets.vertex(f, 0)));
                out.faces.push_back(std::int32_t(mesh.facets.vertex(f, lv)));
                out.faces.push_back(std::int32_t(mesh.facets.vertex(f, lv + 1)));
            }
        }
    } catch (const std::exception& e) {
        out.error = e.what();
    } catch (...) {
        out.error = "unknown geogram error";
    }
}

PyObject* py_reconstruct(PyObject*, PyObject* args, PyObject* kwargs) {
    static const char* keywords[] = {
        "points",        "radius",        "nb_neighbors",   "nb_iterations",
        "repair",        "max_n_angle",   "max_hole_area",  "max_hole_edges",
        "min_comp_area", "min_comp_facets", "t12",          "strict",
        "threads",       nullptr};
    PyObject* points_obj = nullptr;
    Co3neParams p;
    int nb_neighbors = 30, nb_iterations = 0, max_hole_edges = 500, min_comp_facets = 10;
    int threads = 0;
    int repair = 1, t12 = 1, strict = 0;
    if (!PyArg_ParseTupleAndKeywords(
            args, kwargs, "Od|$iipddidippi", const_cast<char**>(keywords), &points_obj,
            &p.radius, &nb_neighbors, &nb_iterations, &repair, &p.max_n_angle,
            &p.max_hole_area, &max_hole_edges, &p.min_comp_area, &min_comp_facets, &t12,
            &strict, &threads)) {
        return nullptr;
    }
    if (!(std::isfinite(p.radius) && p.radius > 0.0)) {
        PyErr_SetString(PyExc_ValueError,
                        ("radius must be a positive finite number, got " +
                         std::to_string(p.radius)).c_str());
        return nullptr;
    }
    if (nb_neighbors < 3 || nb_neighbors > 100) {
        PyErr_Format(PyExc_ValueError, "nb_neighbors must be in [3, 100], got %d", nb_neighbors);
        return nullptr;
    }
    if (nb_iterations < 0 || max_hole_edges < 0 || min_comp_facets < 0 || threads < 0) {
        PyErr_SetString(PyExc_ValueError,
                        "nb_iterations, max_hole_edges, min_comp_facets and threads must be >= 0");
        return nullptr;
    }
    p.nb_neighbors = unsigned(nb_neighbors);
    p.nb_iterations = unsigned(nb_iterations);
    p.max_hole_edges = unsigned(max_hole_edges);
    p.min_comp_facets = unsigned(min_comp_facets);
    p.threads = unsigned(threads);
    p.repair = repair != 0;
    p.t12 = t12 != 0;
    p.strict = strict != 0;

    PyArrayObject* points = reinterpret_cast<PyArrayObject*>(PyArray_FROMANY(
        points_obj, NPY_DOUBLE, 2, 2, NPY_ARRAY_C_CONTIGUOUS | NPY_ARRAY_ALIGNED));
    if (points == nullptr) {
        return nullptr;
    }
    const npy_intp n = PyArray_DIM(points, 0);
    if (PyArray_DIM(points, 1) != 3) {
        PyErr_Format(PyExc_ValueError, "points must have shape (N, 3), got (%zd, %zd)",
                     Py_ssize_t(n), Py_ssize_t(PyArray_DIM(points, 1)));
        Py_DECREF(points);
        return nullptr;
    }
    if (n <= nb_neighbors || n > npy_intp(INT32_MAX)) {
        PyErr_Format(PyExc_ValueError,
                     "points must hold more than nb_neighbors (%d) and fewer than 2^31 rows, "
                     "got %zd",
                     nb_neighbors, Py_ssize_t(n));
        Py_DECREF(points);
        return nullptr;
    }
    const double* data = static_cast<const double*>(PyArray_DATA(points));
    for (npy_intp i = 0; i < 3 * n; ++i) {
        if (!std::isfinite(data[i])) {
            PyErr_SetString(PyExc_ValueError, "points must be finite");
            Py_DECREF(points);
            return nullptr;
        }
    }

    Co3neOutput out;
    Py_BEGIN_ALLOW_THREADS;
    run_co3ne(data, std::size_t(n), p, out);
    Py_END_ALLOW_THREADS;
    Py_DECREF(points);
    if (!out.error.empty()) {
        PyErr_Format(PyExc_RuntimeError, "Co3Ne failed: %s", out.error.c_str());
        return nullptr;
    }

    npy_intp vdims[2] = {npy_intp(out.vertices.size() / 3), 3};
    npy_intp fdims[2] = {npy_intp(out.faces.size() / 3), 3};
    PyObject* vertices = PyArray_SimpleNew(2, vdims, NPY_DOUBLE);
    PyObject* faces = PyArray_SimpleNew(2, fdims, NPY_INT32);
    if (vertices == nullptr || faces == nullptr) {
        Py_XDECREF(vertices);
        Py_XDECREF(faces);
        return nullptr;
    }
    if (!out.vertices.empty()) {
        std::copy(out.vertices.begin(), out.vertices.end(),
                  static_cast<double*>(PyArray_DATA(reinterpret_cast<PyArrayObject*>(vertices))));
    }
    if (!out.faces.empty()) {
        std::copy(out.faces.begin(), out.faces.end(),
                  static_cast<std::int32_t*>(
                      PyArray_DATA(reinterpret_cast<PyArrayObject*>(faces))));
    }
    return Py_BuildValue("(NN)", vertices, faces);
}

PyDoc_STRVAR(reconstruct_doc,
             "reconstruct(points, radius, *, nb_neighbors=30, nb_iterations=0, repair=True,\n"
             "            max_n_angle=60.0, max_hole_area=5.0, max_hole_edges=500,\n"
             "            min_comp_area=0.01, min_comp_facets=10, t12=True, strict=False,\n"
             "            threads=0) -> (vertices, faces)\n\n"
             "Co3Ne reconstruction of points : (N, 3) float64. radius is absolute (same units\n"
             "as the points); max_hole_area and min_comp_area are percentages of the total\n"
             "area; threads=0 uses every core. Returns vertices : (V, 3) float64 and\n"
             "faces : (F, 3) int32 indexing vertices. With repair, vertices may be reordered,\n"
             "merged or duplicated relative to the input.");

PyMethodDef methods[] = {
    {"reconstruct", reinterpret_cast<PyCFunction>(reinterpret_cast<void (*)(void)>(py_reconstruct)),
     METH_VARARGS | METH_KEYWORDS, reconstruct_doc},
    {nullptr, nullptr, 0, nullptr}};

PyModuleDef module_def = {PyModuleDef_HEAD_INIT, "_co3ne",
                          "Co3Ne surface reconstruction over the geogram static library.", -1,
                          methods};

bool init_geogram(std::string& error) {
    try {
        GEO::initialize(GEO::GEOGRAM_INSTALL_NONE);
        GEO::set_assert_mode(GEO::ASSERT_THROW);
        GEO::CmdLine::import_arg_group("standard");
        GEO::CmdLine::import_arg_group("algo");
        GEO::CmdLine::import_arg_group("co3ne");
        GEO::CmdLine::set_arg("log:quiet", true);
        GEO::CmdLine::set_arg("log:pretty", false);
        GEO::Logger::instance()->set_quiet(true);
        GEO::Logger::instance()->unregister_all_clients();
        return true;
    } catch (const std::exception& e) {
        error = e.what();
    } catch (...) {
        error = "unknown error";
    }
    return false;
}

}  // namespace

PyMODINIT_FUNC PyInit__co3ne(void) {
    import_array();
    std::string error;
    if (!init_geogram(error)) {
        PyErr_Format(PyExc_ImportError, "geogram initialization failed: %s", error.c_str());
        return nullptr;
    }
    PyObject* m = PyModule_Create(&module_def);
    if (m == nullptr) {
        return nullptr;
    }
    return m;
}
