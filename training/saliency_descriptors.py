"""The saliency network on absolute-scale descriptors, and its training loop.

The network is a per-point MLP ``(B, DESCRIPTOR_COUNT) → (B,)`` on the multi-scale
descriptors of :func:`pcsnet.saliency.descriptors`, computed from the noisy cloud in its
unit-sphere frame. It regresses ``y = log1p(ŝ / s_ref)`` of the coarse geometric saliency ŝ
of the *clean* cloud (Eq. 14-15 on ``saliency_points`` random points, h = 2× their spacing:
adaptive mode's target), with s_ref the median ŝ over the training query points. The
descriptors keep lengths in the cloud's frame: the coarse ŝ is an absolute quantity, and a
patch frame that divides by the patch radius hides it (``models/pcsnet-saliency.md``).

Data: each train mesh, ``draws_per_mesh`` times, 150K surface samples with Gaussian noise of
σ ~ U[0, noise_max] (of the radius), descriptors at the DESCRIPTOR_QUERIES query points and
the clean ŝ there. Validation is the protocol of ``bench/saliency_eval.py`` on the val
meshes (σ = val_noise, the same seeds): the prediction at the query points carried to every
point of the cloud by its nearest query point, Spearman ρ against the clean ŝ of every
point, per mesh and its mean.

Config (TOML): [run] as in training.train (name, steps, batch_size, lr, lr_final,
steps_per_epoch, checkpoint_minutes, seed, threads, out_dir, cache_dir), [data]
(:class:`DescriptorData`), [model] (:class:`DescriptorModel`).
"""

from __future__ import annotations

import hashlib
import json
import time
import tomllib
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
from scipy.spatial import cKDTree
from torch import nn
from tqdm import tqdm

from pcsnet.io import read_mesh
from pcsnet.saliency import (
    DESCRIPTOR_COUNT,
    DESCRIPTOR_SPEC,
    coarse_saliency,
    descriptors,
    spearman,
)
from pcsnet.sampling import sample_surface, unit_sphere_frame
from training.data import DATA_DIR, split_files, split_hash, synthetic_meshes
from training.train import (
    ROOT,
    RunConfig,
    TrainClock,
    _fill,
    _write_log,
    clear_run_files,
    cosine_lr,
    git_commit,
    resume_from,
    run_state,
)

TARGET = "log1p(s_hat / s_ref)"
CACHE_VERSION = 1


@dataclass
class DescriptorData:
    data_dir: str = str(DATA_DIR)
    points_per_mesh: int = 150_000
    saliency_points: int = 5000  # scale of the target ŝ (adaptive mode's SALIENCY_POINTS)
    noise_max: float = 0.02
    draws_per_mesh: int = 2
    val_noise: float = 0.01
    seed: int = 0
    max_meshes: int | None = None  # for quick runs
    synthetic: bool = False  # smoke runs: the shapes of training.data.synthetic_meshes


@dataclass
class DescriptorModel:
    hidden: list[int] = field(default_factory=lambda: [64, 64])


@dataclass
class DescriptorConfig:
    run: RunConfig = field(default_factory=RunConfig)
    data: DescriptorData = field(default_factory=DescriptorData)
    model: DescriptorModel = field(default_factory=DescriptorModel)
    source: str = field(default="", compare=False)

    def to_dict(self) -> dict:
        return {k: asdict(getattr(self, k)) for k in ("run", "data", "model")}


def load_descriptor_config(path: str | Path) -> DescriptorConfig:
    """Parse a TOML config with sections [run], [data], [model]."""
    with open(path, "rb") as fh:
        raw = tomllib.load(fh)
    unknown = set(raw) - {"run", "data", "model"}
    if unknown:
        raise ValueError(f"unknown config sections: {sorted(unknown)}")
    src = Path(path).resolve()
    return DescriptorConfig(
        run=_fill(RunConfig, raw.get("run", {})),
        data=_fill(DescriptorData, raw.get("data", {})),
        model=_fill(DescriptorModel, raw.get("model", {})),
        source=str(src.relative_to(ROOT)) if src.is_relative_to(ROOT) else str(src),
    )


class DescriptorNet(nn.Module):
    """Standardize the descriptors (the training set's mean and std, stored as buffers, so
    the exported graph takes raw descriptors), then an MLP with ReLU: ``(B, F) → (B,)``."""

    def __init__(self, hidden: list[int], mean: np.ndarray, std: np.ndarray) -> None:
        super().__init__()
        self.register_buffer("mean", torch.as_tensor(mean, dtype=torch.float32))
        self.register_buffer("std", torch.as_tensor(std, dtype=torch.float32))
        sizes = [len(mean), *hidden]
        layers: list[nn.Module] = []
        for a, b in zip(sizes[:-1], sizes[1:], strict=True):
            layers += [nn.Linear(a, b), nn.ReLU()]
        layers.append(nn.Linear(sizes[-1], 1))
        self.mlp = nn.Sequential(*layers)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.mlp((x - self.mean) / self.std).squeeze(-1)


