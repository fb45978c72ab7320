"""Training loop: config from TOML, cached patches, Adam, T-Softmax annealing, CSV log, val
metrics each epoch, checkpoints every few minutes and at the end, resume.

An "epoch" here is ``steps_per_epoch`` optimizer steps over patches drawn at random from the
cached train set (the cache is cut once; noise and rotation are new at every draw).
"""

from __future__ import annotations

import csv
import json
import math
import os
import subprocess
import time
import tomllib
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path

import numpy as np
import torch
from scipy.spatial import cKDTree
from tqdm import tqdm

from pcsnet.patches import canonical_rotations, from_canonical, to_canonical
from pcsnet.sampling import farthest_point_sampling
from training.checkpoint import read_checkpoint, run_identity, save_checkpoint
from training.data import (
    DataConfig,
    PatchSet,
    augment,
    augment_pairs,
    build_patches,
    build_scan_patches,
    load_meshes,
)
from training.losses import total_loss
from training.model import ModelConfig, PCSNet, temperature

ROOT = Path(__file__).resolve().parents[1]


@dataclass
class RunConfig:
    name: str = "uniform"
    steps: int = 6000
    batch_size: int = 32
    lr: float = 1e-3
    lr_final: float = 1e-4
    steps_per_epoch: int = 500
    checkpoint_minutes: float = 5.0
    seed: int = 0
    threads: int = 0  # 0: all cores
    out_dir: str = "training/checkpoints"
    cache_dir: str = "training/cache"
    # fine-tuning: model weights (not the optimizer) loaded from this checkpoint at step 0
    init_from: str = ""
    # T-Softmax temperature before the anneal (1.0 as in the paper); a fine-tune of an
    # annealed model sets 0.1 so that t stays at 0.1 throughout
    t_start: float = 1.0
    # fine-tuning: train only the parameters whose names start with this (e.g. "refine."),
    # the others stay as loaded; "" trains everything
    train_only: str = ""


@dataclass
class LossConfig:
    alpha: float = 0.01
    beta: float = 0.0012
    rep_radius: float = 0.2  # patch frame (unit radius); about 1.3x the spacing of m=64 points
    saliency_weighted: bool = False  # adaptive mode: L_sp → L_s (Eq. 13)
    # L_s's weights ∝ ŝ^p, normalised to mean 1 in the batch (1: Eq. 13); above 1 the most
    # salient target points count more against the rest
    saliency_power: float = 1.0
    gamma: float = 0.0  # weight of the uniformity loss (0: the paper's loss alone)
    uni_scale: float = 1.0  # its target spacing, in units of the clean patch's FPS spacing
    uni_two_sided: bool = False  # (h − d)² instead of max(0, h − d)²


@dataclass
class Config:
    run: RunConfig = field(default_factory=RunConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    data: DataConfig = field(default_factory=DataConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    # the TOML file it was read from, relative to the repository root when inside it (not part
    # of the configuration: recorded in the run summary for the model card)
    source: str = field(default="", compare=False)

    def to_dict(self) -> dict:
        """The sections as dicts, every field written (what checkpoints and summaries
        record)."""
        return {k: asdict(getattr(self, k)) for k in ("run", "model", "data", "loss")}


def _fill(cls, values: dict):
    names = {f.name for f in fields(cls)}
    unknown = set(values) - names
    if unknown:
        raise ValueError(f"unknown {cls.__name__} keys: {sorted(unknown)}")
    return cls(**values)


def load_config(path: str | Path) -> Config:
    """Parse a TOML config with sections [run], [model], [data], [loss]."""
    with open(path, "rb") as fh:
        raw = tomllib.load(fh)
    cfg = Config(
        run=_fill(RunConfig, raw.get("run", {})),
        model=_fill(ModelConfig, raw.get("model", {})),
        data=_fill(DataConfig, raw.get("data", {})),
        loss=_fill(LossConfig, raw.get("loss", {})),
    )
    if cfg.data.n != cfg.model.n:
        raise ValueError(f"data.n ({cfg.data.n}) must equal model.n ({cfg.model.n})")
    p = Path(path).resolve()
    cfg.source = str(p.relative_to(ROOT)) if p.is_relative_to(ROOT) else str(p)
    return cfg


def git_commit() -> str:
    try:
        out = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True
        )
        commit = out.stdout.strip() or "unknown"
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"],
            cwd=ROOT,
            capture_output=True,
            text=True,
        ).stdout.strip()
        # uncommitted changes to tracked files: the commit alone does not reproduce the run
        return commit + ("-dirty" if dirty and commit != "unknown" else "")
    except OSError:
        return "unknown"


