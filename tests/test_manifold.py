"""The manifold repair (pcsnet.manifold): no mesh edge with more than two faces, the small
holes closed, the vertices untouched; and its switch on the library, the CLI and the
service."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

import pcsnet
from pcsnet.errors import ParameterError
from pcsnet.manifold import boundary_loops, close_holes, drop_fins, make_manifold, split_fans
from pcsnet.mesh import reconstruct
from pcsnet.pipeline import SimplifyParams, simplify
from pcsnet.sampling import sample_surface


def edge_counts(faces: np.ndarray) -> np.ndarray:
    """Faces per undirected edge of ``faces``."""
    e = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1)
    return np.unique(e, axis=0, return_counts=True)[1]


def thin_plate(n: int = 20_000, thickness: float = 0.02) -> np.ndarray:
    """Samples of a 2 × 2 plate ``thickness`` thick: its two faces lie within the mesher's
    radius of each other, where Co3Ne's faces meet at edges shared by more than two."""
    box = trimesh.creation.box(extents=[2.0, 2.0, thickness])
    return sample_surface(box.vertices, box.faces, n, seed=1)[0]


@pytest.mark.parametrize("shared", [(0, 1), (4, 5)])
def test_two_closed_sheets_crossing_at_an_edge_are_parted_without_a_boundary(shared):
    # two tetrahedra sharing one edge and nothing else: four faces on that edge (the shared
    # edge's ends first or last in the vertex order: the second end's fans are found from
    # the faces as they came, whatever copies the first end got)
    corners = [[0, 0, 0], [1, 0, 0], [0.5, 1, 0.2], [0.5, 0.3, 1], [0.5, -1, 0.2], [0.5, -0.3, -1]]
    order = list(shared) + [i for i in range(6) if i not in shared]
    v = np.empty((6, 3))
    v[order] = np.asarray(corners, dtype=float)
    a, b, c, d, e, g = order
    first = trimesh.Trimesh(v, [[a, b, c], [a, c, d], [a, d, b], [b, d, c]], process=False)
    second = trimesh.Trimesh(v, [[a, b, e], [a, e, g], [a, g, b], [b, g, e]], process=False)
    first.fix_normals()
    second.fix_normals()
    faces = np.concatenate([first.faces, second.faces])
    assert edge_counts(faces).max() == 4
    out_v, out_f, copies = split_fans(v, faces)
    assert copies == 2  # the shared edge's ends, once each
    np.testing.assert_array_equal(out_v[:6], v)
    np.testing.assert_array_equal(out_v[6:], v[sorted(shared)])
    assert edge_counts(out_f).max() == 2 and edge_counts(out_f).min() == 2
    mesh = trimesh.Trimesh(out_v, out_f, process=False)
    assert mesh.is_watertight and mesh.is_winding_consistent
    assert len(mesh.split(only_watertight=False)) == 2


def test_a_fin_on_an_edge_is_dropped_and_the_surface_across_it_kept():
    v = np.array([[0, 0, 0], [1, 0, 0], [0.5, 1, 0], [0.5, -1, 0], [0.5, 0, 1.0]], dtype=float)
    # two faces continuing the plane across the edge 0-1 (opposite directions along it) and
    # a third standing on it
    faces = np.array([[0, 1, 2], [1, 0, 3], [0, 1, 4]])
    kept, dropped = drop_fins(v, faces)
    assert dropped == 1
    assert kept.tolist() == [[0, 1, 2], [1, 0, 3]]
    assert edge_counts(kept).max() <= 2


def test_a_small_hole_is_closed_with_the_orientation_around_it():
    sphere = trimesh.creation.icosphere(subdivisions=2)
    faces = np.asarray(sphere.faces)
    # a hole of six edges: the faces around one vertex
    around = np.flatnonzero((faces == 0).any(axis=1))
    opened = np.delete(faces, around, axis=0)
    assert [len(loop) for loop in boundary_loops(opened)] == [len(around)]
    closed, n = close_holes(sphere.vertices, opened)
    assert n == 1
    mesh = trimesh.Trimesh(sphere.vertices, closed, process=False)
    assert mesh.is_watertight and mesh.is_winding_consistent
    assert mesh.volume > 0  # outward, as the sphere's own faces


