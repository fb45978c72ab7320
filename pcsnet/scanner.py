"""A virtual range scanner: scan-like point clouds of a triangle mesh.

Real scans differ from i.i.d. surface samples in ways a simplifier must survive: parts no
view sees (occlusion holes), density that falls with range and with the grazing angle,
noise along the line of sight that grows with range, and views that do not register
exactly. :func:`scan` makes all of them from a mesh: ``views`` pinhole cameras on a ring
around the object (azimuths evenly spread and jittered, elevations drawn in
[``-15°``, ``45°``], so the underside stays partly unseen), each casting a square grid of
rays (open3d's ``RaycastingScene``); a hit is kept with probability |cos θ| (θ the angle
between ray and surface normal; none beyond ``max_grazing``), moved along its ray by
Gaussian noise of std ``noise`` · (range / nominal range)², and every view's points are
moved by a small rigid offset (rotation about the object's centre, translation). The
merged cloud is brought to exactly ``n_points`` by a random subset, the ray grid being
sized beforehand so that enough hits come back. Deterministic for a given ``seed``.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

from pcsnet.errors import DependencyError
from pcsnet.sampling import as_points, unit_sphere_frame


@dataclass(frozen=True)
class ScanParams:
    """Settings of :func:`scan`; lengths are fractions of the mesh's bounding-sphere
    radius."""

    views: int = 6
    distance: float = 3.0  # camera distance from the centre
    noise: float = 0.005  # std along the ray at the nominal range
    noise_growth: float = 2.0  # noise std ∝ (range / distance) ** noise_growth
    max_grazing: float = 80.0  # degrees: no return beyond this angle to the normal
    registration: float = 0.002  # std of each view's translation; rotation std in radians
    elevation: tuple[float, float] = (-15.0, 45.0)  # degrees, range of view elevations

    def as_dict(self) -> dict:
        return asdict(self)


def _rotation(axis: np.ndarray, angle: float) -> np.ndarray:
    """Rodrigues' rotation matrix ``(3, 3)`` about the unit ``axis`` by ``angle`` radians."""
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + math.sin(angle) * k + (1 - math.cos(angle)) * (k @ k)


def _cameras(params: ScanParams, rng: np.random.Generator) -> np.ndarray:
    """Camera positions ``(views, 3)`` at ``distance`` on the unit sphere's frame."""
    az = (np.arange(params.views) + rng.uniform(-0.3, 0.3, params.views)) / params.views
    az = 2 * math.pi * (az + rng.random())
    lo, hi = np.radians(params.elevation)
    el = rng.uniform(lo, hi, params.views)
    return params.distance * np.column_stack(
        [np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)]
    )


def _rays(eye: np.ndarray, width: int, half_fov: float) -> np.ndarray:
    """A square grid ``(width², 6)`` of rays (origin, unit direction) from ``eye`` towards
    the origin, spanning ``half_fov`` radians either side of the axis."""
    forward = -eye / np.linalg.norm(eye)
    up = np.array([0.0, 0.0, 1.0]) if abs(forward[2]) < 0.99 else np.array([1.0, 0.0, 0.0])
    right = np.cross(forward, up)
    right /= np.linalg.norm(right)
    up = np.cross(right, forward)
    s = np.tan(half_fov) * np.linspace(-1.0, 1.0, width)
    gx, gy = np.meshgrid(s, s)
    d = forward + gx.reshape(-1, 1) * right + gy.reshape(-1, 1) * up
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return np.column_stack([np.broadcast_to(eye, d.shape), d])


def _cast(scene, cameras, width, half_fov, params, rng):
    """Hits of every view: list of ``(points (H, 3), ranges (H,))`` after the grazing
    drop-out, noise and registration offset."""
    import open3d as o3d

    out = []
    for eye in cameras:
        rays = _rays(eye, width, half_fov)
        hit = scene.cast_rays(o3d.core.Tensor(rays.astype(np.float32)))
        t = hit["t_hit"].numpy().astype(np.float64)
        normal = hit["primitive_normals"].numpy().astype(np.float64)
        ok = np.isfinite(t)
        rays, t, normal = rays[ok], t[ok], normal[ok]
        cos = np.abs((rays[:, 3:] * normal).sum(axis=1))
        keep = (cos >= math.cos(math.radians(params.max_grazing))) & (rng.random(len(cos)) < cos)
        rays, t = rays[keep], t[keep]
        sd = params.noise * (t / params.distance) ** params.noise_growth
        t = t + rng.normal(0.0, 1.0, len(t)) * sd
        pts = rays[:, :3] + t[:, None] * rays[:, 3:]
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        rot = _rotation(axis, rng.normal(0.0, params.registration))
        pts = pts @ rot.T + rng.normal(0.0, params.registration, 3)
        out.append((pts, t))
    return out


def scan(
    vertices: np.ndarray,
    faces: np.ndarray,
    n_points: int,
    params: ScanParams | None = None,
    seed: int = 0,
) -> tuple[np.ndarray, dict]:
    """A scan-like cloud ``(n_points, 3) float64`` of the mesh ``vertices : (V, 3)``,
    ``faces : (F, 3) int``, in the mesh's frame, and its metadata (the settings, the points
    each view returned, the ray grid). Raises ValueError when the views see fewer than
    ``n_points`` points even at the finest grid tried."""
    p = params or ScanParams()
    v = as_points(vertices, "vertices")
    f = np.asarray(faces, dtype=np.int64)
    if f.ndim != 2 or f.shape[1] != 3 or len(f) == 0:
        raise ValueError(f"faces must have shape (F, 3) with F >= 1, got {f.shape}")
    if n_points < 1 or p.views < 1:
        raise ValueError(f"need n_points >= 1 and views >= 1, got {n_points}, {p.views}")
    try:
        import open3d as o3d
    except (ImportError, OSError) as err:
        raise DependencyError(f"the scanner needs open3d ({err}): pip install open3d-cpu") from None
    frame = unit_sphere_frame(v)
    unit = frame.forward(v)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(
        o3d.core.Tensor(unit.astype(np.float32)), o3d.core.Tensor(f.astype(np.uint32))
    )
    rng = np.random.default_rng(seed)
    cameras = _cameras(p, rng)
    half_fov = 1.05 * math.asin(min(1.0, 1.0 / p.distance))
    width = 128
    for _ in range(4):  # grow the grid until the views return enough points
        state = rng.bit_generator.state
        views = _cast(scene, cameras, width, half_fov, p, rng)
        total = sum(len(pts) for pts, _ in views)
        if total >= 1.1 * n_points:
            break
        rng.bit_generator.state = state  # the next grid draws the same offsets
        width = int(math.ceil(width * math.sqrt(1.3 * n_points / max(total, 1))))
    if total < n_points:
        raise ValueError(f"the {p.views} views saw {total} points, fewer than {n_points}")
    cloud = np.concatenate([pts for pts, _ in views])
    cloud = cloud[np.sort(rng.choice(len(cloud), size=n_points, replace=False))]
    meta = {
        **p.as_dict(),
        "seed": seed,
        "ray_grid": width,
        "view_points": [int(len(pts)) for pts, _ in views],
        "cameras": (frame.inverse(cameras)).tolist(),
    }
    return frame.inverse(cloud), meta
