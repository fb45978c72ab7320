"""Tangential relaxation: spacing evens out, points stay on the surface, thin parts stay."""

import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree

import pcsnet.relax as relax_module
from pcsnet.relax import relax
from pcsnet.sampling import sample_surface, spacing_cv


@pytest.fixture(scope="module")
def sphere_cloud():
    mesh = trimesh.creation.icosphere(subdivisions=5)
    pts = sample_surface(mesh.vertices, mesh.faces, 4000, seed=0)[0]  # i.i.d.: CV ~0.5
    return pts


def test_relax_evens_spacing_and_stays_on_the_surface(sphere_cloud):
    out = relax(sphere_cloud, iterations=15, step=0.5)
    assert out.shape == sphere_cloud.shape
    assert spacing_cv(out) < 0.6 * spacing_cv(sphere_cloud)
    # on the unit sphere: the radius stays 1 to within a fraction of the spacing (the local
    # planes sit a little inside a curved surface: the sagitta of their support)
    spacing = np.median(cKDTree(sphere_cloud).query(sphere_cloud, k=2)[0][:, 1])
    off = np.abs(np.linalg.norm(out, axis=1) - 1.0)
    assert off.max() < 0.3 * spacing and np.median(off) < 0.1 * spacing
    # no point moves more than max_shift spacings (1 by default)
    assert np.linalg.norm(out - sphere_cloud, axis=1).max() <= 1.0 * spacing * 1.01 + 1e-12
    np.testing.assert_array_equal(out, relax(sphere_cloud, iterations=15, step=0.5))


def test_relax_keeps_the_asked_density():
    rng = np.random.default_rng(1)
    plane = np.c_[rng.random((4000, 2)), np.zeros(4000)]
    left = plane[:, 0] < 0.5
    dense = np.concatenate([plane[left], plane[~left][::4]])  # 4x denser on the left
    scale = np.where(dense[:, 0] < 0.5, 0.5, 1.0)
    out = relax(dense, iterations=10, scale=scale)
    assert np.abs(out[:, 2]).max() < 1e-9  # stays in the plane
    spacing = cKDTree(out).query(out, k=2)[0][:, 1]
    inner = (out[:, 0] > 0.05) & (out[:, 0] < 0.95) & (out[:, 1] > 0.05) & (out[:, 1] < 0.95)
    sl = spacing[inner & (out[:, 0] < 0.4)].mean()
    sr = spacing[inner & (out[:, 0] > 0.6)].mean()
    assert 1.5 < sr / sl < 2.5  # still about half the spacing on the dense side
    # without the scale the relaxation does not keep a 4:1 density on purpose either way;
    # what it must keep is the point count and determinism
    assert len(relax(dense, iterations=3)) == len(dense)


def test_relax_edge_cases(sphere_cloud):
    np.testing.assert_array_equal(relax(sphere_cloud, iterations=0), sphere_cloud)
    tiny = sphere_cloud[:5]
    np.testing.assert_array_equal(relax(tiny, iterations=5), tiny)
    with pytest.raises(ValueError, match="iterations"):
        relax(sphere_cloud, iterations=-1)
    with pytest.raises(ValueError, match="scale"):
        relax(sphere_cloud, scale=np.zeros(len(sphere_cloud)))


def test_relax_works_as_well_far_from_the_origin(sphere_cloud):
    # the loop runs in float32 about the cloud's centre: a cloud a million units away and a
    # thousand times larger is relaxed the same, to within float32 chaos
    near = relax(sphere_cloud, iterations=15, step=0.5)
    far = relax(sphere_cloud * 1000.0 + 1e6, iterations=15, step=0.5)
    assert spacing_cv((far - 1e6) / 1000.0) == pytest.approx(spacing_cv(near), rel=0.02)
    off = np.abs(np.linalg.norm((far - 1e6) / 1000.0, axis=1) - 1.0)
    spacing = np.median(cKDTree(sphere_cloud).query(sphere_cloud, k=2)[0][:, 1])
    assert off.max() < 0.3 * spacing


def test_relax_result_does_not_depend_on_the_worker_count():
    mesh = trimesh.creation.icosphere(subdivisions=5)
    pts = sample_surface(mesh.vertices, mesh.faces, 9000, seed=1)[0]  # two row blocks of 4500
    scale = np.random.default_rng(2).uniform(0.7, 1.4, len(pts))
    for sc in (None, scale):
        one = relax(pts, iterations=4, scale=sc, workers=1)
        np.testing.assert_array_equal(one, relax(pts, iterations=4, scale=sc, workers=2))
        np.testing.assert_array_equal(one, relax(pts, iterations=4, scale=sc, workers=3))
        assert not np.array_equal(one, pts)


