"""PCS-Net (paper section 3.2) in PyTorch: feature extractor f, T-Softmax simplification and
double-scale resampling. Tensors are channels-last: ``(B, n, C)``.

Edge layers use the split form W·[c, nb − c] = W_c·c + W_n·nb: the per-point projections
run before the neighbour gather, so the (B, n, k, C) edge tensor is only built for the few
growth channels (same function class as the concatenated edge feature, far less memory).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn


@dataclass
class ModelConfig:
    """Sizes of the network; recorded in checkpoints and in the ONNX metadata."""

    n: int = 1024  # points per input patch
    m: int = 128  # points per output patch
    k: int = 16  # neighbours in feature space
    base: int = 24  # width of the first 1x1 layer
    growth: int = 12  # growth rate of the dense layers
    layers: int = 3  # dense layers per block
    blocks: int = 2  # dense blocks
    compress: int = 48  # width of the compression layer between blocks
    head: int = 256  # hidden width of the score head
    # inputs in each patch's principal frame (normal along z; pcsnet.patches.canonical_rotations)
    canonical: bool = False
    # one kNN search per extractor (on the first block's input), reused by every block: the
    # n×n top-k is the dearest operation of inference
    share_knn: bool = False
    # edge layers: "dense" (MPU-style: each layer of a block sees the edge features of the
    # layers before it, :class:`DenseEdgeBlock`) or "pooled" (each layer is one EdgeConv whose
    # input is the point features pooled by the layers before it, :class:`PooledEdgeBlock`:
    # no edge tensor but one gathered projection per layer, reduced at once)
    edge: str = "dense"
    # neighbourhoods: "exact" (the k nearest points, one n×n top-k) or "strata" (the points
    # split by index into k strided strata, j ≡ g mod k; the nearest point of each stratum:
    # an argmin over n/k entries, which onnxruntime runs about three times faster than the
    # top-k; the point itself is the nearest of its own stratum). See :func:`strata_indices`
    knn: str = "exact"
    # neighbour-aware refinement steps after the resampling offsets (0: Q' of the paper's
    # Eq. 8); see :class:`RefineStep`
    refine: int = 0
    refine_width: int = 128
    # the refinement moves points only in the patch's plane (x, y of the principal frame;
    # a lab option: experiments/results-history.md)
    refine_tangent: bool = False
    # each refinement step also sees the input points around its output point (their
    # Gaussian-weighted count and mean shift at widths REFINE_INPUT_SCALES): where the surface is
    refine_inputs: bool = False
    # each refinement move keeps only its part in the local tangent plane of the input surface
    # (normal from the Gaussian-weighted covariance of the input points around the output
    # point, width REFINE_NORMAL_SCALE): the moves even the spacing along the surface and
    # leave the network's height above it as it was
    refine_surface: bool = False
    # with refine_surface: each move is scaled by a gate that is 1 where the input points
    # around the output point spread in two directions (a surface at the kernel's width) and
    # 0 where they spread in one (a strip or a thin tube seen from afar, unlike any training
    # patch): smoothstep of λ2/λ3 of their covariance over REFINE_GATE
    refine_gate: bool = False
    # with refine_surface: after the tangential move, the point is put back at the height it
    # had above the local input surface (the weighted mean and normal of the input points,
    # re-estimated where the move ends), so a move follows the surface where it curves
    refine_follow: bool = False
    # with refine_surface: "step" estimates the local normal (and gate) where each step
    # starts; "once" estimates them at Q'₀ and every step reuses them (the steps move points
    # a fraction of their spacing along the surface: half the graph of two steps goes)
    refine_frame: str = "step"

    def __post_init__(self) -> None:
        if self.edge not in ("dense", "pooled"):
            raise ValueError(f'model.edge must be "dense" or "pooled", not {self.edge!r}')
        if self.knn not in ("exact", "strata"):
            raise ValueError(f'model.knn must be "exact" or "strata", not {self.knn!r}')
        if self.knn == "strata" and (self.n % self.k or self.m % self.k):
            raise ValueError(
                f"model.knn = strata needs n ({self.n}) and m ({self.m}) divisible by k ({self.k})"
            )
        if self.refine_frame not in ("step", "once"):
            raise ValueError(
                f'model.refine_frame must be "step" or "once", not {self.refine_frame!r}'
            )
        if self.refine_frame == "once" and self.refine_follow:
            raise ValueError('model.refine_follow needs refine_frame = "step"')


def knn_distances(x: torch.Tensor) -> torch.Tensor:
    """Ranking distances ``(B, n, n) float64`` of the rows of ``x : (B, n, C)``: entry
    (b, i, j) is |x_j|² − 2·x_i·x_j, which is |x_i − x_j|² less the |x_i|² term that is the
    same along row i (one n×n add fewer).

    Computed in float64: the |a|² − 2a·b + |b|² form loses digits to cancellation in
    float32. The features themselves are float32, and their last bits depend on the CPU's
    kernels, so two runtimes can still order a near-tie differently
    (:mod:`model_export.parity` checks that such flips are ties)."""
    x = x.double()
    sq = (x * x).sum(-1, keepdim=True)
    # [x_i, 1]·[−2x_j, |x_j|²] in one matmul: adding |x_j|² over the rows as a separate
    # broadcast costs onnxruntime more than the matmul itself
    ones = torch.ones_like(sq)
    return torch.bmm(torch.cat([x, ones], -1), torch.cat([x * -2.0, sq], -1).transpose(1, 2))


def knn_indices(x: torch.Tensor, k: int, sort: bool = True) -> torch.Tensor:
    """Indices ``(B, n, k) int64`` of the k nearest rows of ``x : (B, n, C)`` by
    :func:`knn_distances`; with ``sort`` they are nearest first (itself first), without it in
    no particular order (a cheaper top-k: the network pools over neighbours, so their order
    does not matter)."""
    return torch.topk(knn_distances(x), k, dim=-1, largest=False, sorted=sort).indices


def strata_distances(x: torch.Tensor, k: int) -> torch.Tensor:
    """The :func:`knn_distances` of ``x : (B, n, C)`` as ``(B, n, k, n/k) float64``: entry
    (b, i, g, a) is the distance from row i to point j = a·k + g, the a-th member of the g-th
    of k strided strata (n must be a multiple of k). The right-hand operand is reordered
    before the matmul, so the n×n matrix is never permuted."""
    b, n, c = x.shape
    s = n // k
    x = x.double()
    sq = (x * x).sum(-1, keepdim=True)
    ones = torch.ones_like(sq)
    rhs = torch.cat([x * -2.0, sq], -1)  # (B, n, C + 1), point j = a·k + g
    rhs = rhs.reshape(b, s, k, c + 1).transpose(1, 2).reshape(b, n, c + 1)  # row g·s + a
    return torch.bmm(torch.cat([x, ones], -1), rhs.transpose(1, 2)).reshape(b, n, k, s)


def strata_indices(x: torch.Tensor, k: int) -> torch.Tensor:
    """Indices ``(B, n, k) int64``: entry (b, i, g) is the point nearest to row i of
    ``x : (B, n, C)`` among the points j ≡ g (mod k), the g-th of k strided strata, by an
    argmin over :func:`strata_distances`. Row i's own stratum gives i itself. Strided strata
    sample the whole patch whatever the order of its points; the pipeline's patches are in
    random order anyway. Exact ties happen only between equal points, whose features are
    equal too."""
    member = strata_distances(x, k).argmin(-1)  # (B, n, k): a of the nearest point of stratum g
    return strata_member_indices(member, k)


def strata_member_indices(member: torch.Tensor, k: int) -> torch.Tensor:
    """Point indices ``(B, n, k)`` of the stratum members ``member : (B, n, k)`` (entry g is
    the a of point a·k + g)."""
    return member * k + torch.arange(k, device=member.device)


def neighbor_rows(x: torch.Tensor, k: int, knn: str = "exact") -> torch.Tensor:
    """Row numbers ``(B, k, n)`` of the k neighbours of each row of ``x : (B, n, C)``
    (``knn``: "exact" the k nearest, "strata" :func:`strata_indices`) in the ``(B·n, C)``
    table of a per-point tensor, neighbour-major: entry ``(b, j, i)`` is the j-th neighbour
    of point i of patch b. Computed once per search and shared by every gather that uses
    it."""
    b, n, _ = x.shape
    if knn == "strata":
        idx = strata_indices(x, k).transpose(1, 2)  # (B, k, n)
    else:
        idx = knn_indices(x, k, sort=False).transpose(1, 2)
    offset = (torch.arange(b, device=x.device) * n).view(-1, 1, 1)
    return idx + offset


def gather_neighbours(feat: torch.Tensor, rows: torch.Tensor, channels: int) -> torch.Tensor:
    """``feat : (B, n, C)`` with C = ``channels``, ``rows`` from :func:`neighbor_rows` → edge
    tensor ``(B, k, n, C)`` (neighbour axis before the point axis).

    One Gather from the flattened table; the neighbour-major layout makes the per-point
    terms that are added to every edge a broadcast over an outer axis, and the pooling a
    reduction over an outer axis, both of which onnxruntime runs at the speed of a plain
    elementwise pass (a broadcast over the inner neighbour axis is several times slower).
    ``channels`` is the module's own width, not read from the tensor, so that the exported
    graph has a constant table shape instead of shape arithmetic around every gather."""
    return torch.nn.functional.embedding(rows, feat.reshape(-1, channels))


class EdgeBlock(nn.Module):
    """What the edge blocks share: their neighbourhood size and search, and the neighbour rows
    of a forward pass (searched on the block's input unless the extractor passes shared
    ones)."""

    def __init__(self, k: int, knn: str) -> None:
        super().__init__()
        self.k = k
        self.knn = knn

    def neighbour_rows(
        self, x: torch.Tensor, rows: torch.Tensor | None, k: int | None
    ) -> tuple[torch.Tensor, int]:
        if rows is None:
            k = min(self.k, x.shape[1])
            rows = neighbor_rows(x, k, self.knn)
        return rows, k


class DenseEdgeBlock(EdgeBlock):
    """MPU-style dense block: kNN in feature space, ``layers`` edge layers with growth rate g
    and dense concatenation, max over neighbours. ``(B, n, C_in) → (B, n, C_in + layers·g)``."""

    def __init__(self, c_in: int, growth: int, layers: int, k: int, knn: str = "exact") -> None:
        super().__init__(k, knn)
        self.center = nn.ModuleList(nn.Linear(c_in, growth) for _ in range(layers))
        self.neigh = nn.ModuleList(nn.Linear(c_in, growth, bias=False) for _ in range(layers))
        self.dense = nn.ModuleList(
            nn.Linear(i * growth, growth, bias=False) for i in range(1, layers)
        )

    def forward(
        self, x: torch.Tensor, rows: torch.Tensor | None = None, k: int | None = None
    ) -> torch.Tensor:
        rows, k = self.neighbour_rows(x, rows, k)
        grown: list[torch.Tensor] = []
        for i, (wc, wn) in enumerate(zip(self.center, self.neigh, strict=True)):
            # edge (b, j, i) = W_n·x_nb(j) + W_c·x_i: the centre term broadcast over j
            z = gather_neighbours(wn(x), rows, wn.out_features) + wc(x).unsqueeze(1)
            if grown:
                # dense[i-1] applied to cat(grown), one column slice per earlier layer: the
                # same sum without building the (B, k, n, i·g) concatenation
                w = self.dense[i - 1].weight
                g = w.shape[0]
                for j, prev in enumerate(grown):
                    z = z + torch.nn.functional.linear(prev, w[:, j * g : (j + 1) * g])
            grown.append(torch.relu(z))
        return torch.cat([x, *(h.amax(dim=1) for h in grown)], dim=-1)


class PooledEdgeBlock(EdgeBlock):
    """DGCNN-style block with dense connections between pooled layers: layer i sees
    u = cat(x, y_1, …, y_{i−1}) and gives y_i = max_j ReLU(W·[u_c, u_j − u_c] + b) over the k
    neighbours j of each point c. ``(B, n, C_in) → (B, n, C_in + layers·g)``.

    In split form W·[u_c, u_j − u_c] = W_c·u_c + W_n·u_j, and since ReLU(a + ·) is monotone
    the maximum moves inside it: y_i = ReLU(W_c·u_c + b + max_j W_n·u_j). So a layer costs
    one gathered (B, k, n, g) projection and its maximum; no edge feature is ever built."""

    def __init__(self, c_in: int, growth: int, layers: int, k: int, knn: str = "exact") -> None:
        super().__init__(k, knn)
        widths = [c_in + i * growth for i in range(layers)]
        self.center = nn.ModuleList(nn.Linear(c, growth) for c in widths)
        self.neigh = nn.ModuleList(nn.Linear(c, growth, bias=False) for c in widths)

    def forward(
        self, x: torch.Tensor, rows: torch.Tensor | None = None, k: int | None = None
    ) -> torch.Tensor:
        rows, k = self.neighbour_rows(x, rows, k)
        feats = [x]
        for wc, wn in zip(self.center, self.neigh, strict=True):
            u = torch.cat(feats, dim=-1) if len(feats) > 1 else x
            pooled = gather_neighbours(wn(u), rows, wn.out_features).amax(dim=1)
            feats.append(torch.relu(wc(u) + pooled))
        return torch.cat(feats, dim=-1)


EDGE_BLOCKS = {"dense": DenseEdgeBlock, "pooled": PooledEdgeBlock}


class FeatureExtractor(nn.Module):
    """f(·): 1x1 layer to ``base`` channels, then dense blocks with compression layers
    between them; all block outputs concatenated. ``(B, n, 3) → (B, n, out_channels)``."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.stem = nn.Linear(3, cfg.base)
        self.blocks = nn.ModuleList()
        self.compress = nn.ModuleList()
        c = cfg.base
        total = cfg.base
        for b in range(cfg.blocks):
            c_in = c if b == 0 else cfg.compress
            if b > 0:
                self.compress.append(nn.Linear(c, cfg.compress))
            self.blocks.append(EDGE_BLOCKS[cfg.edge](c_in, cfg.growth, cfg.layers, cfg.k, cfg.knn))
            c = c_in + cfg.layers * cfg.growth
            total += c
        self.out_channels = total
        self.share_knn = cfg.share_knn
        self.k = cfg.k
        self.knn = cfg.knn

    def forward(self, pts: torch.Tensor) -> torch.Tensor:
        x = torch.relu(self.stem(pts))
        outs = [x]
        k = min(self.k, x.shape[1])
        rows = neighbor_rows(x, k, self.knn) if self.share_knn else None
        for b, block in enumerate(self.blocks):
            inp = x if b == 0 else torch.relu(self.compress[b - 1](x))
            x = block(inp, rows, k)
            outs.append(x)
        return torch.cat(outs, dim=-1)