def test_a_hole_larger_than_the_bound_stays_open():
    sphere = trimesh.creation.icosphere(subdivisions=2)
    faces = np.asarray(sphere.faces)
    cap = np.flatnonzero(sphere.vertices[faces].mean(axis=1)[:, 2] > 0.5)
    opened = np.delete(faces, cap, axis=0)
    (loop,) = boundary_loops(opened)
    same, n = close_holes(sphere.vertices, opened, hole_edges=len(loop) - 1)
    assert n == 0 and np.array_equal(same, opened)
    closed, n = close_holes(sphere.vertices, opened, hole_edges=len(loop))
    assert n == 1 and trimesh.Trimesh(sphere.vertices, closed, process=False).is_watertight


def test_a_loop_through_a_vertex_twice_is_split_there():
    sphere = trimesh.creation.icosphere(subdivisions=2)
    faces = np.asarray(sphere.faces)
    # two faces sharing vertex 0 and no edge: one boundary walk through vertex 0 twice
    at0 = np.flatnonzero((faces == 0).any(axis=1))
    first = at0[0]
    apart = next(i for i in at0[1:] if len(set(faces[i]) & set(faces[first])) == 1)
    loops = boundary_loops(np.delete(faces, [first, apart], axis=0))
    assert sorted(len(loop) for loop in loops) == [3, 3]
    assert all(0 in loop for loop in loops)


def test_the_repair_leaves_every_edge_with_two_faces_at_most_and_keeps_the_vertices():
    pts = thin_plate(2000)
    plain = reconstruct(pts, manifold=False)
    assert edge_counts(plain.faces).max() > 2  # the plate's faces meet at crowded edges
    fixed = reconstruct(pts)
    assert edge_counts(fixed.faces).max() <= 2
    info = fixed.params["manifold"]
    assert plain.params["manifold"] is False
    assert info["split_vertices"] + info["dropped_faces"] > 0
    # the points stay the first vertices; the copies sit on points
    n = len(plain.vertices)
    np.testing.assert_array_equal(fixed.vertices[:n], plain.vertices)
    assert len(fixed.vertices) == n + info["split_vertices"]
    copies = fixed.vertices[n:]
    assert all((np.abs(plain.vertices - c).sum(axis=1) == 0).any() for c in copies)
    assert len(fixed.faces) == len(plain.faces) - info["dropped_faces"] + info["added_faces"]
    v, faces, again = make_manifold(fixed.vertices, fixed.faces)
    assert again["split_vertices"] == again["dropped_faces"] == 0
    assert len(v) == len(fixed.vertices)
    assert len(faces) == len(fixed.faces) + again["added_faces"]


def test_the_pipeline_switch_and_its_record():
    pts = thin_plate()
    on = simplify(pts, SimplifyParams(points=800, method="random", mesh=True))
    off = simplify(pts, SimplifyParams(points=800, method="random", mesh=True, manifold="off"))
    np.testing.assert_array_equal(on.points, off.points)
    assert edge_counts(off.faces).max() > 2 and edge_counts(on.faces).max() <= 2
    assert off.meta["mesh"]["manifold"] is False
    repair = on.meta["mesh"]["manifold"]
    assert repair["split_vertices"] + repair["dropped_faces"] > 0
    np.testing.assert_array_equal(on.mesh_vertices[: len(on.points)], on.points)
    with pytest.raises(ParameterError, match="manifold must be"):
        SimplifyParams(points=10, manifold="auto").check()


def test_cli_manifold_switch(tmp_path):
    from pcsnet.cli import main
    from pcsnet.io import read_mesh

    src = tmp_path / "plate.ply"
    pcsnet.write(src, thin_plate())
    cloud = pcsnet.read(src).points
    for setting in ("on", "off"):
        out, mesh = tmp_path / f"{setting}.ply", tmp_path / f"{setting}-mesh.ply"
        argv = ["simplify", str(src), "-o", str(out), "--points", "800", "--method", "random"]
        assert main([*argv, "--mesh", str(mesh), "--manifold", setting, "--quiet"]) == 0
        want = simplify(
            cloud, SimplifyParams(points=800, method="random", mesh=True, manifold=setting)
        )
        np.testing.assert_array_equal(read_mesh(mesh)[1], want.faces)
    assert edge_counts(read_mesh(tmp_path / "on-mesh.ply")[1]).max() <= 2
    assert edge_counts(read_mesh(tmp_path / "off-mesh.ply")[1]).max() > 2
