"""Parity of an exported graph with its torch network, exact where the computation is
continuous and tie-aware where it is discrete.

The networks pick neighbours in feature space (an argmin per stratum, or a top-k). The
features are float32, and their last bits depend on the CPU's kernels (torch's and
onnxruntime's SIMD paths round differently), so when two candidates are almost equally near,
the two runtimes can pick different ones: a discrete choice that moves the outputs by about
1e-3. Comparing outputs alone therefore fails on some CPUs and passes on others. This check
instead:

1. runs the graph with the index output of every neighbour search exposed;
2. runs torch with each search *replaced* by the graph's choice (the replay), so that both
   runtimes compute the same function of the same discrete choices, and requires the
   outputs to agree to ``atol`` (the continuous part, exact up to float32 rounding);
3. at every search, compares the graph's choice with the one torch makes itself on the
   same features: a differing choice is accepted only where the two candidates' distances
   are within ``tie_rtol`` of the row's distance scale (a true tie, :func:`tie_scale`);
4. requires torch's own, unreplayed outputs to agree to ``atol`` on every patch where no
   choice differed.

A wrong graph (a perturbed weight, a swapped input axis) fails step 2 or 3.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field

import numpy as np
import onnx
import torch

from training import model as net_module

SEARCH_OPS = ("ArgMin", "TopK")
# A differing neighbour choice counts as a tie when the two candidates' distances differ by
# at most TIE_RTOL of the row's distance scale (:func:`tie_scale`). float32 features carry
# about 7 digits, so two runtimes' distances differ by about 1e-7 of the scale; the flips
# seen between torch and onnxruntime have gaps near 2e-9. On real patches of the shipped
# model about 0.02-0.05% of the argmin choices have a runner-up this close.
TIE_RTOL = 1e-6
PARITY_ATOL = 1e-4


@dataclass
class SearchReport:
    """One neighbour search: where the graph's choice differed from torch's own."""

    op: str
    flips: int  # differing choices (argmin entries, or top-k members)
    max_gap: float  # largest distance gap of a differing choice, relative to the row scale
    patches: set[int] = field(default_factory=set)  # patches with a differing choice


@dataclass
class ParityReport:
    """What :func:`tie_aware_parity` measured (see the module docstring)."""

    replay_max_abs: float  # step 2: graph against torch with the graph's choices
    own_max_abs: float  # step 4: graph against torch's own run, on patches without flips
    searches: list[SearchReport]
    patches: int
    flipped_max_abs: float = 0.0  # graph against torch's own run, on patches with flips
    atol: float = PARITY_ATOL
    tie_rtol: float = TIE_RTOL

    @property
    def flipped_patches(self) -> set[int]:
        return set().union(*(s.patches for s in self.searches)) if self.searches else set()

    @property
    def flips(self) -> int:
        return sum(s.flips for s in self.searches)

    @property
    def max_gap(self) -> float:
        return max((s.max_gap for s in self.searches), default=0.0)

    @property
    def max_abs(self) -> float:
        """The parity error: the larger of steps 2 and 4, or inf where a differing
        neighbour choice was not a tie."""
        if not self.max_gap <= self.tie_rtol:
            return float("inf")
        return max(self.replay_max_abs, self.own_max_abs)

    def problems(self) -> list[str]:
        out = []
        if not self.replay_max_abs <= self.atol:
            out.append(
                f"outputs differ by {self.replay_max_abs:.3g} (> {self.atol:g}) with the "
                "graph's own neighbour choices replayed in torch"
            )
        if not self.max_gap <= self.tie_rtol:
            out.append(
                f"{self.flips} neighbour choices differ, the largest by a distance gap of "
                f"{self.max_gap:.3g} of the row scale (ties: <= {self.tie_rtol:g})"
            )
        if not self.own_max_abs <= self.atol:
            out.append(
                f"outputs differ by {self.own_max_abs:.3g} (> {self.atol:g}) on patches where "
                "every neighbour choice agrees"
            )
        return out

    def check(self) -> None:
        """Raise AssertionError naming every failed step."""
        problems = self.problems()
        if problems:
            raise AssertionError("; ".join(problems))

    def summary(self) -> dict:
        return {
            "replay_max_abs": self.replay_max_abs,
            "own_max_abs": self.own_max_abs,
            "tie_flips": self.flips,
            "patches_with_ties": len(self.flipped_patches),
            "patches": self.patches,
            "max_tie_gap": self.max_gap,
            "flipped_max_abs": self.flipped_max_abs,
        }


def with_search_outputs(model: onnx.ModelProto) -> tuple[onnx.ModelProto, list[tuple[str, str]]]:
    """A copy of ``model`` that also outputs the indices of every neighbour search, and the
    (op type, output name) of each search in graph order (the order torch runs them)."""
    out = onnx.ModelProto()
    out.CopyFrom(model)
    searches = []
    for node in out.graph.node:
        if node.op_type in SEARCH_OPS:
            name = node.output[0] if node.op_type == "ArgMin" else node.output[1]
            searches.append((node.op_type, name))
            out.graph.output.append(
                onnx.helper.make_tensor_value_info(name, onnx.TensorProto.INT64, None)
            )
    return out, searches


def tie_scale(d: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """Distance scale ``(B, n, 1...)`` of each row: |x_i|² + max_j |x_j|², the size of the
    terms whose difference the ranking distances (:func:`training.model.knn_distances`)
    are. ``d`` only gives the number of trailing axes to add."""
    x = x.double()
    sq = (x * x).sum(-1)  # (B, n)
    scale = sq + sq.amax(-1, keepdim=True)
    return scale.reshape(scale.shape + (1,) * (d.dim() - 2))


class SearchReplay:
    """Replaces the network's neighbour searches by the graph's recorded choices, and
    measures where torch's own choice differs."""

    def __init__(self, recorded: Sequence[tuple[str, np.ndarray]]) -> None:
        self.recorded = list(recorded)
        self.calls = 0
        self.reports: list[SearchReport] = []

    def _next(self, op: str) -> torch.Tensor:
        if self.calls >= len(self.recorded):
            raise AssertionError("torch runs more neighbour searches than the graph has")
        got_op, value = self.recorded[self.calls]
        if got_op != op:
            raise AssertionError(f"search {self.calls}: graph has {got_op}, torch runs {op}")
        self.calls += 1
        return torch.from_numpy(np.asarray(value, dtype=np.int64))

    def strata(self, x: torch.Tensor, k: int) -> torch.Tensor:
        d = net_module.strata_distances(x, k)  # (B, n, k, s)
        member = self._next("ArgMin")
        if member.shape != d.shape[:-1]:
            raise AssertionError(f"argmin shape {tuple(member.shape)}, torch {d.shape[:-1]}")
        own = d.argmin(-1)
        gap = (d.gather(-1, member[..., None]) - d.gather(-1, own[..., None]))[..., 0]
        gap = gap / tie_scale(gap, x)
        self._report("ArgMin", member != own, gap)
        return net_module.strata_member_indices(member, k)

    def knn(self, x: torch.Tensor, k: int, sort: bool = True) -> torch.Tensor:
        d = net_module.knn_distances(x)  # (B, n, n)
        idx = self._next("TopK")
        if idx.shape != d.shape[:-1] + (k,):
            raise AssertionError(f"top-k shape {tuple(idx.shape)}, torch {d.shape[:-1] + (k,)}")
        own = torch.topk(d, k, dim=-1, largest=False, sorted=False).indices
        # a chosen member that torch's own top-k lacks: its distance above torch's k-th
        chosen = torch.zeros_like(d, dtype=torch.bool).scatter_(-1, idx, True)
        mine = torch.zeros_like(d, dtype=torch.bool).scatter_(-1, own, True)
        kth = d.gather(-1, own).amax(-1, keepdim=True)
        flip = chosen & ~mine
        gap = torch.where(flip, d - kth, torch.zeros_like(d)) / tie_scale(d, x)
        self._report("TopK", flip, gap)
        if sort:  # the replayed set, nearest first, as knn_indices(sort=True) returns it
            idx = idx.gather(-1, d.gather(-1, idx).argsort(-1))
        return idx

    def _report(self, op: str, flip: torch.Tensor, gap: torch.Tensor) -> None:
        patches = {int(b) for b in torch.nonzero(flip.flatten(1).any(1)).flatten()}
        max_gap = float(gap[flip].max()) if bool(flip.any()) else 0.0
        self.reports.append(SearchReport(op, int(flip.sum()), max_gap, patches))


