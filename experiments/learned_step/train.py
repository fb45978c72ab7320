"""A small point network that predicts the height correction of ``data.py``'s samples: a
shared MLP over the K neighbours in the fit's frame, max- and mean-pooled, then an MLP with
the cloud's σ / r. Odd in the normal (a flipped frame gives the negated correction: the
prediction is the antisymmetric part of the network's outputs on the frame and its mirror)
and trained with random turns about the normal. Checkpoints every epoch; ``--resume``
continues from the last.

.venv/bin/python experiments/learned_step/train.py --data /tmp/ls/train.npz \
    --val /tmp/ls/val.npz --out /tmp/ls/height.pt --epochs 8
"""

from __future__ import annotations

import argparse
import math
import time
from pathlib import Path

import numpy as np
import torch
from torch import nn


class HeightNet(nn.Module):
    def __init__(self, width: int = 128):
        super().__init__()
        self.point = nn.Sequential(
            nn.Conv1d(4, 64, 1), nn.ReLU(), nn.Conv1d(64, width, 1), nn.ReLU()
        )
        self.head = nn.Sequential(
            nn.Linear(2 * width + 2, 128),
            nn.ReLU(),
            nn.Linear(128, 64),
            nn.ReLU(),
            nn.Linear(64, 1),
        )

    def raw(self, x: torch.Tensor, f: torch.Tensor) -> torch.Tensor:
        r = torch.linalg.vector_norm(x[..., :2], dim=-1, keepdim=True)
        h = self.point(torch.cat([x, r], dim=-1).transpose(1, 2))
        pooled = torch.cat([h.amax(dim=2), h.mean(dim=2)], dim=1)
        return self.head(torch.cat([pooled, f], dim=1))[:, 0]

    def forward(self, x: torch.Tensor, f: torch.Tensor) -> torch.Tensor:
        mirror = x * torch.tensor([1.0, 1.0, -1.0], dtype=x.dtype)
        return 0.5 * (self.raw(x, f) - self.raw(mirror, f))


def turned(x: torch.Tensor, gen: torch.Generator) -> torch.Tensor:
    """``x`` turned by a random angle about z per sample."""
    a = torch.rand(len(x), generator=gen) * (2 * math.pi)
    c, s = torch.cos(a)[:, None], torch.sin(a)[:, None]
    u, v = x[..., 0], x[..., 1]
    return torch.stack([c * u - s * v, s * u + c * v, x[..., 2]], dim=-1)


def load(path):
    z = np.load(path)
    return torch.from_numpy(z["x"]), torch.from_numpy(z["f"]), torch.from_numpy(z["y"])


def evaluate(model, x, f, y, batch=4096):
    model.eval()
    with torch.no_grad():
        pred = torch.cat(
            [model(x[i : i + batch], f[i : i + batch]) for i in range(0, len(x), batch)]
        )
    model.train()
    return float((pred - y).abs().mean()), float(y.abs().mean())


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--data", required=True)
    ap.add_argument("--val")
    ap.add_argument("--out", required=True)
    ap.add_argument("--epochs", type=int, default=8)
    ap.add_argument("--batch", type=int, default=256)
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--clip", type=float, default=0.5)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--resume", action="store_true")
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    torch.manual_seed(0)
    x, f, y = load(a.data)
    y = y.clamp(-a.clip, a.clip)
    val = load(a.val) if a.val else None
    model = HeightNet()
    opt = torch.optim.Adam(model.parameters(), lr=a.lr)
    steps = a.epochs * (len(x) // a.batch)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, steps, eta_min=a.lr * 0.05)
    start_epoch = 0
    ckpt = Path(a.out).with_suffix(".ckpt")
    if a.resume and ckpt.exists():
        state = torch.load(ckpt)
        model.load_state_dict(state["model"]), opt.load_state_dict(state["opt"])
        sched.load_state_dict(state["sched"])
        start_epoch = state["epoch"]
    gen = torch.Generator().manual_seed(start_epoch)
    t0 = time.time()
    for epoch in range(start_epoch, a.epochs):
        order = torch.randperm(len(x), generator=gen)
        total = 0.0
        for i in range(0, len(x) - a.batch + 1, a.batch):
            b = order[i : i + a.batch]
            xb = turned(x[b], gen)
            flip = (torch.rand(len(b), generator=gen) < 0.5).float() * -2 + 1
            xb = xb * torch.stack([torch.ones_like(flip), torch.ones_like(flip), flip], 1)[:, None]
            loss = nn.functional.smooth_l1_loss(model(xb, f[b]), y[b] * flip, beta=0.02)
            opt.zero_grad()
            loss.backward()
            opt.step()
            sched.step()
            total += float(loss) * len(b)
        msg = f"epoch {epoch + 1} loss {total / len(x):.5f} min {(time.time() - t0) / 60:.1f}"
        if val is not None:
            err, base = evaluate(model, *val)
            msg += f" val |err| {err:.4f} (no correction {base:.4f})"
        print(msg, flush=True)
        torch.save(
            {
                "model": model.state_dict(),
                "opt": opt.state_dict(),
                "sched": sched.state_dict(),
                "epoch": epoch + 1,
            },
            ckpt,
        )
        torch.save(model.state_dict(), a.out)


if __name__ == "__main__":
    main()
