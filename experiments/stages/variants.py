"""Projection/relaxation orderings on the network's merged output, on val meshes.

.venv/bin/python experiments/stages/variants.py --meshes fish giraffe --noise 0 0.01 0.02
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
import time
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

import pcsnet.pipeline as pipeline  # noqa: E402
from pcsnet.bench import manifest_meshes  # noqa: E402
from pcsnet.feature_metrics import (  # noqa: E402
    THIN_SPACINGS,
    nominal_spacing,
    thin_region,
    thin_share,
)
from pcsnet.io import read_mesh  # noqa: E402
from pcsnet.mesh import reconstruct  # noqa: E402
from pcsnet.metrics import evaluate, point_to_face  # noqa: E402
from pcsnet.pipeline import SimplifyParams, _project, _relax, relax_step, simplify  # noqa: E402
from pcsnet.project import fit_average, project_auto  # noqa: E402
from pcsnet.relax import relax  # noqa: E402
from pcsnet.sampling import (
    sample_surface,  # noqa: E402
    unit_sphere_frame,  # noqa: E402
)
from pcsnet.scanner import ScanParams, scan  # noqa: E402

DATA = Path(__file__).resolve().parents[3] / "shared" / "data"
CACHE = Path("/tmp/stage-cache")


def network_output(name, fi, cloud, noise, m, kind="iid"):
    """The network's merged output for ``cloud``, cached under the mesh name, the input
    ``kind`` ("iid" or "scan", :func:`input_clouds`) and the noise."""
    CACHE.mkdir(exist_ok=True)
    f = CACHE / f"{name}-{'' if kind == 'iid' else kind}{noise:g}.npy"
    if f.exists():
        return np.load(f)
    r = simplify(cloud, SimplifyParams(points=m, project="none", relax=0))
    np.save(f, r.points)
    return r.points


VARIANTS = {}


def variant(fn):
    VARIANTS[fn.__name__] = fn
    return fn


@variant
def jetwlop(q, cloud):
    from pcsnet.baselines import jetwlop as run

    key = CACHE / f"jetwlop-{hashlib.sha1(cloud.tobytes()).hexdigest()[:12]}.npy"
    if key.exists():
        return np.load(key)
    out = run(cloud, len(q))
    np.save(key, out)
    return out


@variant
def fps_stage(q, cloud):
    from pcsnet.baselines import fps

    return pg(fps(cloud, len(q)), cloud)


@variant
def net(q, cloud):
    return q


@variant
def proj_relax(q, cloud):
    return relax(project_auto(q, cloud)[0], iterations=30)


@variant
def proj_relax_proj(q, cloud):
    return project_auto(relax(project_auto(q, cloud)[0], iterations=30), cloud)[0]


@variant
def relax_proj(q, cloud):
    return project_auto(relax(q, iterations=30), cloud)[0]


def shipped_projection(q, cloud, blend=True, average="auto"):
    """The pipeline's projection stage: project_auto, then the fit averaging (``average``:
    pcsnet.project.fit_average's setting); the moved points, the record and the fits."""
    out, meta, fits = project_auto(q, cloud, with_fits=True, blend=blend)
    out, meta["fit_average"] = fit_average(out, fits, meta, average)
    return out, meta, fits


def pg(q, cloud):
    return shipped_projection(q, cloud)[0]


def _step(meta):
    """The shipped relaxation step for the projection's noise estimate ``meta``."""
    return relax_step(SimplifyParams(), meta)


@variant
def pgfit_relax(q, cloud):
    """The shipped stages: the projection, then the relaxation on its fits, its step from
    the measured noise."""
    out, meta, fits = shipped_projection(q, cloud)
    return relax(out, iterations=30, step=_step(meta), surfaces=fits.surfaces())


@variant
def pgfit_relax_noaverage(q, cloud):
    """The shipped stages without the projection's fit averaging."""
    out, meta, fits = shipped_projection(q, cloud, average="off")
    return relax(out, iterations=30, step=_step(meta), surfaces=fits.surfaces())