def _meshes(cfg: DescriptorData, split: str) -> list[tuple[str, np.ndarray, np.ndarray]]:
    """(name, vertices, faces) of the split (read as the bench reads them), or the synthetic
    shapes (the same for every split)."""
    if cfg.synthetic:
        return synthetic_meshes()
    files = split_files(cfg.data_dir, split)[: cfg.max_meshes or None]
    return [(f.stem, *read_mesh(f)) for f in files]


def _cloud(mesh, sample_seed: int, noise_seed: int, sigma: float, cfg: DescriptorData):
    _, v, f = mesh
    v = unit_sphere_frame(v).forward(v)
    clean, _ = sample_surface(v, f, cfg.points_per_mesh, seed=sample_seed)
    noisy = clean + np.random.default_rng(noise_seed).normal(0.0, sigma, clean.shape)
    truth = coarse_saliency(clean, cfg.saliency_points, seed=sample_seed)
    return unit_sphere_frame(noisy).forward(noisy), truth


def _cache_path(cfg: DescriptorData, cache_dir: Path, split: str) -> Path:
    files = "synthetic" if cfg.synthetic else split_hash(split_files(cfg.data_dir, split))
    fields = {k: v for k, v in asdict(cfg).items() if k != "data_dir"}
    entry = {"cfg": fields, "split": split, "data": files, "v": CACHE_VERSION}
    entry["descriptors"] = DESCRIPTOR_SPEC
    key = hashlib.sha256(json.dumps(entry, sort_keys=True).encode()).hexdigest()[:16]
    return cache_dir / f"saliency-descriptors-{split}-{key}.npz"


