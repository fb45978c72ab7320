"""Training patches: mesh → unit sphere → random surface samples → FPS seeds + Voronoi cells
(``patching = "adaptive"``: saliency-weighted Poisson-disk seeds + weighted Voronoi cells,
paper section 3.4) → n random points per cell, stored clean in each patch frame and cached
as npz.

Noise and rotation are added on the fly (``augment``), so the cache holds clean targets only.
Scan-like patches (``scan_patches_per_mesh``) are the exception: cut from a virtual range scan
of the mesh (:mod:`pcsnet.scanner`), they are stored as (noisy input, clean target) pairs
(:func:`build_scan_patches`) and only rotated on the fly (:func:`augment_pairs`).
"""

from __future__ import annotations

import csv
import hashlib
import json
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from pcsnet.adaptive import RADIUS_LAW, adaptive_cells, adaptive_seeds
from pcsnet.patches import (
    canonical_rotations,
    cells,
    extract_patches,
    fps_seeds,
    pick_fixed,
    voronoi_assign,
)
from pcsnet.saliency import coarse_saliency, saliency
from pcsnet.sampling import sample_surface, unit_sphere_frame

DATA_DIR = Path(__file__).resolve().parents[1] / ".." / "shared" / "data"
CACHE_VERSION = 2
SCAN_CACHE_VERSION = 2  # the scan-like patches' own: 2 drops the cells of a few stray points


@dataclass
class DataConfig:
    """How patches are cut; every field enters the cache key."""

    data_dir: str = str(DATA_DIR)
    points_per_mesh: int = 150_000
    patches_per_mesh: int = 235  # ceil(15K / m) at m = 64: 10% simplification
    n: int = 512
    with_saliency: bool = False
    max_meshes: int | None = None  # for quick runs
    synthetic: bool = False  # smoke runs: sphere/torus/box made in code, no shared data
    seed: int = 0
    val_patches_per_mesh: int = 24
    noise_max: float = 0.02  # input-only Gaussian noise std, in units of the mesh radius
    val_noise: float = 0.01
    # "fps": FPS seeds + Voronoi cells; "adaptive": seeds by saliency-weighted Poisson disk
    # (pcsnet.adaptive, from the geometric ŝ of the clean cloud) + weighted Voronoi cells
    patching: str = "fps"
    # scale of ŝ: 0 computes Eq. 14-15 on the whole cloud (the paper's, at the point spacing);
    # S > 0 on S random points of it (pcsnet.saliency.coarse_saliency), coarse enough to
    # survive the training noise
    saliency_points: int = 0
    # with saliency_points: the mean ŝ over this many independent subsamples
    # (pcsnet.saliency.coarse_saliency's draws)
    saliency_draws: int = 1
    # train split only: this many more patches per mesh cut from a scan-like cloud of it
    # (pcsnet.scanner: six views, occlusion, density and ray noise growing with range, a
    # rigid offset per view), ray noise σ ~ U[0.1, 1] · scan_noise_max per mesh
    scan_patches_per_mesh: int = 0
    scan_noise_max: float = 0.015

    def __post_init__(self) -> None:
        if self.patching not in PATCHINGS:
            raise ValueError(f"data.patching must be one of {PATCHINGS}, got {self.patching!r}")


PATCHINGS = ("fps", "adaptive")
# fields added after the first caches were cut: they enter the cache key only when they
# differ from these values, so that the caches cut before them keep their keys
_KEYED_WHEN_SET = {
    "patching": "fps",
    "saliency_points": 0,
    "saliency_draws": 1,
    "scan_patches_per_mesh": 0,
    "scan_noise_max": 0.015,
}
# a clean sample counts as seen by the scan within this many times the larger of the scan's
# median spacing and its ray noise σ from a scan point: the targets stay where the input is
SEEN_REACH = 3.0


@dataclass
class PatchSet:
    """Clean patches in patch frames plus what is needed to map them back."""

    clean: np.ndarray  # (P, n, 3) float32, patch frame
    scale: np.ndarray  # (P,) float32: patch radius in the mesh's unit-sphere frame
    center: np.ndarray  # (P, 3) float32: patch centre in the mesh's unit-sphere frame
    mesh_id: np.ndarray  # (P,) int32
    saliency: np.ndarray | None = None  # (P, n) float32
    names: list[str] = field(default_factory=list)


def split_files(data_dir: str | Path, split: str) -> list[Path]:
    """Mesh files of one split of the shared manifest, sorted by name."""
    root = Path(data_dir)
    with open(root / "manifest.csv", newline="") as fh:
        rows = [r for r in csv.DictReader(fh) if r["split"] == split and r["kind"] == "mesh"]
    return sorted(root / r["file"] for r in rows)