def test_relax_holds_rim_points_inside_the_input():
    """On the fits of an open patch of input (a paraboloid over the unit disk), the points at
    the rim are not pushed past it; inside, the spacing still evens out."""
    from pcsnet.project import fit_at

    rng = np.random.default_rng(3)

    def patch(n):
        r, t = np.sqrt(rng.random(n)), rng.random(n) * 2 * np.pi
        x, y = r * np.cos(t), r * np.sin(t)
        return np.c_[x, y, 0.3 * (x * x + y * y)]

    surface, start = patch(30000), patch(2000)
    fits = fit_at(start, surface, 48)
    moved = fits.apply(start)
    spacing = np.median(cKDTree(moved).query(moved, k=2)[0][:, 1])
    free = relax(moved, iterations=30, surfaces=fits.surfaces(), edge=None)
    held = relax(moved, iterations=30, surfaces=fits.surfaces())

    def outside(p):  # how far past the disk's rim, in spacings
        return np.maximum(np.hypot(p[:, 0], p[:, 1]) - 1.0, 0.0) / spacing

    assert outside(moved).max() == 0.0
    assert outside(free).max() > 0.5  # the one-sided push carries rim points out
    assert outside(held).max() < 0.5 * outside(free).max()
    assert (outside(held) > 0.1).sum() < 0.25 * (outside(free) > 0.1).sum()
    inner = np.hypot(moved[:, 0], moved[:, 1]) < 0.8
    cv = [spacing_cv(p[inner]) for p in (moved, free, held)]
    assert cv[2] < 0.7 * cv[0] and cv[2] < 1.1 * cv[1]
    # without the input's fits there is no hold
    np.testing.assert_array_equal(relax(moved, iterations=5), relax(moved, iterations=5, edge=None))


def test_relax_step_follows_the_measured_noise():
    """The step ramps from STEP on a clean surface to NOISY_STEP on a noisy one, monotonic,
    and the pipeline picks it from the projection's estimate of its own input: a clean
    sphere gets STEP, the same sphere with 2% noise NOISY_STEP, a fixed ``relax_step`` wins;
    adaptive mode keeps STEP."""
    from pcsnet.pipeline import SimplifyParams, simplify
    from pcsnet.relax import NOISY_RATIO, NOISY_STEP, STEP, step_for_noise

    assert step_for_noise(0.0) == STEP == step_for_noise(NOISY_RATIO[0])
    assert step_for_noise(NOISY_RATIO[1]) == NOISY_STEP == step_for_noise(1.0)
    ramp = [step_for_noise(r) for r in np.linspace(0.0, 0.3, 31)]
    assert np.all(np.diff(ramp) >= 0)
    mid = step_for_noise(sum(NOISY_RATIO) / 2)
    assert STEP < mid < NOISY_STEP
    rng = np.random.default_rng(4)
    clean = rng.normal(size=(20000, 3))
    clean /= np.linalg.norm(clean, axis=1, keepdims=True)
    noisy = clean + rng.normal(0.0, 0.02, clean.shape)
    steps = {}
    for name, cloud in (("clean", clean), ("noisy", noisy)):
        steps[name] = simplify(cloud, SimplifyParams(points=2000)).meta["relax_step"]
    assert steps == {"clean": STEP, "noisy": NOISY_STEP}
    fixed = simplify(noisy, SimplifyParams(points=2000, relax_step=0.4)).meta["relax_step"]
    assert fixed == 0.4
    adaptive = simplify(noisy, SimplifyParams(points=2000, mode="adaptive"))
    assert adaptive.meta["relax_step"] == STEP


def test_relax_takes_a_travel_limit_per_point(sphere_cloud):
    spacing = np.median(cKDTree(sphere_cloud).query(sphere_cloud, k=2)[0][:, 1])
    cap = np.where(sphere_cloud[:, 2] > 0, 0.0, 1.0)  # the upper half may not move
    out = relax(sphere_cloud, iterations=10, step=0.5, max_shift=cap)
    moved = np.linalg.norm(out - sphere_cloud, axis=1)
    assert moved[cap == 0].max() < 1e-5 * spacing  # float32 steps: rounding only
    assert np.median(moved[cap == 1]) > 0.05 * spacing
    assert moved.max() <= spacing * 1.01
    # one limit for all equals the number
    np.testing.assert_array_equal(
        relax(sphere_cloud, iterations=5, step=0.5, max_shift=np.full(len(sphere_cloud), 0.7)),
        relax(sphere_cloud, iterations=5, step=0.5, max_shift=0.7),
    )
    with pytest.raises(ValueError, match="max_shift"):
        relax(sphere_cloud, iterations=2, max_shift=np.ones(3))
    with pytest.raises(ValueError, match="max_shift"):
        relax(sphere_cloud, iterations=2, max_shift=-np.ones(len(sphere_cloud)))