class Validator:
    """Fixed-seed validation on val patches at ``val_noise``: per-patch Chamfer (unit-sphere
    frame, squared, symmetric), p2f to the GT mesh, and the coefficient of variation of the
    nearest-neighbour spacing inside each output patch. FPS of the same noisy patches is
    scored alongside as a reference."""

    def __init__(self, cfg: Config, val: PatchSet, meshes: list) -> None:
        rng = np.random.default_rng(12345)
        self.val = val
        sigma = cfg.data.val_noise / np.maximum(val.scale, 1e-9)
        self.noisy = (val.clean + rng.normal(size=val.clean.shape) * sigma[:, None, None]).astype(
            np.float32
        )
        self.scenes = [_surface_query(v, f) for _, v, f in meshes]
        self.m = cfg.model.m
        fps_idx = [farthest_point_sampling(p, self.m, 0) for p in self.noisy]
        self.reference = self.score(
            np.stack([p[i] for p, i in zip(self.noisy, fps_idx, strict=True)])
        )

    def score(self, q: np.ndarray) -> dict[str, float]:
        """Metrics of output patches ``q : (P, m, 3)`` in patch frames."""
        v = self.val
        unit = q * v.scale[:, None, None] + v.center[:, None, :]
        clean = v.clean * v.scale[:, None, None] + v.center[:, None, :]
        d1 = ((unit[:, :, None] - clean[:, None]) ** 2).sum(-1)
        chamfer = float((d1.min(2).mean(1) + d1.min(1).mean(1)).mean())
        p2f = []
        for mid, scene in enumerate(self.scenes):
            sel = v.mesh_id == mid
            if sel.any():
                p2f.append(scene(unit[sel].reshape(-1, 3)))
        cv = []
        for patch in q:
            s = cKDTree(patch).query(patch, k=2)[0][:, 1]
            cv.append(s.std() / max(s.mean(), 1e-12))
        return {
            "chamfer": chamfer,
            "p2f": float(np.concatenate(p2f).mean()),
            "spacing_cv": float(np.mean(cv)),
        }

    def run(self, net: PCSNet, t: float, device: str) -> dict[str, float]:
        net.eval()
        out = {}
        with torch.no_grad():
            for hard in (False, True):
                qs = []
                for lo in range(0, len(self.noisy), 64):
                    x = self.noisy[lo : lo + 64]
                    rot = canonical_rotations(x) if net.cfg.canonical else None
                    if rot is not None:
                        x = to_canonical(x, rot)
                    q = net(torch.from_numpy(x).to(device), t, hard=hard)[0].cpu().numpy()
                    qs.append(q if rot is None else from_canonical(q, rot))
                tag = "hard_" if hard else ""
                out.update({tag + k: val for k, val in self.score(np.concatenate(qs)).items()})
        net.train()
        return out


def _surface_query(vertices: np.ndarray, faces: np.ndarray):
    """Unsigned point-to-mesh distance function in the mesh's unit-sphere frame."""
    import open3d as o3d

    from pcsnet.sampling import unit_sphere_frame

    v = unit_sphere_frame(vertices).forward(vertices).astype(np.float32)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(v), o3d.core.Tensor(np.asarray(faces, dtype=np.uint32)))

    def query(points: np.ndarray) -> np.ndarray:
        return scene.compute_distance(o3d.core.Tensor(points.astype(np.float32))).numpy()

    return query