@variant
def pgfit_relax_clean_step(q, cloud):
    """The shipped stages with the clean-input step (0.35) at every noise level."""
    out, _, fits = shipped_projection(q, cloud)
    return relax(out, iterations=30, surfaces=fits.surfaces())


@variant
def smooth_net_pgfit_relax(q, cloud):
    """The network on the input moved onto the projection's fits of itself (as jet smoothing
    moves it), then the shipped stages against the noisy input."""
    smooth = project_auto(cloud, cloud)[0]
    q2 = simplify(smooth, SimplifyParams(points=len(q), project="none", relax=0)).points
    return pgfit_relax(q2, cloud)


@variant
def pgfit_relax_half(q, cloud):
    out, _, fits = project_auto(q, cloud, with_fits=True)
    return relax(out, iterations=30, surfaces=fits.surfaces(), max_shift=0.5)


@variant
def pgfit_relax_free(q, cloud):
    """The shipped stages without the relaxation's rim hold."""
    out, meta, fits = shipped_projection(q, cloud)
    return relax(out, iterations=30, step=_step(meta), surfaces=fits.surfaces(), edge=None)


@variant
def pgfit_relax_noblend(q, cloud):
    """The shipped stages without the projection's blend."""
    out, meta, fits = shipped_projection(q, cloud, blend=False)
    return relax(out, iterations=30, step=_step(meta), surfaces=fits.surfaces())


@variant
def pgfit_relax_pg(q, cloud):
    out, _, fits = project_auto(q, cloud, with_fits=True)
    return pg(relax(out, iterations=30, surfaces=fits.surfaces()), cloud)


@variant
def pg_only(q, cloud):
    return pg(q, cloud)


@variant
def pg_relax(q, cloud):
    return relax(pg(q, cloud), iterations=30)


@variant
def pg_relax_pg(q, cloud):
    return pg(relax(pg(q, cloud), iterations=30), cloud)


@variant
def pg_relax10(q, cloud):
    return relax(pg(q, cloud), iterations=10)


def val_inputs(noises, n=150_000, meshes=()):
    """(mesh file, GT vertices, faces, noisy cloud, σ) for the val meshes (those whose names
    contain one of ``meshes``; all when empty), σ by σ: the clouds of pcsnet.bench.quality."""
    files = [
        (fi, f)
        for fi, f in enumerate(manifest_meshes(DATA, "val"))
        if not meshes or any(s in f.stem for s in meshes)
    ]
    for noise in noises:
        for fi, f in files:
            v, fc = read_mesh(f)
            v = unit_sphere_frame(v).forward(v)
            clean, _ = sample_surface(v, fc, n, seed=fi)
            rng = np.random.default_rng(1000 + fi)
            cloud = clean + rng.normal(0.0, noise, clean.shape) if noise > 0 else clean
            yield f, v, fc, cloud, noise


def remember_input(state: dict) -> None:
    """Wrap pcsnet.pipeline.merge_patches so that every run leaves its unit-sphere input
    cloud in ``state["unit"]`` (for a lab stage that needs the input in or after the
    merge)."""
    merge = pipeline.merge_patches

    def merge_keeping_unit(unit, *args, **kwargs):
        state["unit"] = unit
        return merge(unit, *args, **kwargs)

    pipeline.merge_patches = merge_keeping_unit


def evaluate_thin(points, mesh_vertices, mesh_faces, v, fc, cloud) -> dict:
    """pcsnet.metrics.evaluate of a run's points and mesh against the GT (``v``, ``fc``),
    with the share of the points, and of the input ``cloud``, on parts thinner than
    THIN_SPACINGS output spacings (pcsnet.feature_metrics)."""
    ev = evaluate(points, mesh_vertices, mesh_faces, v, fc, seed=0)
    h = nominal_spacing(v, fc, len(points))
    dense, thin = thin_region(v, fc, THIN_SPACINGS * h, 100_000, 0)
    ev["thin_share"] = float(thin_share(points, dense, thin))
    ev["thin_share_input"] = float(thin_share(cloud, dense, thin))
    return ev


