"""Saliency network (paper Fig. 6) and its training loop.

The network is the feature extractor f(·) of PCS-Net followed by a shared MLP of sizes
[128, 128, 64, 1]: ``(B, n, 3) → (B, n)``, coordinates in the patch frame only. It regresses
the smoothed geometric saliency ŝ (Eq. 14-15, computed on the clean 150K-point cloud in the
mesh's unit-sphere frame before patches are cut) from noisy patches, so that adaptive mode
can place its seeds on a cloud that comes without saliency.

Target normalization: ``y = log1p(ŝ / s_ref)``, with s_ref the median ŝ over all train patch
points (unit-sphere units; stored in the checkpoint and the ONNX metadata). ŝ is heavy-tailed
(flat CAD faces ~1e-17, sharp edges ~1e-2): the log keeps edges from dominating the MSE, and
one global s_ref keeps predictions comparable across patches and clouds (per-patch scaling
would not). ``ŝ = s_ref · expm1(y)`` undoes it.

Config (TOML): [run] as in training.train (name, steps, batch_size, lr, lr_final,
steps_per_epoch = steps between validations, checkpoint_minutes, seed, threads), [model]
(ModelConfig: only n, k, base, growth, layers, blocks, compress are used), [data] (DataConfig;
``with_saliency`` must be true). Validation on the val patches at ``val_noise`` with a fixed
seed: MSE of y, Spearman rank correlation of the predicted and the geometric ŝ over all val
points (pooled) and its mean over patches.
"""

from __future__ import annotations

import json
import time
import tomllib
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
from scipy.stats import spearmanr
from torch import nn
from tqdm import tqdm

from pcsnet.saliency import plane_distance, smooth_saliency
from training.data import DataConfig, PatchSet, augment, build_patches
from training.model import FeatureExtractor, ModelConfig, local_moments, mlp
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
    run_summary,
)

TARGET = "log1p(s_hat / s_ref)"
SCALE_REF = 0.1  # patch radius (unit-sphere frame) about which the scale input is centred


def invariants(cov: torch.Tensor) -> torch.Tensor:
    """Rotation invariants ``(..., 3)`` of covariances ``cov : (..., 3, 3)``: the logs of
    tr C, E2 (the sum of its principal 2×2 minors) and det C, the coefficients of its
    characteristic polynomial, so functions of its eigenvalues (thickness and extent), in
    plain tensor ops that export to ONNX. Logs, so that their differences are the ratios
    (λ_min / tr C is thickness relative to extent); clamped at 1e-12 against rounding."""
    a, b, c = cov[..., 0, 0], cov[..., 1, 1], cov[..., 2, 2]
    d, e, f = cov[..., 0, 1], cov[..., 1, 2], cov[..., 0, 2]
    trace = a + b + c
    e2 = a * b + b * c + a * c - d * d - e * e - f * f
    det = a * (b * c - e * e) - d * (d * c - e * f) + f * (d * e - b * f)
    return torch.log(torch.clamp(torch.stack([trace, e2, det], dim=-1), min=1e-12))


def patch_covariance(points: torch.Tensor) -> torch.Tensor:
    """Covariance ``(B, 3, 3)`` of the coordinates of each patch ``points : (B, n, 3)``."""
    c = points - points.mean(dim=1, keepdim=True)
    return torch.bmm(c.transpose(1, 2), c) / points.shape[1]


