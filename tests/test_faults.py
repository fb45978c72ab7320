"""The cheap parts of bench/load.py and bench/faults.py, in CI: a small load run (every answer
checked against its own request) and the fault scenarios — a crash inside a job, SIGKILL of
the server during a job, a result write and an upload, a full data disk, a missing or
corrupt model at start-up. Each scenario starts its own server processes on 127.0.0.1."""

from __future__ import annotations

import pytest
from conftest import bench_script

load = bench_script("load")
faults = bench_script("faults")


def test_small_load_run(live_server):
    """24 requests from 8 clients (a quarter through /v1/jobs): no 5xx, nothing lost or mixed
    up, every queue-full answer with Retry-After."""
    report = load.run_load(live_server.url, requests=24, clients=8, jobs_share=0.25, budget=120)
    assert report["failed"] == [], report["failed"][:3]
    assert report["ok"] == 24 and report["server_errors"] == 0
    assert report["mixed_up"] == 0 and report["lost"] == 0
    assert report["queue_full_without_retry_after"] == 0
    assert report["by_route"]["/v1/jobs"]["ok"] == 6


def test_crash_inside_a_job(service_model, tmp_path):
    """Jobs run in threads, so "a worker dies mid-job" is an exception inside the job: the job
    ends failed with a reason, a synchronous request answers 500 in the error shape, and the
    server goes on serving."""
    result = faults.crash_in_job(service_model, tmp_path)
    assert result["job"]["code"] == "internal" and result["served_after"]


def test_kill_during_a_job(service_model, tmp_path):
    result = faults.kill_in_job(service_model, tmp_path)
    assert result["exit_code"] == -9
    assert result["after_restart"]["running"]["code"] == "interrupted"


def test_kill_during_a_result_write(service_model, tmp_path):
    result = faults.kill_in_write(service_model, tmp_path)
    assert not result["served_half_file"] and result["files_after_restart"] == []


def test_kill_during_an_upload(service_model, tmp_path):
    """While the body arrives (both routes), and half copied into the data dir (/v1/jobs
    here; the slow twin and bench/faults.py also cover /v1/simplify's upload folder)."""
    result = faults.kill_in_upload(service_model, tmp_path, routes=("/v1/jobs",))
    assert result["while_arriving"]["leftovers"] == []
    assert result["after_restart"]["leftovers"] == []


def test_full_data_disk(service_model, tmp_path):
    """A 2 MB tmpfs when this process may mount one, else the simulated full disk."""
    result = faults.disk_full(service_model, tmp_path)
    assert result["upload /v1/jobs"]["status"] == 507
    assert result["job whose result does not fit"]["code"] == "insufficient_storage"


@pytest.mark.slow
def test_kill_during_an_upload_both_routes(service_model, tmp_path):
    result = faults.kill_in_upload(service_model, tmp_path)
    assert result["after_restart"]["leftovers"] == []


@pytest.mark.slow
def test_full_data_disk_simulated(service_model, tmp_path):
    result = faults.disk_full(service_model, tmp_path, simulate=True)
    assert result["mode"].startswith("simulated") and result["earlier result"] == "intact"


def test_bad_model_at_start_up(service_model, tmp_path):
    """serve() with a garbage model and ``pcsnet serve`` with a missing one: exit code 2 and
    one readable line on stderr (the slow twin below and bench/faults.py run every case)."""
    result = faults.bad_model(service_model, tmp_path, ["garbage"], via=("serve()",))
    result |= faults.bad_model(service_model, tmp_path, ["missing"], via=("pcsnet serve",))
    assert len(result) == 2 and all(r["exit"] == 2 for r in result.values())


@pytest.mark.slow
def test_every_bad_model_at_start_up(service_model, tmp_path):
    result = faults.bad_model(service_model, tmp_path)
    assert len(result) == 2 * len(faults.MODEL_CASES)