def build_train(cfg: DescriptorData, cache_dir: Path, quiet: bool) -> dict:
    """Descriptors ``x``, clean ŝ ``s`` at the query points of every train cloud (cached)."""
    path = _cache_path(cfg, cache_dir, "train")
    if path.is_file():
        z = np.load(path)
        return {k: z[k] for k in z.files}
    meshes = _meshes(cfg, "train")
    rng = np.random.default_rng(cfg.seed)
    xs, ss, mesh, sig = [], [], [], []
    for i, f in enumerate(tqdm(meshes, desc="train descriptors", unit="mesh", disable=quiet)):
        for d in range(cfg.draws_per_mesh):
            s = cfg.seed + 100 * i + d
            sigma = float(rng.uniform(0.0, cfg.noise_max))
            unit, truth = _cloud(f, s, 1000 + s, sigma, cfg)
            x, q = descriptors(unit, seed=s)
            xs.append(x)
            ss.append(truth[q])
            mesh.append(np.full(len(q), i, np.int32))
            sig.append(np.full(len(q), sigma, np.float32))
    out = {
        "x": np.concatenate(xs),
        "s": np.concatenate(ss),
        "mesh": np.concatenate(mesh),
        "sigma": np.concatenate(sig),
        "names": np.array([m[0] for m in meshes]),
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez(path, **out)
    return out


def build_val(cfg: DescriptorData, cache_dir: Path, quiet: bool) -> dict:
    """The val clouds as bench/saliency_eval.py makes them (sample seed i, noise seed
    1000 + i, σ = val_noise): descriptors at the query points (seed 0, as the pipeline's
    default seed), each point's nearest query point and the clean ŝ of every point."""
    path = _cache_path(cfg, cache_dir, "val")
    if path.is_file():
        z = np.load(path)
        return {k: z[k] for k in z.files}
    meshes = _meshes(cfg, "val")
    xs, nearest, truths, sizes, qsizes = [], [], [], [], []
    for i, f in enumerate(tqdm(meshes, desc="val descriptors", unit="mesh", disable=quiet)):
        unit, truth = _cloud(f, i, 1000 + i, cfg.val_noise, cfg)
        x, q = descriptors(unit, seed=0)
        xs.append(x)
        nearest.append(cKDTree(unit[q]).query(unit, k=1, workers=-1)[1].astype(np.int32))
        truths.append(truth)
        sizes.append(len(unit))
        qsizes.append(len(q))
    out = {
        "x": np.concatenate(xs),
        "nearest": np.concatenate(nearest),
        "truth": np.concatenate(truths),
        "sizes": np.array(sizes),
        "query_sizes": np.array(qsizes),
        "names": np.array([m[0] for m in meshes]),
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez(path, **out)
    return out


def validate(net: DescriptorNet, val: dict, s_ref: float) -> dict:
    """Spearman ρ on whole val clouds (mean and per mesh) and the MSE of y at the queries."""
    net.eval()
    with torch.no_grad():
        y = net(torch.from_numpy(val["x"])).numpy().astype(np.float64)
    net.train()
    rhos, q0, p0 = [], 0, 0
    mse_sum, count = 0.0, 0
    for nq, n in zip(val["query_sizes"], val["sizes"], strict=True):
        yq = y[q0 : q0 + nq]
        near = val["nearest"][p0 : p0 + n]
        truth = val["truth"][p0 : p0 + n]
        rhos.append(spearman(yq[near], truth))
        target = np.log1p(truth / s_ref)
        mse_sum += float(((yq[near] - target) ** 2).sum())
        count += n
        q0 += nq
        p0 += n
    return {"spearman": float(np.mean(rhos)), "mse": mse_sum / count, "per_mesh": rhos}


def train_descriptor_saliency(
    cfg: DescriptorConfig, resume: bool = False, device: str = "cpu", quiet: bool = False
) -> dict:
    """Run (or resume) the training; returns the summary written to ``summary.json``."""
    rc = cfg.run
    if rc.threads:
        torch.set_num_threads(rc.threads)
    out = Path(rc.out_dir) if Path(rc.out_dir).is_absolute() else ROOT / rc.out_dir
    out = out / rc.name
    cache = Path(rc.cache_dir) if Path(rc.cache_dir).is_absolute() else ROOT / rc.cache_dir
    out.mkdir(parents=True, exist_ok=True)
    commit = git_commit()
    t_prep = time.time()
    train = build_train(cfg.data, cache, quiet)
    val = build_val(cfg.data, cache, quiet)
    prep_seconds = time.time() - t_prep
    s_ref = float(np.median(train["s"]))
    if not s_ref > 0:
        raise ValueError("the median training saliency is 0: no target scale")
    y_train = np.log1p(train["s"] / s_ref).astype(np.float32)
    x_train = torch.from_numpy(train["x"])
    mean = train["x"].mean(axis=0)
    std = train["x"].std(axis=0) + 1e-6

    torch.manual_seed(rc.seed)
    net = DescriptorNet(cfg.model.hidden, mean, std).to(device)
    opt = torch.optim.Adam(net.parameters(), lr=rc.lr)
    step, elapsed, rows = 0, 0.0, []
    rng = np.random.default_rng(rc.seed)
    ckpt = out / "last.pt"
    if resume and ckpt.is_file():
        state = resume_from(ckpt, cfg.to_dict(), net, opt, rng, device)
        step, elapsed, rows = state["step"], state["elapsed"], state["epochs"]
    elif not resume:
        clear_run_files(out)
    target_info = {
        "normalization": TARGET,
        "s_ref": s_ref,
        "saliency_k": 20,
        "saliency_points": cfg.data.saliency_points,
        "saliency_h": "2x spacing",
    }

    def snapshot() -> dict:
        return {
            **run_state(net, opt, step, clock.elapsed, rows, rng, cfg.to_dict()),
            "target": target_info,
            "descriptors": DESCRIPTOR_SPEC,
            "kind": "saliency-descriptors",
        }

    pbar = None if quiet else tqdm(total=rc.steps, initial=step, desc=f"train {rc.name}")
    clock = TrainClock(elapsed, rc.checkpoint_minutes)
    running, count = 0.0, 0
    net.train()
    while step < rc.steps:
        lr = cosine_lr(rc, step)
        for g in opt.param_groups:
            g["lr"] = lr
        pick = torch.from_numpy(rng.integers(0, len(y_train), rc.batch_size))
        x = x_train[pick].to(device)
        y = torch.from_numpy(y_train[pick.numpy()]).to(device)
        loss = ((net(x) - y) ** 2).mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        step += 1
        running += loss.item()
        count += 1
        if pbar is not None:
            pbar.update(1)
        if step % rc.steps_per_epoch == 0 or step == rc.steps:
            clock.lap()
            metrics = validate(net, val, s_ref)
            row = {"epoch": len(rows) + 1, "step": step, "seconds": round(clock.elapsed, 1)}
            row["lr"] = lr
            row["train_mse"] = running / max(count, 1)
            row["val_mse"] = metrics["mse"]
            row["val_spearman"] = metrics["spearman"]
            rows.append(row)
            running, count = 0.0, 0
            _write_log(out / "log.csv", rows)
            if pbar is not None:
                pbar.write(
                    f"epoch {row['epoch']} step {step}: train mse {row['train_mse']:.3e} "
                    f"val mse {metrics['mse']:.3e} spearman {metrics['spearman']:.3f}"
                )
        clock.checkpoint(ckpt, snapshot, final=step == rc.steps)
    if pbar is not None:
        pbar.close()
    final = validate(net, val, s_ref)
    summary = {
        "kind": "saliency-descriptors",
        "name": rc.name,
        "steps": step,
        "train_seconds": round(clock.elapsed, 1),
        "prep_seconds": round(prep_seconds, 1),
        "train_points": int(len(y_train)),
        "train_meshes": [str(n) for n in train["names"]],
        "val_meshes": [str(n) for n in val["names"]],
        "final": rows[-1] if rows else {},
        "val_spearman_per_mesh": {
            str(n): r for n, r in zip(val["names"], final["per_mesh"], strict=True)
        },
        "config": cfg.to_dict(),
        **({"config_file": cfg.source} if cfg.source else {}),
        "commit": commit,
        "device": device,
        "threads": torch.get_num_threads(),
        "target": target_info,
        "descriptors": DESCRIPTOR_SPEC,
        "parameters": sum(p.numel() for p in net.parameters()),
        "inputs": DESCRIPTOR_COUNT,
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    return summary