@contextlib.contextmanager
def replaying(recorded: Sequence[tuple[str, np.ndarray]]) -> Iterator[SearchReplay]:
    """Within the block, the network's neighbour searches return ``recorded`` in order."""
    replay = SearchReplay(recorded)
    saved = net_module.strata_indices, net_module.knn_indices
    net_module.strata_indices, net_module.knn_indices = replay.strata, replay.knn
    try:
        yield replay
    finally:
        net_module.strata_indices, net_module.knn_indices = saved


def tie_aware_parity(
    forward: Callable[[torch.Tensor], Sequence[torch.Tensor]],
    model: onnx.ModelProto,
    output_names: Sequence[str],
    patches: np.ndarray,
    atol: float = PARITY_ATOL,
    tie_rtol: float = TIE_RTOL,
    extra: dict[str, np.ndarray] | None = None,
) -> ParityReport:
    """Compare the graph ``model`` (input ``points``, and the inputs ``extra`` names, fed to
    both sides as they are: ``forward`` closes over them) with the torch ``forward``
    (patches → the tensors of ``output_names``, in that order) on ``patches : (B, n, 3)``, as
    the module docstring describes. Nothing is raised: see :meth:`ParityReport.check`."""
    import onnxruntime as ort

    probed, searches = with_search_outputs(model)
    sess = ort.InferenceSession(probed.SerializeToString(), providers=["CPUExecutionProvider"])
    x = np.ascontiguousarray(patches, dtype=np.float32)
    feed = {"points": x, **(extra or {})}
    got = sess.run([*output_names, *(name for _, name in searches)], feed)
    outputs, indices = got[: len(output_names)], got[len(output_names) :]
    xt = torch.from_numpy(x)
    recorded = [(op, v) for (op, _), v in zip(searches, indices, strict=True)]
    with torch.no_grad(), replaying(recorded) as rep:
        replayed = [t.numpy() for t in forward(xt)]
    if rep.calls != len(searches):
        raise AssertionError(f"the graph has {len(searches)} searches, torch ran {rep.calls}")
    with torch.no_grad():
        own = [t.numpy() for t in forward(xt)]
    replay_err = max(float(np.abs(g - w).max()) for g, w in zip(outputs, replayed, strict=True))
    report = ParityReport(replay_err, 0.0, rep.reports, len(x), atol=atol, tie_rtol=tie_rtol)
    flipped = sorted(report.flipped_patches)
    clean = [b for b in range(len(x)) if b not in report.flipped_patches]
    for rows, attr in ((clean, "own_max_abs"), (flipped, "flipped_max_abs")):
        if rows:
            err = max(
                float(np.abs(g[rows] - w[rows]).max()) for g, w in zip(outputs, own, strict=True)
            )
            setattr(report, attr, err)
    return report