def mesh_row(points, v, fc, keys, **row) -> dict:
    """``row`` with the ``keys`` of pcsnet.metrics.evaluate for ``points`` meshed with
    Co3Ne against the GT (``v``, ``fc``)."""
    mr = reconstruct(points)
    if mr.method != "co3ne":  # a checkout without the built extension meshes otherwise
        raise RuntimeError(f"meshed with {mr.method}, not co3ne: build pcsnet._co3ne first")
    ev = evaluate(points, mr.vertices, mr.faces, v, fc)
    return {**row, **{k: float(ev[k]) for k in keys}}


def input_clouds(noises, scans=(), meshes=(), n=150_000, split="val"):
    """(input kind "iid" or "scan", mesh index, mesh name, GT vertices, faces, cloud, noise)
    for the ``split`` meshes whose names contain one of ``meshes`` (all when empty): per
    mesh, the i.i.d. cloud at each σ of ``noises``, then the scan-like cloud at each noise of
    ``scans``; the clouds of pcsnet.bench.quality."""
    for fi, f in enumerate(manifest_meshes(DATA, split)):
        if meshes and not any(s in f.stem for s in meshes):
            continue
        v, fc = read_mesh(f)
        v = unit_sphere_frame(v).forward(v)
        if noises:
            clean, _ = sample_surface(v, fc, n, seed=fi)
        for noise in noises:
            rng = np.random.default_rng(1000 + fi)
            cloud = clean + rng.normal(0.0, noise, clean.shape) if noise > 0 else clean
            yield "iid", fi, f.stem, v, fc, cloud, noise
        for noise in scans:
            yield (
                "scan",
                fi,
                f.stem,
                v,
                fc,
                scan(v, fc, n, ScanParams(noise=noise), seed=fi)[0],
                noise,
            )


def val_clouds(meshes, noises, n=150_000, m=15000):
    """(mesh name, GT vertices, faces, noisy cloud, σ, the network's merged output) for the
    val meshes whose names contain one of ``meshes`` (all when empty), at each σ of
    ``noises``: the clouds of pcsnet.bench.quality."""
    for _, fi, name, v, fc, cloud, noise in input_clouds(noises, (), meshes, n):
        yield name, v, fc, cloud, noise, network_output(name, fi, cloud, noise, m)


def scan_clouds(noises, n=150_000, m=15000, split="val"):
    """(mesh name, GT vertices, faces, scan-like cloud, noise, the network's merged output)
    for the ``split`` meshes."""
    for _, fi, name, v, fc, cloud, noise in input_clouds((), noises, (), n, split):
        yield name, v, fc, cloud, noise, network_output(name, fi, cloud, noise, m, "scan")


def network_clouds(noises, scans=(), meshes=(), split="val", n=150_000, m=15000):
    """(input kind, mesh name, GT vertices, faces, cloud, noise, the network's merged
    output) for the clouds of :func:`input_clouds`."""
    for kind, fi, name, v, fc, cloud, noise in input_clouds(noises, scans, meshes, n, split):
        yield kind, name, v, fc, cloud, noise, network_output(name, fi, cloud, noise, m, kind)


def cloud_parser(
    out,
    noise=(0.005, 0.01, 0.02),
    scan=(0.005, 0.01),
    split="val",
    cache="/tmp/stage-cache-current",
):
    """An argument parser for a lab run over :func:`network_clouds`: ``--split``,
    ``--meshes``, ``--noise``, ``--scan``, ``--cache`` (the network outputs' cache folder)
    and ``--out`` (the rows' file), with these defaults; :func:`parse_cloud_args` reads it."""
    ap = argparse.ArgumentParser()
    ap.add_argument("--split", default=split)
    ap.add_argument("--meshes", nargs="*", default=[])
    ap.add_argument("--noise", nargs="*", type=float, default=list(noise))
    ap.add_argument("--scan", nargs="*", type=float, default=list(scan))
    ap.add_argument("--cache", default=cache)
    ap.add_argument("--out", default=out)
    return ap


