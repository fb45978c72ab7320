"""One source for the enumerations (pcsnet.options): the CLI, the pipeline and the service
accept the same values, and the progress both show follows the pipeline's stage order."""

from __future__ import annotations

import numpy as np
import pytest

from pcsnet import cli, options


@pytest.fixture(scope="module")
def small_cloud(tmp_path_factory):
    """A 3000-point torus in an .npy file."""
    u, v = np.random.default_rng(0).uniform(0.0, 2.0 * np.pi, (2, 3000))
    ring = 1.0 + 0.35 * np.cos(v)
    pts = np.stack([ring * np.cos(u), ring * np.sin(u), 0.35 * np.sin(v)], axis=1)
    path = tmp_path_factory.mktemp("cloud") / "torus.npy"
    np.save(path, pts)
    return path


def _bar_fractions(monkeypatch, argv: list[str]) -> list[tuple[str, float]]:
    """(stage, bar position in %) after every progress report of ``pcsnet simplify``."""
    seen: list[tuple[str, float]] = []

    class Recording(cli._Bar):
        def __init__(self, enabled: bool, *args) -> None:
            super().__init__(True, *args)  # the test's stderr is no terminal: show it anyway

        def __call__(self, stage: str, fraction: float) -> None:
            super().__call__(stage, fraction)
            seen.append((stage, float(self.bar.n)))

    monkeypatch.setattr(cli, "_Bar", Recording)
    assert cli.main(argv) == 0
    return seen


@pytest.mark.parametrize("mode", ["uniform", "adaptive"])
def test_cli_progress_bar_never_runs_backwards(monkeypatch, tmp_path, small_cloud, mode):
    out = tmp_path / "out.ply"
    argv = ["simplify", str(small_cloud), "-o", str(out), "--points", "300", "--mode", mode]
    seen = _bar_fractions(monkeypatch, [*argv, "--threads", "1", "--relax", "2", "--quiet"])
    stages = [s for s, _ in seen]
    if mode == "adaptive":
        assert "saliency" in stages
    fractions = [f for _, f in seen]
    assert fractions == sorted(fractions), seen
    assert 0 <= fractions[0] and fractions[-1] <= 100


@pytest.mark.parametrize(
    ("method", "mode", "mesh"),
    [("pcsnet", "uniform", True), ("pcsnet", "adaptive", False), ("fps", "uniform", True)],
)
def test_pipeline_reports_its_stages_in_the_listed_order(torus, service_model, method, mode, mesh):
    from pcsnet.pipeline import SimplifyParams, simplify

    model = service_model if mode == "uniform" else None
    params = SimplifyParams(
        points=300, method=method, mode=mode, mesh=mesh, model=model, threads=1, relax=2
    )
    reported: list[str] = []
    simplify(torus(3000, seed=1), params, lambda stage, fraction: reported.append(stage))
    names = [name for name, _ in options.stages(method, mode)]
    assert reported[-1] == "done"
    assert set(reported[:-1]) <= set(names), reported
    order = [names.index(s) for s in reported[:-1]]
    assert order == sorted(order), reported
    assert ("mesh" in reported) == mesh and ("saliency" in reported) == (mode == "adaptive")


def test_overall_progress_runs_from_zero_to_one_in_stage_order():
    assert all(sum(w for _, w in order) == 100 for order in options.STAGES.values())
    for method, mode in [("pcsnet", "uniform"), ("pcsnet", "adaptive"), ("voxel", "adaptive")]:
        at = [
            options.overall_progress(method, mode, name, f)
            for name, _ in options.stages(method, mode)
            for f in (0.0, 0.5, 1.0)
        ]
        assert at[0] == 0.0 and at[-1] == pytest.approx(1.0) and at == sorted(at)
        # "done" is where the caller's write begins; an unlisted stage has no position
        assert options.overall_progress(method, mode, "done", 1.0) == options.overall_progress(
            method, mode, "write", 0.0
        )
        assert options.overall_progress(method, mode, "nonsense", 0.5) is None
    assert options.overall_progress("pcsnet", "uniform", "infer", 7.0) == (
        options.overall_progress("pcsnet", "uniform", "merge", 0.0)
    )


