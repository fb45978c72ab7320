"""PCS-Net losses (paper Eq. 9-13). All inputs are in the patch frame.

clean : (B, n, 3) the noise-free input patch; q : (B, m, 3) the output patch.
"""

from __future__ import annotations

import torch


def sq_dist(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Pairwise squared distances ``(B, A, Bn)`` of ``a : (B, A, 3)`` and ``b : (B, Bn, 3)``."""
    return ((a.unsqueeze(2) - b.unsqueeze(1)) ** 2).sum(-1)


def reconstruction_loss(q: torch.Tensor, clean: torch.Tensor) -> torch.Tensor:
    """L_r (Eq. 10): mean over Q' of the squared distance to the nearest clean input point."""
    return sq_dist(q, clean).amin(dim=2).mean()


def spread_loss(
    q: torch.Tensor, clean: torch.Tensor, weight: torch.Tensor | None = None
) -> torch.Tensor:
    """L_sp (Eq. 11): mean over the clean input of the squared distance to the nearest point of
    Q'. With ``weight : (B, n)`` (smoothed saliency ŝ) it is the saliency loss L_s (Eq. 13)."""
    d = sq_dist(clean, q).amin(dim=2)
    if weight is not None:
        d = d * weight
    return d.mean()


def repulsion_loss(q: torch.Tensor, radius: float) -> torch.Tensor:
    """L_rep (Eq. 12) bounded: −mean over Q' of min(d², radius²), d the distance to the nearest
    other output point. The bound stops the term from rewarding points flung far apart."""
    d = sq_dist(q, q)
    eye = torch.eye(q.shape[1], dtype=torch.bool, device=q.device).unsqueeze(0)
    d = d.masked_fill(eye, float("inf")).amin(dim=2)
    return -torch.clamp(d, max=radius * radius).mean()


def total_loss(
    q: torch.Tensor,
    clean: torch.Tensor,
    alpha: float,
    beta: float,
    rep_radius: float,
    weight: torch.Tensor | None = None,
) -> tuple[torch.Tensor, dict[str, float]]:
    """L = α·L_r + L_sp + β·L_rep (Eq. 9); returns the loss and its terms as floats."""
    lr = reconstruction_loss(q, clean)
    lsp = spread_loss(q, clean, weight)
    lrep = repulsion_loss(q, rep_radius)
    loss = alpha * lr + lsp + beta * lrep
    return loss, {"loss": loss.item(), "l_r": lr.item(), "l_sp": lsp.item(), "l_rep": lrep.item()}
