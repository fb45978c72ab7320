"""Hole counting of pcsnet.metrics.mesh_health on meshes made in code."""

from __future__ import annotations

import numpy as np
import trimesh

from pcsnet.metrics import mesh_health


def test_holes_are_boundary_loops():
    sphere = trimesh.creation.icosphere(2)
    assert mesh_health(sphere.vertices, sphere.faces)["holes"] == 0
    # remove the faces around two far-apart vertices: two holes
    far = [0, int(np.argmin(sphere.vertices @ sphere.vertices[0]))]
    keep = ~np.isin(sphere.faces, far).any(axis=1)
    h = mesh_health(sphere.vertices, sphere.faces[keep])
    assert h["holes"] == 2 and h["boundary_edges"] == 10
    # an open strip has one boundary loop
    plane = trimesh.creation.box().faces[:2]
    assert mesh_health(trimesh.creation.box().vertices, plane)["holes"] == 1