class SaliencyNet(nn.Module):
    """f(·) + shared MLP [128, 128, 64, 1]: ``points : (B, n, 3) → y : (B, n)`` (the
    normalized saliency). Parameter names match PCSNet's ``f`` and ``saliency`` modules.

    ``context``: the MLP also sees the patch as a whole, the max and the mean of f over its
    points and the :func:`invariants` of its coordinates' covariance, next to each point's
    own feature (as PCS-Net's score head sees max F). ``widths``: it also sees the
    :func:`invariants` of the Gaussian-weighted covariance of the patch points around each
    point at each of these kernel widths (patch frame, radius 1), the local spread whose
    smallest eigenvalue Eq. 14 measures. ``features`` False: no f, the MLP sees only those
    invariants (context then adds the patch's invariants alone). The coarse ŝ is mostly a
    property of the patch (its 20-neighbour plane fits on 5K points span about a patch),
    which the per-point features of f (16 neighbours of 512, under noise of up to a fifth of
    the patch radius) do not carry. ``scale``: the MLP also sees log(r / ``SCALE_REF``), r the
    patch's radius in the cloud's unit-sphere frame (``forward``'s ``scale : (B,)``), which
    the patch frame divides out while ŝ is measured in unit-sphere units.
    """

    def __init__(
        self,
        cfg: ModelConfig,
        context: bool = False,
        widths: tuple[float, ...] = (),
        features: bool = True,
        scale: bool = False,
    ) -> None:
        super().__init__()
        if not features and not (context or widths):
            raise ValueError("a saliency head without f needs context or widths")
        self.cfg = cfg
        self.context = context
        self.widths = tuple(float(w) for w in widths)
        self.features = features
        self.scale = scale
        self.f = FeatureExtractor(cfg) if features else None
        c = self.f.out_channels if features else 0
        extra = (2 * c + 3 if context else 0) + 3 * len(self.widths) + (1 if scale else 0)
        self.saliency = mlp([c + extra, 128, 128, 64, 1])

    def forward(self, points: torch.Tensor, scale: torch.Tensor | None = None) -> torch.Tensor:
        n, dtype = points.shape[1], points.dtype
        if self.scale and scale is None:
            raise ValueError("this saliency network needs the patch radii (scale)")
        parts = []
        # the invariants in float64: det C of a thin patch cancels most float32 digits
        pts = points.double()
        if self.f is not None:
            feat = self.f(points)
            parts.append(feat)
        if self.context:
            glob = [invariants(patch_covariance(pts)).to(dtype)]
            if self.f is not None:
                glob = [feat.amax(dim=1), feat.mean(dim=1), *glob]
            parts.append(torch.cat(glob, dim=-1).unsqueeze(1).expand(-1, n, -1))
        for w in self.widths:
            parts.append(invariants(local_moments(pts, pts, w)[1]).to(dtype))
        if self.scale:
            lr = torch.log(torch.clamp(scale.to(dtype), min=1e-9) / SCALE_REF)
            parts.append(lr[:, None, None].expand(-1, n, 1))
        return self.saliency(torch.cat(parts, dim=-1) if len(parts) > 1 else parts[0]).squeeze(-1)


@dataclass
class HeadConfig:
    """The saliency head: ``context``, ``widths``, ``features`` and ``scale`` as in
    :class:`SaliencyNet`."""

    context: bool = False
    widths: list[float] = field(default_factory=list)
    features: bool = True
    scale: bool = False


@dataclass
class SaliencyConfig:
    run: RunConfig = field(default_factory=lambda: RunConfig(name="saliency"))
    model: ModelConfig = field(default_factory=ModelConfig)
    data: DataConfig = field(default_factory=lambda: DataConfig(with_saliency=True))
    head: HeadConfig = field(default_factory=HeadConfig)

    def to_dict(self) -> dict:
        """The sections as dicts, every field written (what checkpoints and summaries
        record)."""
        return {k: asdict(getattr(self, k)) for k in ("run", "model", "data", "head")}


def load_saliency_config(path: str | Path) -> SaliencyConfig:
    """Parse a TOML config with sections [run], [model], [data] and [head]."""
    with open(path, "rb") as fh:
        raw = tomllib.load(fh)
    unknown = set(raw) - {"run", "model", "data", "head"}
    if unknown:
        raise ValueError(f"unknown config sections: {sorted(unknown)}")
    cfg = SaliencyConfig(
        run=_fill(RunConfig, {"name": "saliency", **raw.get("run", {})}),
        model=_fill(ModelConfig, raw.get("model", {})),
        data=_fill(DataConfig, raw.get("data", {})),
        head=_fill(HeadConfig, raw.get("head", {})),
    )
    if not cfg.data.with_saliency:
        raise ValueError("the saliency network needs [data] with_saliency = true")
    if cfg.run.init_from:
        raise ValueError("[run] init_from is not supported by the saliency trainer")
    if cfg.data.n != cfg.model.n:
        raise ValueError(f"data.n ({cfg.data.n}) must equal model.n ({cfg.model.n})")
    return cfg


