"""The values the pipeline accepts and the stages it reports, in one place: the pipeline
validates against these, and the CLI's choices and help, the service's form fields and both
progress displays are built from them.

Plain tuples and dicts and one argparse helper, no imports at module level: every layer may
use this module.
"""

from __future__ import annotations

# simplification methods: the network, then the baselines (pcsnet.baselines.BASELINES)
METHODS = ("pcsnet", "fps", "random", "voxel", "pdisk", "wlop", "jetwlop", "ms")
MODES = ("uniform", "adaptive")
# co3ne and bpa keep the points as vertices; poisson makes new ones (pcsnet.mesh)
MESHERS = ("co3ne", "bpa", "poisson")
SALIENCY_SOURCES = ("geometric", "network")  # adaptive mode's ŝ
TRIMS = ("elimination", "fps")  # how the merge removes the uniform-mode surplus
REFINE = ("auto", "on", "off")  # the network's refinement steps
# the projection stage (pcsnet.project): auto = after the network only, jet = after any
# method, none = never
PROJECT = ("auto", "jet", "none")
# the projection's fit averaging (pcsnet.project.average_heights): auto = where the support
# reached its cap (noisy input), on = always after a projection, off = never
FIT_AVERAGE = ("auto", "on", "off")
# the merge's data filter (pcsnet.pipeline.merge_patches): auto = on noisy input, on, off
DATA_FILTER = ("auto", "on", "off")
# the wedge stage at sharp edges (pcsnet.wedge): off (the default), on
WEDGE = ("off", "on")
# the rim pull before the relaxation (pcsnet.rim): off (the default), on
RIM_PULL = ("off", "on")
# the mesh's manifold repair (pcsnet.manifold): on (the default), off
MANIFOLD = ("on", "off")
# the projection's fits made to the input after jet smoothing (pcsnet.project.smooth_points),
# on noisy input: off (the default), on
SMOOTH_INPUT = ("off", "on")
# the relaxation's support hold (pcsnet.relax): the farthest a point may end from where the
# projection put it, in radii of its fit's support; 0 turns it off
SUPPORT_HOLD = 1.5
ATTRIBUTES = ("keep", "drop")  # the input's per-point fields carried onto the output

OUTPUTS = ("points", "mesh")  # what the service answers
# output file formats (names as the service takes them, suffixes without the dot)
POINT_FORMATS = ("ply", "xyz", "pcd", "las", "laz")
MESH_FORMATS = ("ply", "obj")
OUTPUT_FORMATS = tuple(dict.fromkeys(POINT_FORMATS + MESH_FORMATS))

# The stages a run reports, in the order it reports them, each with its share of the work
# in percent (shares as measured on a 60K-point torus simplified to 6K and meshed). "read" is
# the caller's parse, "write" the caller's encoding; the pipeline reports the rest through
# its ``progress(stage, fraction)`` callback and "done" when its part is over (= the start of
# "write"). A stage that does not run (no mesh, no relaxation, no rim pull, no wedge) is
# skipped over.
STAGES: dict[str, tuple[tuple[str, int], ...]] = {
    "uniform": (
        ("read", 5),
        ("patch", 12),
        ("infer", 40),
        ("merge", 3),
        ("project", 10),
        ("rim_pull", 1),
        ("relax", 14),
        ("wedge", 3),
        ("mesh", 7),
        ("write", 5),
    ),
    "adaptive": (
        ("read", 5),
        ("saliency", 3),
        ("patch", 27),
        ("infer", 40),
        ("merge", 5),
        ("project", 3),
        ("rim_pull", 1),
        ("relax", 4),
        ("wedge", 3),
        ("mesh", 4),
        ("write", 5),
    ),
    # a baseline (any method but pcsnet) runs as one "simplify" stage, in either mode
    "baseline": (("read", 5), ("simplify", 75), ("project", 5), ("mesh", 10), ("write", 5)),
}


def stages(method: str, mode: str) -> tuple[tuple[str, int], ...]:
    """``(stage, weight)`` pairs, in report order, of a run of ``method`` in ``mode``."""
    return STAGES["baseline"] if method != "pcsnet" else STAGES[mode]