# Kernel widths of the refinement's spacing features, in the patch frame (unit radius; the m
# output points of a patch lie about 0.2 apart)
REFINE_SCALES = (0.1, 0.2, 0.4)
# Kernel widths of the input-point features of a refinement step (``refine_inputs``)
REFINE_INPUT_SCALES = (0.05, 0.1)
# Kernel width of the local normals of ``refine_surface`` (patch frame): wide enough that the
# input noise (about 0.1 of the patch radius at 1% of the shape's radius) does not tilt them
REFINE_NORMAL_SCALE = 0.25
# Repeated squarings of the normal's iteration matrix (2^5 = 32 power-iteration steps)
REFINE_NORMAL_SQUARINGS = 5
# Range of λ2/λ3 over which ``refine_gate`` opens (0 below, 1 above). On val patches 99% of
# the output points have λ2/λ3 > 0.38 (σ = 0) and > 0.45 (σ = 1%); along a torus of tube
# 0.3 and major radius 2-5 cut into two patches, the median is 0.08-0.24
REFINE_GATE = (0.2, 0.35)


def sq_dists(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Squared distances ``(B, A, N)`` of the rows of ``a : (B, A, 3)`` and ``b : (B, N, 3)``
    as |a|² − 2a·b + |b|² (one matmul; the broadcast difference builds a (B, A, N, 3) tensor
    that costs onnxruntime several times more), clamped at 0 against rounding. The
    refinement's kernels only need them to a few digits."""
    ab = torch.bmm(a, b.transpose(1, 2))
    d2 = (a * a).sum(-1, keepdim=True) - 2.0 * ab + (b * b).sum(-1).unsqueeze(1)
    return torch.clamp(d2, min=0.0)


def local_moments(
    q: torch.Tensor, pts: torch.Tensor, scale: float
) -> tuple[torch.Tensor, torch.Tensor]:
    """Mean ``(B, m, 3)`` and covariance ``(B, m, 3, 3)`` of the input points
    ``pts : (B, n, 3)`` weighted by exp(−|q − p|² / scale²) around each row of
    ``q : (B, m, 3)``."""
    b, m, _ = q.shape
    d2 = sq_dists(q, pts)  # (B, m, n)
    w = torch.exp(d2 * (-1.0 / (scale * scale)))
    rho = w.sum(-1, keepdim=True) + 1e-12
    outer = (pts.unsqueeze(-1) * pts.unsqueeze(-2)).reshape(b, -1, 9)
    moments = torch.bmm(w, torch.cat([pts, outer], -1)) / rho  # (B, m, 12)
    mean = moments[..., :3]
    cov = moments[..., 3:].reshape(b, m, 3, 3) - mean.unsqueeze(-1) * mean.unsqueeze(-2)
    return mean, cov


def trace_of(c: torch.Tensor) -> torch.Tensor:
    """Traces ``(...)`` of ``c : (..., 3, 3)`` (one product with the identity and a sum)."""
    return (c * torch.eye(3, dtype=c.dtype, device=c.device)).sum((-1, -2))


def planar_gate(c: torch.Tensor, nrm: torch.Tensor) -> torch.Tensor:
    """``refine_gate``'s factor ``(B, m, 1)`` from the covariance ``c : (B, m, 3, 3)`` and its
    smallest-eigenvalue eigenvector ``nrm``: λ1 = nᵀ C n, then λ2 and λ3 as the roots of
    x² − (tr C − λ1)·x + (E2 − λ1·(tr C − λ1)) (E2: the sum of C's principal 2×2 minors),
    and the smoothstep of λ2/λ3 over REFINE_GATE."""
    lam1 = (nrm.unsqueeze(-1) * c * nrm.unsqueeze(-2)).sum((-1, -2))
    # as whole-matrix reductions (a handful of graph nodes instead of one per entry): the
    # trace, and E2 = ((tr C)² − tr(C·C))/2 with tr(C·C) = Σ_ij c_ij c_ji
    trace = trace_of(c)
    e2 = 0.5 * (trace * trace - (c * c.transpose(-1, -2)).sum((-1, -2)))
    rest = trace - lam1  # λ2 + λ3
    prod = e2 - lam1 * rest  # λ2·λ3
    disc = torch.sqrt(torch.clamp(rest * rest - 4.0 * prod, min=0.0))
    ratio = (rest - disc) / (rest + disc + 1e-20)  # λ2 / λ3
    lo, hi = REFINE_GATE
    t = torch.clamp((ratio - lo) / (hi - lo), 0.0, 1.0)
    return (t * t * (3.0 - 2.0 * t)).unsqueeze(-1).detach()


def surface_frame(
    q: torch.Tensor, pts: torch.Tensor, gate: bool
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
    """The input surface ``pts`` around each row of ``q``: its local weighted mean
    ``(B, m, 3)`` and normal ``(B, m, 3)`` at width REFINE_NORMAL_SCALE and, with ``gate``,
    the :func:`planar_gate` factor ``(B, m, 1)`` there (else None)."""
    mean, cov = local_moments(q, pts, REFINE_NORMAL_SCALE)
    nrm = normal_of(cov)
    return mean, nrm, (planar_gate(cov, nrm) if gate else None)


def normal_of(cov: torch.Tensor) -> torch.Tensor:
    """Unit normals ``(B, m, 3)``: the smallest-eigenvalue eigenvectors of the local
    covariances ``cov : (B, m, 3, 3)`` (:func:`local_moments`), by power iteration on
    A = tr(C)·I − C (same eigenvectors, the order reversed; A is positive semi-definite), run
    as repeated squarings of A scaled to unit trace. A ≈ c·n nᵀ after them, so its column of
    largest diagonal entry is along n. The sign is arbitrary. No gradient flows through the
    normals: they are geometry of the input, not a learned quantity."""
    b, m = cov.shape[:2]
    eye = torch.eye(3, dtype=cov.dtype, device=cov.device)
    a = trace_of(cov)[..., None, None] * eye - cov
    for _ in range(REFINE_NORMAL_SQUARINGS):
        a = a / (trace_of(a)[..., None, None] + 1e-20)
        a = a @ a
    diag = (a * eye).sum(-1)  # (B, m, 3)
    j = diag.argmax(-1, keepdim=True).unsqueeze(-1).expand(b, m, 1, 3)
    col = torch.gather(a.transpose(-1, -2), 2, j).squeeze(2)  # column j of A
    return (col / (col.norm(dim=-1, keepdim=True) + 1e-20)).detach()


class RefineStep(nn.Module):
    """One neighbour-aware refinement of the output points (our addition to the paper's
    resampling): each point q_i sees, for each kernel width s, the Gaussian-weighted count
    ρ_i = Σ_j w_ij and mean shift Σ_j w_ij (q_j − q_i) of the other output points of its patch
    (w_ij = exp(−|q_i − q_j|² / s²)), next to its fused feature; an MLP turns them into an
    offset. The features are smooth in the positions (no top-k whose near-ties could break
    differently in torch and onnxruntime). The last layer starts at zero, so a model
    fine-tuned with new steps starts from the outputs it had."""

    def __init__(
        self,
        c_in: int,
        width: int,
        tangent: bool = False,
        inputs: bool = False,
        surface: bool = False,
        gate: bool = False,
        follow: bool = False,
    ) -> None:
        super().__init__()
        self.tangent = tangent
        self.inputs = inputs
        self.surface = surface
        self.gate = gate
        self.follow = follow
        extra = 4 * len(REFINE_SCALES) + (4 * len(REFINE_INPUT_SCALES) if inputs else 0)
        self.mlp = mlp([c_in + extra, width, 64, 3])
        # −1/s² of each kernel width, shaped to scale a (B, widths, m, m) stack; not a weight
        inv = torch.tensor([-1.0 / (s * s) for s in REFINE_SCALES]).view(1, -1, 1, 1)
        self.register_buffer("inv_scales", inv, persistent=False)
        nn.init.zeros_(self.mlp[-1].weight)
        nn.init.zeros_(self.mlp[-1].bias)

    def forward(
        self,
        q: torch.Tensor,
        feat: torch.Tensor,
        pts: torch.Tensor | None = None,
        frame: tuple[torch.Tensor, torch.Tensor | None] | None = None,
    ) -> torch.Tensor:
        """``frame``: (normal, gate) of :func:`surface_frame` to use instead of estimating
        them at ``q`` (``refine_frame = "once"``)."""
        d2 = sq_dists(q, q)  # (B, m, m)
        # all kernel widths at once, as a (B, widths, m, m) stack (a few graph nodes for all
        # of them); per width and point: ρ_i − 1 (the self term w_ii = 1 left out) and
        # Σ_j w_ij (q_j − q_i) = (W q)_i − ρ_i q_i, in the order ρ, shift of each width
        w = torch.exp(d2.unsqueeze(1) * self.inv_scales.to(q.dtype))
        rho = w.sum(-1, keepdim=True)  # (B, widths, m, 1)
        qs = q.unsqueeze(1)
        spacing = torch.cat([rho - 1.0, torch.matmul(w, qs) - rho * qs], -1)  # (.., m, 4)
        parts = [feat, spacing.transpose(1, 2).flatten(2)]  # (B, m, 4·widths)
        if self.inputs:
            # the input points near q_i: their weighted count, and the move to their weighted
            # mean (a mean-shift step toward the surface they sample)
            d2p = sq_dists(q, pts)  # (B, m, n)
            for s in REFINE_INPUT_SCALES:
                w = torch.exp(d2p * (-1.0 / (s * s)))
                rho = w.sum(-1, keepdim=True)
                parts += [rho, (torch.bmm(w, pts) - rho * q) / (rho + 1e-6)]
        step = self.mlp(torch.cat(parts, dim=-1))
        if self.tangent:  # x, y only: z is the patch normal in the principal frame
            step = step * torch.tensor([1.0, 1.0, 0.0], dtype=step.dtype, device=step.device)
        if self.surface:  # the move's part in the local tangent plane of the input surface
            if frame is None:
                mean, nrm, gate = surface_frame(q, pts, self.gate)
            else:
                nrm, gate = frame
            step = step - (step * nrm).sum(-1, keepdim=True) * nrm
            if gate is not None:
                step = step * gate
            if self.follow:
                height = ((q - mean) * nrm).sum(-1, keepdim=True).detach()
                moved = q + step
                mean2, cov2 = local_moments(moved, pts, REFINE_NORMAL_SCALE)
                nrm2 = normal_of(cov2)
                # the sign of a normal is arbitrary: turn the new one to the old one's side
                nrm2 = nrm2 * torch.where((nrm2 * nrm).sum(-1, keepdim=True) < 0, -1.0, 1.0)
                drift = ((moved - mean2) * nrm2).sum(-1, keepdim=True).detach() - height
                return moved - drift * nrm2
        return q + step


def mlp(sizes: list[int]) -> nn.Sequential:
    """Shared (per-point) MLP with ReLU between layers and a linear last layer."""
    mods: list[nn.Module] = []
    for i in range(len(sizes) - 1):
        mods.append(nn.Linear(sizes[i], sizes[i + 1]))
        if i < len(sizes) - 2:
            mods.append(nn.ReLU())
    return nn.Sequential(*mods)


class PCSNet(nn.Module):
    """Per-patch PCS-Net. ``forward(P' : (B, n, 3), t) → (Q', R', S)`` with Q', R' ``(B, m, 3)``
    and the sampling matrix S ``(B, m, n)``.

    S = softmax(F1 / t) over the n points for each of the m rows (the printed Eq. 5 puts t²
    inside and outside the exponent, which cancels; dividing the logits by t is the
    temperature softmax it describes: t → 0 makes each row one-hot). ``hard=True`` replaces S
    by the one-hot of its row-wise argmax (R' ⊂ P' exactly). The same f serves F1, F2 and F3.
    """

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.f = FeatureExtractor(cfg)
        c = self.f.out_channels
        self.score = mlp([2 * c, cfg.head, cfg.m])
        self.offset = mlp([2 * c, 128, 128, 64, 3])
        self.refine = nn.ModuleList(
            RefineStep(
                2 * c,
                cfg.refine_width,
                cfg.refine_tangent,
                cfg.refine_inputs,
                cfg.refine_surface,
                cfg.refine_gate,
                cfg.refine_follow,
            )
            for _ in range(cfg.refine)
        )

    def sampling_matrix(
        self, feat: torch.Tensor, t: float | torch.Tensor, hard: bool
    ) -> torch.Tensor:
        # score(cat(F, max F)) with its first layer split, W·[f_i, g] + b = W_f·f_i + (W_g·g + b):
        # the global half is one row per patch instead of one per point
        c = feat.shape[-1]
        first = self.score[0]
        glob = feat.amax(dim=1, keepdim=True)
        hidden = torch.nn.functional.linear(feat, first.weight[:, :c]) + torch.nn.functional.linear(
            glob, first.weight[:, c:], first.bias
        )
        logits = self.score[2:](torch.relu(hidden)).transpose(1, 2)  # (B, m, n)
        if hard:
            arg = logits.argmax(dim=-1)
            return torch.nn.functional.one_hot(arg, logits.shape[-1]).to(feat.dtype)
        return torch.softmax(logits / t, dim=-1)

    def forward(
        self, pts: torch.Tensor, t: float | torch.Tensor = 0.1, hard: bool = False
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        q, _, r, s = self.outputs(pts, t, hard)
        return q, r, s

    def outputs(
        self, pts: torch.Tensor, t: float | torch.Tensor = 0.1, hard: bool = False
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """``(Q', Q'₀, R', S)``: Q'₀ = R' + offsets (Eq. 8) before the refinement steps
        (Q' itself when the model has none)."""
        feat = self.f(pts)  # F1 = F2 = f(P')
        s = self.sampling_matrix(feat, t, hard)
        # Eq. 3 (R' = S P') and S·F2 of Eq. 7 in one matmul
        sp = torch.bmm(s, torch.cat([pts, feat], dim=-1))
        r, sf = sp[..., :3], sp[..., 3:]
        fused = torch.cat([sf, self.f(r)], dim=-1)  # Eq. 7
        q0 = q = r + self.offset(fused)  # Eq. 8
        frame = None
        if self.refine and self.cfg.refine_surface and self.cfg.refine_frame == "once":
            frame = surface_frame(q0, pts, self.cfg.refine_gate)[1:]
        for step in self.refine:
            q = step(q, fused, pts, frame)
        return q, q0, r, s


def temperature(fraction: float, start: float = 1.0, end: float = 0.1) -> float:
    """Annealing of t over training progress ``fraction`` in [0, 1]: ``start`` for the first
    60%, linear to ``end`` at 80%, then ``end`` (the paper's 1200/1600/2000 epochs)."""
    if fraction <= 0.6:
        return start
    if fraction >= 0.8:
        return end
    return start + (end - start) * (fraction - 0.6) / 0.2