def split_hash(files: list[Path]) -> str:
    """sha256 over the names and bytes of the files of a split (first 16 hex digits)."""
    h = hashlib.sha256()
    for f in files:
        h.update(f.name.encode())
        h.update(f.read_bytes())
    return h.hexdigest()[:16]


def synthetic_meshes() -> list[tuple[str, np.ndarray, np.ndarray]]:
    """Small shapes made in code for smoke runs and tests."""
    import trimesh

    shapes = [
        ("sphere", trimesh.creation.icosphere(subdivisions=3)),
        ("torus", trimesh.creation.torus(major_radius=1.0, minor_radius=0.35)),
        ("box", trimesh.creation.box(extents=(1.0, 0.7, 0.5))),
    ]
    return [(name, np.asarray(m.vertices), np.asarray(m.faces)) for name, m in shapes]


def load_meshes(cfg: DataConfig, split: str) -> list[tuple[str, np.ndarray, np.ndarray]]:
    """(name, vertices, faces) of the split, or the synthetic shapes."""
    import trimesh

    if cfg.synthetic:
        return synthetic_meshes()
    files = split_files(cfg.data_dir, split)
    if cfg.max_meshes:
        files = files[: cfg.max_meshes]
    out = []
    for f in files:
        mesh = trimesh.load(f, process=False, force="mesh")
        out.append((f.stem, np.asarray(mesh.vertices, np.float64), np.asarray(mesh.faces)))
    return out


def mesh_patches(
    vertices: np.ndarray, faces: np.ndarray, cfg: DataConfig, n_patches: int, seed: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray | None]:
    """Clean patches of one mesh in the mesh's unit-sphere frame.

    Returns clean ``(K, n, 3)`` in patch frames, scales ``(K,)``, centres ``(K, 3)`` and the
    smoothed saliency of the patch points ``(K, n)`` (computed on the whole cloud before
    cutting, so borders see the same values) when ``cfg.with_saliency``. Adaptive patching
    places about ``cfg.patches_per_mesh`` seeds (a few more or fewer, see
    :func:`pcsnet.adaptive.adaptive_seeds`), so K may differ slightly from ``n_patches``.
    """
    frame = unit_sphere_frame(vertices)
    v = frame.forward(vertices)
    pts, _ = sample_surface(v, faces, cfg.points_per_mesh, seed)
    adaptive = cfg.patching == "adaptive"
    sal = None
    if cfg.with_saliency or adaptive:
        sal = (
            coarse_saliency(pts, cfg.saliency_points, seed=seed, draws=cfg.saliency_draws)
            if cfg.saliency_points
            else saliency(pts)
        )
    if adaptive:
        seeds, radii = adaptive_seeds(pts, sal, cfg.patches_per_mesh, seed)
        labels = adaptive_cells(pts, pts[seeds], radii)
    else:
        seeds = fps_seeds(pts, cfg.patches_per_mesh, seed)
        labels = voronoi_assign(pts, pts[seeds])
    if not cfg.with_saliency:
        sal = None
    batch, frames, index = extract_patches(pts, pts[seeds], labels, cfg.n, seed)
    keep = np.random.default_rng(seed).permutation(len(seeds))[:n_patches]
    scale = np.array([frames[i].scale for i in keep], dtype=np.float32)
    center = np.array([frames[i].center for i in keep], dtype=np.float32)
    s = sal[index[keep]].astype(np.float32) if sal is not None else None
    return batch[keep], scale, center, s