def overall_progress(method: str, mode: str, stage: str, fraction: float) -> float | None:
    """Overall progress in [0, 1] of a run that reports ``(stage, fraction)``: the weights of
    the stages before ``stage`` plus ``fraction`` (clipped to [0, 1]) of its own, over the
    total. "done" is the start of "write"; None for a stage the list does not name."""
    order = stages(method, mode)
    if stage == "done":
        stage, fraction = "write", 0.0
    names = [name for name, _ in order]
    if stage not in names:
        return None
    i = names.index(stage)
    total = sum(w for _, w in order)
    before = sum(w for _, w in order[:i])
    return (before + order[i][1] * min(max(fraction, 0.0), 1.0)) / total


def choices(values: tuple[str, ...]) -> str:
    """``a, b or c``: the values as a help text or an error message names them."""
    return values[0] if len(values) == 1 else f"{', '.join(values[:-1])} or {values[-1]}"


def add_saliency_argument(parser) -> None:
    """``--saliency {geometric,network}``: adaptive mode's source of ŝ (the pipeline's
    default, geometric, when not given)."""
    parser.add_argument(
        "--saliency",
        choices=SALIENCY_SOURCES,
        default="geometric",
        help="adaptive mode: saliency from the geometry of the input or from the saliency network",
    )


def add_stage_arguments(parser, project: bool = True) -> None:
    """The classical stages' switches on an argparse ``parser``: ``--relax N``,
    ``--[no-]rim-hold``, ``--support-hold R``, ``--[no-]refit``, ``--relax-step S``,
    ``--fit-average``, ``--data-filter``, ``--wedge``,
    ``--rim-pull``, ``--manifold``, ``--smooth-input`` and, with ``project``, ``--project``;
    the defaults are the pipeline's (pcsnet.pipeline.SimplifyParams)."""
    import argparse

    parser.add_argument(
        "--relax",
        type=int,
        default=30,
        help="iterations of tangential relaxation after the network (0: its raw output)",
    )
    parser.add_argument(
        "--rim-hold",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="the relaxation holds points at the rim of the input's support (open boundaries, "
        "scan edges) from moving outwards (default: on)",
    )
    parser.add_argument(
        "--support-hold",
        type=float,
        default=SUPPORT_HOLD,
        metavar="R",
        help="the relaxation keeps each point within R radii of its fit's support of where "
        "the projection put it (the end of a thin part: past it the fit is extrapolated); "
        "0: off (default: %(default)s)",
    )
    parser.add_argument(
        "--refit",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="after the relaxation, the points that left their fit's support moved onto a "
        "fit of the input made where they are (default: on)",
    )
    parser.add_argument(
        "--relax-step",
        type=float,
        default=0.0,
        help="relaxation step in median spacings (0: from the input's measured noise, 0.35 "
        "on clean input to 0.5 on noisy input)",
    )
    parser.add_argument(
        "--fit-average",
        choices=FIT_AVERAGE,
        default="auto",
        help="after the projection, each point moved to the mean height of its neighbours' "
        "fits: auto = on noisy input (where the fits' support is at its cap), on, off",
    )
    parser.add_argument(
        "--data-filter",
        choices=DATA_FILTER,
        default="auto",
        help="the merge drops the network's points that lie far from every input point (over "
        "a scan's holes, beside thin parts): auto = on noisy input, on, off",
    )
    parser.add_argument(
        "--wedge",
        choices=WEDGE,
        default="off",
        help="after the relaxation, points near a sharp edge moved onto the plane of their "
        "side of a two-plane fit of the input: closer to the faces, at a cost in triangle "
        "quality there (default: off)",
    )
    parser.add_argument(
        "--rim-pull",
        choices=RIM_PULL,
        default="off",
        help="before the relaxation, on noisy input, points past the edge of an open surface "
        "(where the input's noise spreads beyond it) moved back onto the edge (default: off)",
    )
    parser.add_argument(
        "--manifold",
        choices=MANIFOLD,
        default="on",
        help="the mesh's manifold repair: no edge with more than two faces (where two sheets "
        "cross, each gets its own copy of the shared vertices), small holes closed; the "
        "points do not move (default: on)",
    )
    parser.add_argument(
        "--smooth-input",
        choices=SMOOTH_INPUT,
        default="off",
        help="on noisy input, the projection fits the input after jet smoothing (every "
        "input point moved onto a quadratic fit of 48 nearest input points): nearer the "
        "surface, most on thin walls and at high noise, for about a third more run time "
        "(default: off)",
    )
    if project:
        parser.add_argument(
            "--project",
            choices=PROJECT,
            default="auto",
            help="projection of the output onto local fits of the input: auto = after the "
            "network, jet = after any method, none = never",
        )