class TrainClock:
    """Training wall seconds, carried across resumes, and the checkpoint cadence shared by
    both trainers."""

    def __init__(self, elapsed: float, every_minutes: float) -> None:
        self.elapsed = elapsed
        self.every = every_minutes * 60.0
        self._lap = self._saved = time.time()

    def lap(self) -> float:
        """Add the time since the last lap; returns the total."""
        now = time.time()
        self.elapsed += now - self._lap
        self._lap = now
        return self.elapsed

    def checkpoint(self, path: Path, snapshot, final: bool) -> None:
        """Write ``snapshot()`` to ``path`` when the cadence is due or ``final``."""
        if final or time.time() - self._saved > self.every:
            self.lap()
            save_checkpoint(path, snapshot())
            self._saved = time.time()


def cosine_lr(rc: RunConfig, step: int) -> float:
    """The learning rate at ``step``: a cosine from ``rc.lr`` to ``rc.lr_final`` over
    ``rc.steps`` (every trainer's schedule)."""
    frac = step / rc.steps
    return rc.lr_final + 0.5 * (rc.lr - rc.lr_final) * (1 + math.cos(math.pi * frac))


def saliency_weights(saliency: np.ndarray, power: float = 1.0) -> np.ndarray:
    """L_s's per-target weights of a batch: ``saliency ** power`` (ŝ ≥ 0, any shape) over
    its mean, so that they average 1 and the loss keeps its scale (Eq. 13 at power 1)."""
    s = np.maximum(np.asarray(saliency), 0.0)
    if power != 1.0:
        s = s**power
    return s / max(float(s.mean()), 1e-12)


def resume_from(ckpt: Path, config: dict, net, opt, rng: np.random.Generator, device: str):
    """Load the run checkpoint ``ckpt`` into ``net``, ``opt``, ``rng`` and torch's RNG;
    returns the checkpoint dict (its step, elapsed seconds, epoch rows and the trainer's own
    fields). ValueError when it was written with another ``config`` (:func:`run_identity`)."""
    state = read_checkpoint(ckpt, device)
    if run_identity(state["config"]) != run_identity(config):
        raise ValueError(f"{ckpt} was written with another config; remove it or drop --resume")
    net.load_state_dict(state["model"])
    opt.load_state_dict(state["optimizer"])
    rng.bit_generator.state = state["rng"]
    torch.set_rng_state(state["torch_rng"])
    return state


def clear_run_files(out: Path) -> None:
    """Remove a finished run's log and summary before a fresh run in ``out``."""
    for stale in ("log.csv", "summary.json"):
        (out / stale).unlink(missing_ok=True)


def run_state(net, opt, step: int, elapsed: float, rows: list, rng, config: dict) -> dict:
    """The fields every trainer's checkpoint holds (what :func:`resume_from` reads)."""
    return {
        "model": net.state_dict(),
        "optimizer": opt.state_dict(),
        "step": step,
        "elapsed": elapsed,
        "epochs": rows,
        "rng": rng.bit_generator.state,
        "torch_rng": torch.get_rng_state(),
        "config": config,
    }


