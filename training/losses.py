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


def fps_spacing(clean: torch.Tensor, m: int) -> torch.Tensor:
    """Mean nearest-neighbour spacing ``(B,)`` of m farthest points of each clean patch: the
    spacing an even sampling of the patch has, the target of the uniformity loss."""
    with torch.no_grad():
        b, n, _ = clean.shape
        d = torch.full((b, n), float("inf"), device=clean.device, dtype=clean.dtype)
        cur = torch.zeros(b, dtype=torch.long, device=clean.device)
        picked = []
        rows = torch.arange(b, device=clean.device)
        for _ in range(m):
            p = clean[rows, cur]
            picked.append(p)
            d = torch.minimum(d, ((clean - p.unsqueeze(1)) ** 2).sum(-1))
            cur = d.argmax(dim=1)
        sel = torch.stack(picked, dim=1)
        dd = sq_dist(sel, sel)
        eye = torch.eye(m, dtype=torch.bool, device=clean.device).unsqueeze(0)
        return dd.masked_fill(eye, float("inf")).amin(dim=2).sqrt().mean(dim=1)


def uniformity_loss(
    q: torch.Tensor, spacing: torch.Tensor, two_sided: bool = False
) -> torch.Tensor:
    """Mean over Q' of max(0, h − d)², d the distance to the nearest other output point and
    ``spacing : (B,)`` the target h. Unlike L_rep (whose pull grows with d) it acts only on
    spacings shorter than h, and hardest on the shortest. ``two_sided``: (h − d)², which
    also pulls in points whose nearest neighbour is farther than h (the spread of d around
    h, the spacing's variance when h is its mean)."""
    d = sq_dist(q, q)
    eye = torch.eye(q.shape[1], dtype=torch.bool, device=q.device).unsqueeze(0)
    d = torch.sqrt(d.masked_fill(eye, float("inf")).amin(dim=2) + 1e-12)
    gap = spacing.unsqueeze(1) - d
    return (gap**2 if two_sided else torch.relu(gap) ** 2).mean()


def total_loss(
    q: torch.Tensor,
    clean: torch.Tensor,
    alpha: float,
    beta: float,
    rep_radius: float,
    weight: torch.Tensor | None = None,
    gamma: float = 0.0,
    uni_scale: float = 1.0,
    uni_two_sided: bool = False,
) -> tuple[torch.Tensor, dict[str, float]]:
    """L = α·L_r + L_sp + β·L_rep (Eq. 9), plus γ·L_uni when ``gamma`` > 0 (target spacing
    ``uni_scale`` × the FPS spacing of the clean patch, one- or two-sided: see
    :func:`uniformity_loss`); returns the loss and its terms."""
    lr = reconstruction_loss(q, clean)
    lsp = spread_loss(q, clean, weight)
    lrep = repulsion_loss(q, rep_radius)
    loss = alpha * lr + lsp + beta * lrep
    terms = {"l_r": lr.item(), "l_sp": lsp.item(), "l_rep": lrep.item()}
    if gamma > 0:
        luni = uniformity_loss(q, uni_scale * fps_spacing(clean, q.shape[1]), uni_two_sided)
        loss = loss + gamma * luni
        terms["l_uni"] = luni.item()
    return loss, {"loss": loss.item(), **terms}