def cache_key(cfg: DataConfig, split: str, files_hash: str, scan: bool = False) -> str:
    """Hash of the data and of every field that changes the patches (``scan``: the
    scan-like patches'; the i.i.d. patches' key leaves their fields out)."""
    fields = {
        k: v
        for k, v in asdict(cfg).items()
        if (k not in _KEYED_WHEN_SET or _KEYED_WHEN_SET[k] != v)
        and (scan or not k.startswith("scan_"))
    }
    entry = {"cfg": fields, "split": split, "data": files_hash, "v": CACHE_VERSION}
    if scan:
        entry["scan_v"] = SCAN_CACHE_VERSION
    if cfg.patching == "adaptive":
        entry["radius_law"] = RADIUS_LAW
    blob = json.dumps(entry, sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def build_patches(cfg: DataConfig, split: str, cache_dir: Path, progress=None) -> PatchSet:
    """All patches of a split, read from the npz cache when its key matches."""
    files_hash = "synthetic" if cfg.synthetic else split_hash(split_files(cfg.data_dir, split))
    key = cache_key(cfg, split, files_hash)
    path = Path(cache_dir) / f"{split}-{key}.npz"
    if path.is_file():
        z = np.load(path, allow_pickle=False)
        return PatchSet(
            clean=z["clean"],
            scale=z["scale"],
            center=z["center"],
            mesh_id=z["mesh_id"],
            saliency=z["saliency"] if "saliency" in z.files else None,
            names=[str(x) for x in z["names"]],
        )
    meshes = load_meshes(cfg, split)
    per_mesh = cfg.patches_per_mesh if split == "train" else cfg.val_patches_per_mesh
    parts = []
    for i, (name, v, f) in enumerate(meshes):
        parts.append(mesh_patches(v, f, cfg, per_mesh, cfg.seed + 1000 * i + (split != "train")))
        if progress:
            progress(i + 1, len(meshes), name)
    ps = PatchSet(
        clean=np.concatenate([p[0] for p in parts]),
        scale=np.concatenate([p[1] for p in parts]),
        center=np.concatenate([p[2] for p in parts]),
        mesh_id=np.concatenate([np.full(len(p[0]), i, np.int32) for i, p in enumerate(parts)]),
        saliency=np.concatenate([p[3] for p in parts]) if cfg.with_saliency else None,
        names=[m[0] for m in meshes],
    )
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp.npz")
    arrays = dict(
        clean=ps.clean,
        scale=ps.scale,
        center=ps.center,
        mesh_id=ps.mesh_id,
        names=np.array(ps.names),
    )
    if ps.saliency is not None:
        arrays["saliency"] = ps.saliency
    np.savez(tmp, **arrays)
    tmp.replace(path)
    return ps


@dataclass
class ScanPatchSet:
    """Scan-like patches as stored pairs, both in the noisy patch's frame."""

    noisy: np.ndarray  # (P, n, 3) float32: the scan's points of the cell
    clean: np.ndarray  # (P, n, 3) float32: the mesh's clean samples of the cell it saw
    scale: np.ndarray  # (P,) float32: patch radius in the mesh's unit-sphere frame
    mesh_id: np.ndarray  # (P,) int32


def mesh_scan_patches(
    vertices: np.ndarray, faces: np.ndarray, cfg: DataConfig, n_patches: int, seed: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Scan-like (noisy, clean) patch pairs of one mesh: ``(K, n, 3)`` each and scales
    ``(K,)``, K ≤ ``n_patches``. The mesh in its unit sphere is scanned
    (:func:`pcsnet.scanner.scan`, ray noise drawn per mesh) to ``cfg.points_per_mesh``
    points; ``cfg.patches_per_mesh`` FPS seeds and Voronoi cells of the scan give the inputs
    (as at inference), ``n_patches`` of them drawn at random; the
    targets are clean surface samples in the same cells, only those within
    :data:`SEEN_REACH` of the scan (a cell at an occlusion edge does not ask for the part no
    view saw). A cell without such samples, or with fewer than n / 8 scan points, gives no
    patch."""
    from pcsnet.scanner import ScanParams, scan

    frame = unit_sphere_frame(vertices)
    v = frame.forward(vertices)
    rng = np.random.default_rng(seed)
    sigma = float(rng.uniform(0.1, 1.0)) * cfg.scan_noise_max
    cloud = scan(v, faces, cfg.points_per_mesh, ScanParams(noise=sigma), seed=seed)[0]
    clean, _ = sample_surface(v, faces, cfg.points_per_mesh, seed)
    # cells at the i.i.d. patches' scale (cfg.patches_per_mesh seeds), n_patches of them kept
    seeds = fps_seeds(cloud, cfg.patches_per_mesh, seed)
    labels = voronoi_assign(cloud, cloud[seeds])
    noisy, frames, _ = extract_patches(cloud, cloud[seeds], labels, cfg.n, seed)
    chosen = np.sort(rng.permutation(len(seeds))[:n_patches])
    tree = cKDTree(cloud)
    spacing = float(np.median(tree.query(cloud, k=2)[0][:, 1]))
    seen = clean[tree.query(clean, k=1)[0] <= SEEN_REACH * max(spacing, sigma)]
    groups = cells(voronoi_assign(seen, cloud[seeds]).astype(np.int64), len(seeds))
    # a cell of a few stray points (a seed on an outlier of the scan) has no surface to learn
    counts = np.bincount(labels, minlength=len(seeds))
    least = max(1, cfg.n // 8)
    keep, targets = [], []
    for j in chosen:
        fr = frames[j]
        if len(groups[j]) == 0 or counts[j] < least:
            continue
        pts = seen[pick_fixed(groups[j], cfg.n, rng)]
        targets.append(((pts - fr.center) / fr.scale).astype(np.float32))
        keep.append(j)
    scale = np.array([frames[j].scale for j in keep], dtype=np.float32)
    return noisy[keep], np.stack(targets), scale


def build_scan_patches(cfg: DataConfig, cache_dir: Path, progress=None) -> ScanPatchSet | None:
    """The train split's scan-like patches (``cfg.scan_patches_per_mesh`` a mesh), read from
    the npz cache when its key matches; None when the config asks for none."""
    if cfg.scan_patches_per_mesh <= 0:
        return None
    files_hash = "synthetic" if cfg.synthetic else split_hash(split_files(cfg.data_dir, "train"))
    path = Path(cache_dir) / f"scan-train-{cache_key(cfg, 'train', files_hash, scan=True)}.npz"
    if path.is_file():
        z = np.load(path, allow_pickle=False)
        return ScanPatchSet(z["noisy"], z["clean"], z["scale"], z["mesh_id"])
    parts = []
    meshes = load_meshes(cfg, "train")
    for i, (name, v, f) in enumerate(meshes):
        seed = cfg.seed + 7 + 1000 * i
        parts.append(mesh_scan_patches(v, f, cfg, cfg.scan_patches_per_mesh, seed))
        if progress:
            progress(i + 1, len(meshes), f"{name} (scan)")
    ps = ScanPatchSet(
        noisy=np.concatenate([p[0] for p in parts]),
        clean=np.concatenate([p[1] for p in parts]),
        scale=np.concatenate([p[2] for p in parts]),
        mesh_id=np.concatenate([np.full(len(p[0]), i, np.int32) for i, p in enumerate(parts)]),
    )
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp.npz")
    np.savez(tmp, noisy=ps.noisy, clean=ps.clean, scale=ps.scale, mesh_id=ps.mesh_id)
    tmp.replace(path)
    return ps


def random_rotations(count: int, rng: np.random.Generator) -> np.ndarray:
    """``(count, 3, 3)`` uniformly random rotation matrices (QR of Gaussian matrices)."""
    q, r = np.linalg.qr(rng.normal(size=(count, 3, 3)))
    q = q * np.sign(np.diagonal(r, axis1=1, axis2=2))[:, None, :]
    det = np.linalg.det(q)
    q[det < 0, :, 0] *= -1
    return q


def augment(
    clean: np.ndarray,
    scale: np.ndarray,
    noise_max: float,
    rng: np.random.Generator,
    canonical: bool = False,
) -> tuple[np.ndarray, np.ndarray]:
    """Noisy input and clean target for a batch of patches ``clean : (B, n, 3)``.

    Each patch gets one random rotation (both sides) and Gaussian noise of std drawn from
    U[0, noise_max] in the mesh's unit-sphere frame (so divided by the patch ``scale``), on
    the input only. With ``canonical`` both sides are then turned into the principal frame of
    the noisy input (what inference sees), followed by a random turn about its normal and a
    random half-turn that flips the normal (the axes' signs are arbitrary). Returns
    ``(noisy, target)`` float32.
    """
    b = len(clean)
    rot = random_rotations(b, rng)
    target = np.einsum("bij,bnj->bni", rot, clean)
    sigma = rng.uniform(0.0, noise_max, size=b) / np.maximum(scale, 1e-9)
    noisy = target + rng.normal(size=target.shape) * sigma[:, None, None]
    if canonical:
        noisy, target = _canonical(noisy, target, rng)
    return noisy.astype(np.float32), target.astype(np.float32)


def augment_pairs(
    noisy: np.ndarray, clean: np.ndarray, rng: np.random.Generator, canonical: bool = False
) -> tuple[np.ndarray, np.ndarray]:
    """:func:`augment` for stored (noisy, clean) pairs ``(B, n, 3)`` each (scan-like
    patches): one random rotation of both, no noise added, then the same canonical frame
    of the noisy side. Returns ``(noisy, target)`` float32."""
    rot = random_rotations(len(noisy), rng)
    x = np.einsum("bij,bnj->bni", rot, noisy)
    target = np.einsum("bij,bnj->bni", rot, clean)
    if canonical:
        x, target = _canonical(x, target, rng)
    return x.astype(np.float32), target.astype(np.float32)


def _canonical(noisy: np.ndarray, target: np.ndarray, rng: np.random.Generator):
    """Both sides turned into the principal frame of ``noisy`` (what inference sees), then a
    random turn about its normal and a random half-turn that flips the normal."""
    b = len(noisy)
    frame = canonical_rotations(noisy).astype(np.float64)
    angle = rng.uniform(0.0, 2 * np.pi, size=b)
    c, s_ = np.cos(angle), np.sin(angle)
    turn = np.zeros((b, 3, 3))
    turn[:, 0, 0], turn[:, 0, 1], turn[:, 1, 0], turn[:, 1, 1] = c, -s_, s_, c
    turn[:, 2, 2] = 1.0
    flip = rng.random(b) < 0.5  # half-turn about x: y → −y, z → −z
    turn[flip, :, 1:] *= -1
    frame = frame @ turn
    noisy = np.einsum("bni,bij->bnj", noisy, frame)
    target = np.einsum("bni,bij->bnj", target, frame)
    return noisy, target