def train(cfg: Config, resume: bool = False, device: str = "cpu", quiet: bool = False) -> dict:
    """Run (or resume) training; returns the summary written to ``summary.json``."""
    rc = cfg.run
    if rc.threads:
        torch.set_num_threads(rc.threads)
    out = (
        ROOT / rc.out_dir / rc.name
        if not Path(rc.out_dir).is_absolute()
        else Path(rc.out_dir) / rc.name
    )
    cache = ROOT / rc.cache_dir if not Path(rc.cache_dir).is_absolute() else Path(rc.cache_dir)
    out.mkdir(parents=True, exist_ok=True)
    commit = git_commit()  # the code the run starts from
    if rc.init_from and not resume and not _resolve(rc.init_from).is_file():
        raise ValueError(f"init_from checkpoint not found: {_resolve(rc.init_from)}")
    t_prep = time.time()
    bar = None if quiet else tqdm(desc="cutting patches", unit="mesh", leave=False)

    def prog(i, total, name):
        if bar is not None:
            bar.total = total
            bar.update(1)

    train_set = build_patches(cfg.data, "train", cache, prog)
    scan_set = build_scan_patches(cfg.data, cache, prog)
    if scan_set is not None and cfg.loss.saliency_weighted:
        raise ValueError("data.scan_patches_per_mesh needs loss.saliency_weighted = false")
    val_split = "train" if cfg.data.synthetic else "val"
    val_set = build_patches(cfg.data, val_split, cache, prog)
    if bar is not None:
        bar.close()
    val_meshes = load_meshes(cfg.data, val_split)
    validator = Validator(cfg, val_set, val_meshes)
    prep_seconds = time.time() - t_prep

    torch.manual_seed(rc.seed)
    net = PCSNet(cfg.model).to(device)
    init_info: dict | None = None
    if rc.train_only:
        for name, p in net.named_parameters():
            p.requires_grad_(name.startswith(rc.train_only))
        if not any(p.requires_grad for p in net.parameters()):
            raise ValueError(f"train_only = {rc.train_only!r} matches no parameter")
    opt = torch.optim.Adam([p for p in net.parameters() if p.requires_grad], lr=rc.lr)
    step, elapsed, epoch_rows = 0, 0.0, []
    rng = np.random.default_rng(rc.seed)
    ckpt = out / "last.pt"
    if resume and ckpt.is_file():
        state = resume_from(ckpt, cfg.to_dict(), net, opt, rng, device)
        step, elapsed, epoch_rows = state["step"], state["elapsed"], state["epochs"]
        init_info = state.get("init_from")
    else:
        if not resume:
            clear_run_files(out)
        if rc.init_from:
            init_info = init_weights(net, cfg.model, rc.init_from, device)

    def snapshot() -> dict:
        return {
            **run_state(net, opt, step, clock.elapsed, epoch_rows, rng, cfg.to_dict()),
            "model_config": asdict(cfg.model),
            **({"init_from": init_info} if init_info else {}),
        }

    log_path = out / "log.csv"
    pbar = (
        None if quiet else tqdm(total=rc.steps, initial=step, desc=f"train {rc.name}", unit="step")
    )
    clock = TrainClock(elapsed, rc.checkpoint_minutes)
    running: dict[str, float] = {}
    net.train()
    while step < rc.steps:
        t = temperature(step / rc.steps, start=rc.t_start)
        lr = cosine_lr(rc, step)
        for g in opt.param_groups:
            g["lr"] = lr
        n_iid = len(train_set.clean)
        n_all = n_iid + (0 if scan_set is None else len(scan_set.noisy))
        pick = rng.integers(0, n_all, rc.batch_size)
        iid = pick[pick < n_iid]
        noisy, target = augment(
            train_set.clean[iid],
            train_set.scale[iid],
            cfg.data.noise_max,
            rng,
            canonical=cfg.model.canonical,
        )
        if len(iid) < len(pick):  # rows past the i.i.d. patches are scan-like pairs
            rows = pick[pick >= n_iid] - n_iid
            pair = augment_pairs(
                scan_set.noisy[rows], scan_set.clean[rows], rng, canonical=cfg.model.canonical
            )
            noisy, target = np.concatenate([noisy, pair[0]]), np.concatenate([target, pair[1]])
        x = torch.from_numpy(noisy).to(device)
        y = torch.from_numpy(target).to(device)
        w = None
        if cfg.loss.saliency_weighted and train_set.saliency is not None:
            sal = saliency_weights(train_set.saliency[pick], cfg.loss.saliency_power)
            w = torch.from_numpy(sal).to(device)
        q, _, _ = net(x, t)
        loss, terms = total_loss(
            q,
            y,
            cfg.loss.alpha,
            cfg.loss.beta,
            cfg.loss.rep_radius,
            w,
            gamma=cfg.loss.gamma,
            uni_scale=cfg.loss.uni_scale,
            uni_two_sided=cfg.loss.uni_two_sided,
        )
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        step += 1
        for k, v in terms.items():
            running[k] = running.get(k, 0.0) + v
        running["n"] = running.get("n", 0) + 1
        if pbar is not None:
            pbar.update(1)
            pbar.set_postfix(loss=f"{terms['loss']:.2e}", t=f"{t:.2f}")
        if step % rc.steps_per_epoch == 0 or step == rc.steps:
            clock.lap()
            metrics = validator.run(net, temperature(step / rc.steps, start=rc.t_start), device)
            cnt = running.pop("n")
            row = {
                "epoch": len(epoch_rows) + 1,
                "step": step,
                "seconds": round(clock.elapsed, 1),
                "temperature": round(t, 4),
                "lr": lr,
            }
            row.update({k: v / cnt for k, v in running.items()})
            row.update({"val_" + k: v for k, v in metrics.items()})
            epoch_rows.append(row)
            running = {}
            _write_log(log_path, epoch_rows)
            if pbar is not None:
                pbar.write(
                    f"epoch {row['epoch']} step {step}: loss {row['loss']:.3e} "
                    f"val chamfer {metrics['chamfer']:.3e} p2f {metrics['p2f']:.4f} "
                    f"cv {metrics['spacing_cv']:.3f} (hard p2f {metrics['hard_p2f']:.4f})"
                )
        clock.checkpoint(ckpt, snapshot, final=step == rc.steps)
    if pbar is not None:
        pbar.close()
    elapsed = clock.elapsed
    summary = run_summary(
        rc.name, step, elapsed, prep_seconds, train_set, val_set, epoch_rows, cfg, commit, device
    )
    summary["fps_reference"] = validator.reference
    if init_info:
        summary["init_from"] = init_info
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    return summary