def parse_cloud_args(ap):
    """``ap``'s arguments, with the network outputs' cache set to ``--cache``."""
    global CACHE
    a = ap.parse_args()
    CACHE = Path(a.cache)
    return a


def reference_rows(rows, q, cloud, v, fc, keys, **base):
    """The jetwlop row and the shipped stages' row of the cloud, kept in ``rows``."""
    keep_row(rows, mesh_row(jetwlop(q, cloud), v, fc, keys, **base, method="jetwlop"))
    keep_row(rows, mesh_row(shipped_stages(q, cloud)[0], v, fc, keys, **base, method="shipped"))


def shipped_stages(q, cloud):
    """The shipped projection (with its fit averaging) and relaxation of the merged output
    ``q`` against ``cloud``: the points and the projection's record."""
    params = SimplifyParams(points=len(q))
    out, fits, stage = _project(q, cloud, params)
    meta = stage.meta["project"]
    out, _ = _relax(out, None, None, fits, params, relax_step(params, meta))
    return out, meta


def local_noise(cloud, points=None, k=32, samples=30000, near=64, seed=0):
    """A local noise estimate: the median absolute residual of the noise estimate's fits
    (``k`` neighbours, :func:`pcsnet.project.estimate_noise`) at ``samples`` points of
    ``cloud``; at each of ``points`` (None: the sampled points themselves) σ from the
    median over its ``near`` nearest sampled points, corrected for the fitted coefficients,
    and r the median radius of their fits. Returns (σ, r), one each per point."""
    import pcsnet.project as pj

    rng = np.random.default_rng(seed)
    at = cloud[rng.choice(len(cloud), size=min(samples, len(cloud)), replace=False)]
    dist, idx = pj.surface_tree(cloud).query(at, k=k + 1, workers=-1)
    res = np.median(np.abs(pj._fit(cloud[idx[:, 1:]], np.ones((len(at), k)))[4]), axis=1)
    nn = cKDTree(at).query(at if points is None else points, k=near, workers=-1)[1]
    sigma = 1.4826 * np.median(res[nn], axis=1) * np.sqrt(k / (k - 6))
    return sigma, np.median(dist[:, -1][nn], axis=1)


def val_and_scan_clouds(noises, scans):
    """(input kind "iid" or "scan", then what :func:`val_clouds` and :func:`scan_clouds`
    give) for the val meshes at each i.i.d. σ of ``noises``, then at each scan noise of
    ``scans``."""
    for name, *rest in val_clouds([], noises):
        yield ("iid", name, *rest)
    for name, *rest in scan_clouds(scans):
        yield ("scan", name, *rest)


def keep_row(rows: list, row: dict) -> None:
    """``row`` appended to ``rows`` and printed as one JSON line (the run's progress)."""
    rows.append(row)
    print(json.dumps(row), flush=True)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--meshes", nargs="+")
    ap.add_argument("--noise", nargs="+", type=float, default=[0.0, 0.01, 0.02])
    ap.add_argument("--variants", nargs="+", default=list(VARIANTS))
    ap.add_argument("--mesh", action="store_true")
    ap.add_argument("--out", default="/tmp/stage-variants.json")
    a = ap.parse_args()
    rows = []
    for name_, v, fc, cloud, noise, q in val_clouds(a.meshes, a.noise):
        for name in a.variants:
            t = time.perf_counter()
            out = VARIANTS[name](q, cloud)
            dt = time.perf_counter() - t
            row = {"mesh": name_, "noise": noise, "variant": name, "s": round(dt, 2)}
            row["p2f"] = float(point_to_face(out, v, fc))
            if a.mesh:
                keys = ("chamfer", "hausdorff", "G", "theta_avg", "pct_under_30", "components")
                row.update(mesh_row(out, v, fc, (*keys, "holes")))
            rows.append(row)
            print(json.dumps(row), flush=True)
    Path(a.out).write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