def normalize_target(s: np.ndarray, s_ref: float) -> np.ndarray:
    """``y = log1p(max(ŝ, 0) / s_ref)`` as float32."""
    return np.log1p(np.maximum(s, 0.0) / s_ref).astype(np.float32)


def reference_saliency(val: PatchSet, noisy: np.ndarray) -> np.ndarray:
    """Geometric ŝ recomputed on the noisy val patches themselves, ``(P, n)``: the baseline a
    learned predictor should beat (Eq. 14-15 in each patch frame, h scaled to match)."""
    out = np.empty(noisy.shape[:2])
    k = min(20, noisy.shape[1] - 1)
    for i, patch in enumerate(noisy.astype(np.float64)):
        s = plane_distance(patch, k)
        out[i] = smooth_saliency(patch, s, k, 0.01 / max(float(val.scale[i]), 1e-9))
    return out


class SaliencyValidator:
    """Fixed-seed noisy val patches; MSE of y and Spearman of predicted vs geometric ŝ: over
    all val points, within each mesh (the mean over meshes: what adaptive mode needs, the
    ranking inside one cloud) and within each patch."""

    def __init__(self, cfg: SaliencyConfig, val: PatchSet, s_ref: float) -> None:
        rng = np.random.default_rng(12345)
        sigma = cfg.data.val_noise / np.maximum(val.scale, 1e-9)
        noise = rng.normal(size=val.clean.shape) * sigma[:, None, None]
        self.noisy = (val.clean + noise).astype(np.float32)
        self.scale = val.scale.astype(np.float32)
        self.y = normalize_target(val.saliency, s_ref)
        self.truth = val.saliency.astype(np.float64)
        self.mesh_id = val.mesh_id
        # the patch-local geometric ŝ is a reference only for the full-resolution target: a
        # coarse target (data.saliency_points) spans more than a patch's few subsample points
        self.reference = {}
        if not cfg.data.saliency_points:
            self.reference["spearman_geometric_on_noisy_patch"] = _spearman(
                reference_saliency(val, self.noisy), self.truth
            )

    def score(self, pred: np.ndarray) -> dict[str, float]:
        """Metrics of predicted ``y : (P, n)``."""
        per_patch = [_spearman(p, t) for p, t in zip(pred, self.truth, strict=True)]
        meshes = np.unique(self.mesh_id)
        per_mesh = [
            _spearman(pred[self.mesh_id == m], self.truth[self.mesh_id == m]) for m in meshes
        ]
        return {
            "mse": float(((pred - self.y) ** 2).mean()),
            "spearman": _spearman(pred, self.truth),
            "spearman_mesh": float(np.nanmean(per_mesh)),
            "spearman_patch": float(np.nanmean(per_patch)),
        }

    def run(self, net: SaliencyNet, device: str) -> dict[str, float]:
        net.eval()
        with torch.no_grad():
            pred = np.concatenate(
                [
                    net(
                        torch.from_numpy(self.noisy[lo : lo + 64]).to(device),
                        torch.from_numpy(self.scale[lo : lo + 64]).to(device),
                    )
                    .cpu()
                    .numpy()
                    for lo in range(0, len(self.noisy), 64)
                ]
            )
        net.train()
        return self.score(pred)


def _spearman(a: np.ndarray, b: np.ndarray) -> float:
    a, b = np.ravel(a), np.ravel(b)
    if np.ptp(a) == 0 or np.ptp(b) == 0:
        return float("nan")
    return float(spearmanr(a, b).statistic)


def _run_dir(path: str, name: str) -> Path:
    return (Path(path) if Path(path).is_absolute() else ROOT / path) / name