def run_summary(
    name: str,
    step: int,
    elapsed: float,
    prep_seconds: float,
    train_set: PatchSet,
    val_set: PatchSet,
    rows: list[dict],
    cfg,
    commit: str,
    device: str,
) -> dict:
    """The fields every training summary (``summary.json``) has, in this order."""
    return {
        "name": name,
        "steps": step,
        "train_seconds": round(elapsed, 1),
        "prep_seconds": round(prep_seconds, 1),
        "train_patches": int(len(train_set.clean)),
        "val_patches": int(len(val_set.clean)),
        "train_meshes": train_set.names,
        "val_meshes": val_set.names,
        "final": rows[-1] if rows else {},
        "config": cfg.to_dict(),
        **({"config_file": cfg.source} if getattr(cfg, "source", "") else {}),
        "commit": commit,
        "device": device,
        "threads": torch.get_num_threads(),
    }


def init_weights(net: PCSNet, model_cfg: ModelConfig, path: str, device: str) -> dict:
    """Load the model weights of checkpoint ``path`` (relative to the repository root unless
    absolute) into ``net`` for fine-tuning; the network sizes must match. Returns where the
    weights came from (path, step, name of that run) for the summary."""
    p = _resolve(path)
    if not p.is_file():
        raise ValueError(f"init_from checkpoint not found: {p}")
    state = read_checkpoint(p, device)
    # refinement steps may be added to a model trained without them: they start at zero
    theirs_cfg = state["model_config"]
    own = {k: v for k, v in asdict(model_cfg).items() if not k.startswith("refine")}
    theirs = {k: v for k, v in theirs_cfg.items() if not k.startswith("refine")}
    if own != theirs or theirs_cfg["refine"] > model_cfg.refine:
        raise ValueError(f"init_from checkpoint {p} has other model sizes than [model]")
    missing, unexpected = net.load_state_dict(state["model"], strict=False)
    if unexpected or any(not k.startswith("refine.") for k in missing):
        bad = missing or unexpected
        raise ValueError(f"init_from checkpoint {p} does not fit the model: {bad}")
    return {
        "path": path,
        "step": state.get("step"),
        "run": (state.get("config") or {}).get("run", {}).get("name"),
    }


def _resolve(path: str) -> Path:
    return Path(path) if Path(path).is_absolute() else ROOT / path


def _write_log(path: Path, rows: list[dict]) -> None:
    keys = list(rows[0].keys())
    for r in rows:
        keys += [k for k in r if k not in keys]
    tmp = path.with_suffix(".tmp")
    with open(tmp, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=keys)
        w.writeheader()
        w.writerows(rows)
    os.replace(tmp, path)