def _subcommand_choices(name: str) -> dict[str, tuple]:
    parser = cli._parser()
    sub = next(a for a in parser._actions if a.dest == "command").choices[name]
    return {a.dest: tuple(a.choices) for a in sub._actions if a.choices is not None}


def test_cli_choices_come_from_options():
    got = _subcommand_choices("simplify")
    assert got["mode"] == options.MODES
    assert got["method"] == options.METHODS
    assert got["mesher"] == options.MESHERS
    assert got["saliency"] == options.SALIENCY_SOURCES
    assert got["attributes"] == options.ATTRIBUTES
    assert cli.POINT_OUTPUTS == tuple(f".{f}" for f in options.POINT_FORMATS)
    assert cli.MESH_OUTPUTS == tuple(f".{f}" for f in options.MESH_FORMATS)
    batch = _subcommand_choices("batch")
    assert batch["mode"] == options.MODES and batch["attributes"] == options.ATTRIBUTES
    assert batch["format"] == options.POINT_FORMATS and batch["mesh"] == options.MESH_FORMATS


def test_service_form_fields_come_from_options():
    import typing

    from service.compute import simplify_form

    hints = typing.get_type_hints(simplify_form, include_extras=True)

    def literal(name: str) -> tuple:
        inner = typing.get_args(hints[name])[0]  # Annotated[Literal[...] (| None), Form()]
        lit = next((a for a in typing.get_args(inner) if typing.get_args(a)), inner)
        return typing.get_args(lit)

    assert literal("mode") == options.MODES
    assert literal("method") == options.METHODS
    assert literal("attributes") == options.ATTRIBUTES
    assert literal("output") == options.OUTPUTS
    assert set(literal("format")) == set(options.POINT_FORMATS) | set(options.MESH_FORMATS)


def test_pipeline_validates_against_options(service_model):
    from pcsnet.baselines import BASELINES
    from pcsnet.errors import ParameterError
    from pcsnet.mesh import METHODS as MESH_METHODS
    from pcsnet.pipeline import SimplifyParams

    assert set(BASELINES) == set(options.METHODS) - {"pcsnet"}
    assert MESH_METHODS == options.MESHERS
    for field, values in [
        ("method", options.METHODS),
        ("mode", options.MODES),
        ("mesher", options.MESHERS),
        ("saliency", options.SALIENCY_SOURCES),
        ("trim", options.TRIMS),
        ("refine", options.REFINE),
    ]:
        for value in values:
            SimplifyParams(points=10, **{field: value}).check()
        with pytest.raises(ParameterError, match=field):
            SimplifyParams(points=10, **{field: "nonsense"}).check()
    assert options.choices(("a",)) == "a" and options.choices(("a", "b", "c")) == "a, b or c"


def test_service_takes_each_format_for_its_outputs_only():
    from pcsnet.errors import ParameterError
    from service.compute import simplify_form

    for output, allowed in (("points", options.POINT_FORMATS), ("mesh", options.MESH_FORMATS)):
        for fmt in options.OUTPUT_FORMATS:
            if fmt in allowed:
                assert simplify_form(points=10, output=output, format=fmt).format == fmt
            else:
                with pytest.raises(ParameterError, match=f"format {fmt} is for .*: use output="):
                    simplify_form(points=10, output=output, format=fmt)


def test_the_saliency_switch_is_the_same_in_simplify_and_batch():
    from pcsnet.cli import _parser

    for command in (["simplify", "a.ply", "-o", "b.ply"], ["batch", "a.ply", "-o", "out"]):
        assert _parser().parse_args(command).saliency == "geometric"
        args = _parser().parse_args([*command, "--mode", "adaptive", "--saliency", "network"])
        assert (args.mode, args.saliency) == ("adaptive", "network")