@pytest.mark.skipif(relax_module._NATIVE is None, reason="pcsnet._fits not built")
def test_relax_steps_in_c_give_the_numpy_steps_result(monkeypatch, sphere_cloud):
    """The C steps (offsets, moves, candidate re-ranking) against the NumPy steps, bit for
    bit: on the projection's surfaces with the rim hold (an open hemisphere), with a
    relative spacing and per-point shift limits, and on a lattice, whose equal distances
    tie the re-ranking (those rows are left to NumPy)."""
    from pcsnet.project import project_auto

    rng = np.random.default_rng(5)
    half = sphere_cloud[sphere_cloud[:, 2] > 0]
    noisy = half + rng.normal(0, 0.01, half.shape)
    out, _, fits = project_auto(noisy[::2], noisy, with_fits=True)
    g = np.arange(70) * 0.01
    lattice = np.stack(np.meshgrid(g, g), -1).reshape(-1, 2)
    lattice = np.c_[lattice, 0.002 * np.sin(7 * lattice[:, 0])]
    cases = [
        (out, {"surfaces": fits.surfaces()}),
        (half, {"scale": rng.uniform(0.6, 1.6, len(half)), "edge": None}),
        (half, {"max_shift": rng.uniform(0.2, 1.5, len(half))}),
        (lattice, {"workers": 1}),
    ]
    for pts, kw in cases:
        fast = relax(pts, iterations=12, step=0.45, **kw)
        with monkeypatch.context() as mp:
            mp.setattr(relax_module, "_NATIVE", None)
            slow = relax(pts, iterations=12, step=0.45, **kw)
        np.testing.assert_array_equal(fast, slow, err_msg=str(sorted(kw)))
        assert not np.array_equal(fast, pts)  # the points moved


@pytest.mark.skipif(relax_module._NATIVE is None, reason="pcsnet._fits not built")
def test_relax_c_steps_refuse_bad_rows_and_indices():
    """The C steps check their block and their neighbour indices: a ValueError, never a
    read outside the arrays."""
    native = relax_module._NATIVE
    p = np.zeros((10, 3), dtype=np.float32)
    rel, mins = np.zeros((2, 1), dtype=np.float32), np.zeros(2, dtype=np.float32)
    with pytest.raises(ValueError, match="lo <= hi"):
        native.relax_near(5, 2, 10, 1, p, np.zeros((10, 1), dtype=np.int64), None, rel, mins)
    with pytest.raises(ValueError, match="outside the points"):
        native.relax_near(0, 2, 10, 1, p, np.full((10, 1), 99, dtype=np.int64), None, rel, mins)
    cand, idx = np.full((10, 3), -1, dtype=np.int32), np.zeros((10, 1), dtype=np.int64)
    with pytest.raises(ValueError, match="outside the points"):
        native.relax_refresh(0, 2, 10, 3, 1, p, cand, idx, np.zeros(2, dtype=np.int64))


def test_relax_support_hold_keeps_points_within_their_support():
    """On clean input a fit's support is under a spacing across: with ``support_hold`` h no
    point ends more than h radii of its fit's support from its start, where without it the
    push carries some past the support (there the quadratic is extrapolated)."""
    from pcsnet.project import fit_at

    rng = np.random.default_rng(8)
    v = rng.normal(size=(30000, 3))
    surface = v / np.linalg.norm(v, axis=1, keepdims=True)
    start = surface[rng.choice(len(surface), 3000, replace=False)]
    fits = fit_at(start, surface, 12)
    moved = fits.apply(start)
    free = relax(moved, iterations=30, surfaces=fits.surfaces(), support_hold=None)
    held = relax(moved, iterations=30, surfaces=fits.surfaces(), support_hold=1.0)
    travel = [np.linalg.norm(p - moved, axis=1) / fits.reach for p in (free, held)]
    assert (travel[0] > 1.0).mean() > 0.01
    assert travel[1].max() <= 1.0 + 1e-4  # float32 steps
    assert spacing_cv(held) < 0.7 * spacing_cv(moved)  # it still evens the spacing


def test_refit_puts_the_points_at_a_thin_parts_end_back_on_the_surface():
    """A clean cone: the relaxation pushes the points near its tip along their fits past
    the tip; the support hold and the refit keep them on the surface (default), without
    them the mean distance to the cone is much larger, at the tip most."""
    from pcsnet.metrics import point_to_surface_distances
    from pcsnet.pipeline import SimplifyParams, simplify

    cone = trimesh.creation.cone(radius=0.05, height=1.0, sections=64)
    v, f = np.asarray(cone.vertices), np.asarray(cone.faces)
    cloud = sample_surface(v, f, 30000, seed=0)[0]
    res = {}
    for name, kw in (("default", {}), ("off", {"support_hold": 0.0, "refit": False})):
        res[name] = simplify(cloud, SimplifyParams(points=3000, **kw))
    dist = {k: point_to_surface_distances(r.points, v, f) for k, r in res.items()}
    tip = {k: r.points[:, 2] > 0.8 for k, r in res.items()}
    assert dist["default"].mean() < 0.75 * dist["off"].mean()
    assert dist["default"][tip["default"]].mean() < 0.75 * dist["off"][tip["off"]].mean()
    assert res["default"].meta["refit"]["moved"] > 0
    assert res["off"].meta["refit"] is None
    assert res["default"].meta["support_hold"] == 1.5 and res["off"].meta["support_hold"] == 0
    with pytest.raises(ValueError, match="support_hold"):
        simplify(cloud, SimplifyParams(points=3000, support_hold=-1.0))
