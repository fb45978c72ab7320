"""Schema-driven fuzzing of the HTTP API: schemathesis reads the live test server's
/openapi.json and sends generated requests, valid and invalid, to every operation. No answer
may be a 5xx; every error body has the one documented shape {"error": {"code", "message"}};
statuses, content types and bodies conform to the schema, and data that breaks the schema is
refused.

schemathesis' Python API drives hypothesis directly (one ``@given`` per operation and
generation mode), so the test does not depend on its pytest plugin's internals."""

from __future__ import annotations

import json

import httpx
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.errors import Unsatisfiable

from pcsnet.io import POINT_READ_FORMATS, points_to_bytes
from pcsnet.options import MESH_FORMATS, POINT_FORMATS

schemathesis = pytest.importorskip("schemathesis")  # a dev dependency (pyproject's dev extra)

from schemathesis import GenerationMode  # noqa: E402
from schemathesis.checks import not_a_server_error  # noqa: E402
from schemathesis.specs.openapi.checks import (  # noqa: E402
    content_type_conformance,
    negative_data_rejection,
    response_schema_conformance,
    status_code_conformance,
)

CHECKS = [
    not_a_server_error,
    status_code_conformance,
    content_type_conformance,
    response_schema_conformance,
    negative_data_rejection,
]
EXAMPLES = 15  # per operation and mode: ≤ 30 per operation, 7 operations → ≤ 210 requests
FUZZ = settings(
    max_examples=EXAMPLES,
    deadline=None,
    derandomize=True,
    database=None,
    suppress_health_check=list(HealthCheck),
)


FORM_FIELDS = ("points", "ratio", "mode", "output", "format", "method", "seed")


def _cloud(n: int, seed: int) -> np.ndarray:
    u, v = np.random.default_rng(seed).uniform(0, 2 * np.pi, (2, n))
    ring = 1.0 + 0.35 * np.cos(v)
    return np.stack([ring * np.cos(u), ring * np.sin(u), 0.35 * np.sin(v)], axis=1)


# what the file part holds: a real cloud, the generated value, or bytes; the real clouds
# first, as hypothesis draws the first branch of a one_of most often in few examples
clouds = st.tuples(st.integers(40, 1500), st.integers(0, 9), st.sampled_from(["ply", "xyz"]))
uploads = st.one_of(
    clouds.map(lambda t: (points_to_bytes(_cloud(t[0], t[1]), t[2]), "." + t[2])),
    st.none(),  # keep schemathesis' own value
    clouds.map(lambda t: (points_to_bytes(_cloud(t[0], t[1]), t[2]), "." + t[2])),
    st.binary(max_size=512).map(lambda b: (b, None)),
)
filenames = st.sampled_from([*POINT_READ_FORMATS, ".PLY", ".bin", ""]).map(lambda e: f"cloud{e}")
# a size that the service accepts more often than schemathesis' own (it often sends both):
# first a count below every generated cloud's size (a mesh needs 4 points), so that the
# real clouds reach the pipeline whatever the other fields draw
sizes = st.one_of(
    st.integers(4, 39).map(lambda m: {"points": m, "ratio": None}),
    st.floats(0, 1, exclude_min=True, exclude_max=True).map(lambda r: {"points": None, "ratio": r}),
    st.integers(1, 3000).map(lambda m: {"points": m, "ratio": None}),
)


def _form_value(value) -> str:
    if isinstance(value, str):
        return value
    return json.dumps(value)  # numbers as JSON numbers, junk fields as JSON text


def send_upload(url: str, case, upload, filename: str, size) -> httpx.Response:
    """POST a generated form with a file part that has a filename (schemathesis names the
    part after its field, which the service refuses as an unknown format before parsing)."""
    body = dict(case.body) if isinstance(case.body, dict) else {}
    body |= size or {}
    # and a format that suits the output (either alone is a valid value), so that the real
    # clouds reach the pipeline
    allowed = MESH_FORMATS if body.get("output") == "mesh" else POINT_FORMATS
    if body.get("format") is not None and body["format"] not in allowed:
        body["format"] = "ply"
    content = body.pop("file", b"")
    if upload is not None:
        content, ext = upload
        filename = f"cloud{ext}" if ext else filename
    if isinstance(content, str):
        content = content.encode("utf-8", "surrogatepass")
    data = {k: _form_value(v) for k, v in body.items() if v is not None}
    response = httpx.post(
        f"{url}{case.formatted_path}",
        files={"file": (filename, bytes(content))},
        data=data,
        timeout=60,
    )
    response.request.read()  # schemathesis' checks look at the request body too
    return response


def assert_error_shape(response) -> None:
    body = response.json()
    assert set(body) == {"error"}, body
    assert set(body["error"]) == {"code", "message"}, body
    code, message = body["error"]["code"], body["error"]["message"]
    assert isinstance(code, str) and code, body
    assert isinstance(message, str) and message and "\n" not in message, body
    assert "Traceback" not in message, body


@pytest.fixture(scope="module")
def api_schema(live_server):
    return schemathesis.openapi.from_url(f"{live_server.url}/openapi.json", timeout=30)


def test_schema_lists_every_route(api_schema):
    labels = {op.ok().label for op in api_schema.get_all_operations()}
    assert {
        "POST /v1/simplify",
        "POST /v1/jobs",
        "GET /v1/jobs/{job_id}",
        "GET /v1/model",
    } <= labels
    assert {"GET /v1/jobs/{job_id}/result", "DELETE /v1/jobs/{job_id}", "GET /healthz"} <= labels


def make_fuzz(operation, mode, url: str, seen: list[int]):
    """The hypothesis test of one operation in one generation mode; statuses go to seen."""
    with_file = operation.method.upper() == "POST"

    @FUZZ
    @given(
        case=operation.as_strategy(generation_mode=mode),
        own=st.booleans(),
        upload=uploads,
        filename=filenames,
        size=sizes,
    )
    def fuzz(case, own, upload, filename, size):
        if with_file and mode == GenerationMode.POSITIVE and own:
            response = send_upload(url, case, upload, filename, size)
            checks = [c for c in CHECKS if c is not negative_data_rejection]
        else:
            response = case.call(timeout=60)
            checks = CHECKS
        seen.append(response.status_code)
        case.validate_response(response, checks=checks)
        if response.status_code >= 400:
            assert_error_shape(response)

    return fuzz


@pytest.mark.parametrize("mode", [GenerationMode.POSITIVE, GenerationMode.NEGATIVE])
def test_openapi_operations(api_schema, live_server, mode):
    statuses: dict[str, list[int]] = {}
    for result in api_schema.get_all_operations():
        operation = result.ok()
        seen = statuses.setdefault(operation.label, [])
        try:
            make_fuzz(operation, mode, live_server.url, seen)()
        except Unsatisfiable:  # nothing to break in an operation without parameters
            assert mode == GenerationMode.NEGATIVE and not seen, operation.label
    print({label: sorted(set(codes)) for label, codes in statuses.items()})  # -s shows it
    assert all(code < 500 for codes in statuses.values() for code in codes), statuses
    assert len(statuses["POST /v1/simplify"]) >= EXAMPLES // 2, statuses
    if mode == GenerationMode.POSITIVE:
        assert all(statuses.values()), statuses  # every operation was exercised
        assert 200 in statuses["POST /v1/simplify"] or 202 in statuses["POST /v1/jobs"], statuses
