"""pcsnet.simplifier.Simplifier: the sessions are loaded once, on first use, and shared
across threads; its runs are the pipeline's."""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest

from pcsnet import Simplifier, simplifier
from pcsnet.errors import ModelError, ParameterError
from pcsnet.pipeline import SimplifyParams, simplify


def test_models_load_once_and_lazily(service_model, tmp_path):
    s = Simplifier(model=tmp_path / "absent.onnx")  # nothing is opened at construction
    with pytest.raises(ModelError, match="not found"):
        s.model()
    s = Simplifier(model=service_model)
    with ThreadPoolExecutor(4) as pool:
        loaded = list(pool.map(lambda _: s.model(), range(8)))
    assert all(m is loaded[0] for m in loaded)
    assert s.model(service_model) is loaded[0] and s.model_for("uniform") is loaded[0]
    assert s.model(threads=2) is not loaded[0]  # another thread count, another session
    s.clear()
    assert s.model() is not loaded[0]


def test_simplify_is_the_pipeline_on_its_sessions(service_model, torus):
    pts = torus(3000, seed=2)
    params = SimplifyParams(points=300, model=str(service_model), threads=1, seed=3)
    s = Simplifier()
    a = s.simplify(pts, params)
    assert np.array_equal(a.points, simplify(pts, params).points)
    assert np.array_equal(a.points, simplify(pts, params, simplifier=s).points)
    assert s.model(service_model) is s.model_for("uniform", service_model)
    assert simplifier.DEFAULT.model(service_model) is not s.model(service_model)


def test_the_mode_needs_a_model_of_that_mode(service_model, tmp_path):
    s = Simplifier(model=service_model)
    with pytest.raises(ParameterError, match="mode=adaptive needs an? adaptive model"):
        s.model_for("adaptive", service_model)
    lone = tmp_path / "lone.onnx"  # no pcsnet-adaptive.onnx beside it
    lone.write_bytes(service_model.read_bytes())
    with pytest.raises(ParameterError, match="adaptive mode is not available"):
        Simplifier(model=lone).model_for("adaptive")