def train_saliency(
    cfg: SaliencyConfig, resume: bool = False, device: str = "cpu", quiet: bool = False
) -> dict:
    """Run (or resume) saliency training; returns the summary written to ``summary.json``."""
    rc = cfg.run
    if rc.threads:
        torch.set_num_threads(rc.threads)
    out = _run_dir(rc.out_dir, rc.name)
    cache = ROOT / rc.cache_dir if not Path(rc.cache_dir).is_absolute() else Path(rc.cache_dir)
    out.mkdir(parents=True, exist_ok=True)
    commit = git_commit()
    t_prep = time.time()
    bar = None if quiet else tqdm(desc="cutting patches", unit="mesh", leave=False)

    def prog(i, total, name):
        if bar is not None:
            bar.total = total
            bar.update(1)

    train_set = build_patches(cfg.data, "train", cache, prog)
    val_set = build_patches(cfg.data, "train" if cfg.data.synthetic else "val", cache, prog)
    if bar is not None:
        bar.close()
    positive = train_set.saliency[train_set.saliency > 0]
    s_ref = float(np.median(train_set.saliency)) or float(np.median(positive))
    targets = normalize_target(train_set.saliency, s_ref)
    validator = SaliencyValidator(cfg, val_set, s_ref)
    prep_seconds = time.time() - t_prep

    torch.manual_seed(rc.seed)
    net = SaliencyNet(cfg.model, **asdict(cfg.head)).to(device)
    opt = torch.optim.Adam(net.parameters(), lr=rc.lr)
    step, elapsed, rows = 0, 0.0, []
    rng = np.random.default_rng(rc.seed)
    ckpt = out / "last.pt"
    if resume and ckpt.is_file():
        state = resume_from(ckpt, cfg.to_dict(), net, opt, rng, device)
        if state["target"]["s_ref"] != s_ref:
            raise ValueError(f"{ckpt} was written with another config; remove it or drop --resume")
        step, elapsed, rows = state["step"], state["elapsed"], state["epochs"]
    elif not resume:
        clear_run_files(out)
    target_info = {"normalization": TARGET, "s_ref": s_ref, "saliency_k": 20}
    if cfg.data.saliency_points:
        target_info.update(saliency_points=cfg.data.saliency_points, saliency_h="2x spacing")
    else:
        target_info["saliency_h"] = 0.01

    def snapshot() -> dict:
        return {
            **run_state(net, opt, step, clock.elapsed, rows, rng, cfg.to_dict()),
            "model_config": asdict(cfg.model),
            "head": asdict(cfg.head),
            "target": target_info,
            "kind": "saliency",
        }

    pbar = None if quiet else tqdm(total=rc.steps, initial=step, desc=f"train {rc.name}")
    clock = TrainClock(elapsed, rc.checkpoint_minutes)
    running, count = 0.0, 0
    net.train()
    while step < rc.steps:
        lr = cosine_lr(rc, step)
        for g in opt.param_groups:
            g["lr"] = lr
        pick = rng.integers(0, len(train_set.clean), rc.batch_size)
        noisy, _ = augment(train_set.clean[pick], train_set.scale[pick], cfg.data.noise_max, rng)
        x = torch.from_numpy(noisy).to(device)
        y = torch.from_numpy(targets[pick]).to(device)
        r = torch.from_numpy(train_set.scale[pick].astype(np.float32)).to(device)
        loss = ((net(x, r) - y) ** 2).mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        step += 1
        running += loss.item()
        count += 1
        if pbar is not None:
            pbar.update(1)
            pbar.set_postfix(mse=f"{loss.item():.3e}")
        if step % rc.steps_per_epoch == 0 or step == rc.steps:
            clock.lap()
            metrics = validator.run(net, device)
            row = {"epoch": len(rows) + 1, "step": step, "seconds": round(clock.elapsed, 1)}
            row["lr"] = lr
            row["train_mse"] = running / max(count, 1)
            row.update({"val_" + k: v for k, v in metrics.items()})
            rows.append(row)
            running, count = 0.0, 0
            _write_log(out / "log.csv", rows)
            if pbar is not None:
                pbar.write(
                    f"epoch {row['epoch']} step {step}: train mse {row['train_mse']:.3e} "
                    f"val mse {metrics['mse']:.3e} spearman {metrics['spearman']:.3f} "
                    f"(per mesh {metrics['spearman_mesh']:.3f}, "
                    f"per patch {metrics['spearman_patch']:.3f})"
                )
        clock.checkpoint(ckpt, snapshot, final=step == rc.steps)
    if pbar is not None:
        pbar.close()
    elapsed = clock.elapsed
    const = float(((validator.y - targets.mean()) ** 2).mean())
    summary = {
        "kind": "saliency",
        **run_summary(
            rc.name, step, elapsed, prep_seconds, train_set, val_set, rows, cfg, commit, device
        ),
        "reference": {**validator.reference, "mse_constant_train_mean": const},
        "target": target_info,
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    return summary
