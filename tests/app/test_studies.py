"""Selection studies as background jobs: an admin starts one through the API, a worker runs it with
its progress on the job row, and the result points at the study's results.json (a one-pair study on
one synthetic trip, so it runs in seconds)."""

from __future__ import annotations

import json

import pytest

from app.jobs import runner
from app.models import Job

TINY = {"name": "tiny", "preset": "test-bench", "models": ["x5np"], "sensors": ["y6"], "trips": 1}


@pytest.fixture
def ctx(settings, client):
    c = runner.JobContext.create(settings)
    yield c
    c.engine.dispose()


def test_admin_starts_a_study_the_worker_runs_it_with_progress(client, keys, settings, sessions, ctx, monkeypatch):
    r = client.post("/api/v1/studies", json=TINY, headers=keys["a_admin"])
    assert r.status_code == 202, r.text
    job = r.json()
    assert job["status"] == "queued" and job["name"] == "tiny" and job["progress"] is None
    seen = []
    from app.jobs import study_job

    real = study_job._write_progress

    def spy(c, job_id, worker_id, done, total, note):
        real(c, job_id, worker_id, done, total, note)
        with sessions() as s:  # what a reader of the API sees meanwhile
            row = s.get(Job, job_id)
            seen.append((row.status, dict(row.progress)))

    monkeypatch.setattr(study_job, "_write_progress", spy)
    assert runner.run_job(ctx, job["job_id"]) == "done"
    assert seen[0] == ("running", {"done": 0, "total": 1, "note": ""})
    assert seen[-1][0] == "running" and seen[-1][1]["done"] == 1 and "x5np/y6" in seen[-1][1]["note"]
    got = client.get(f"/api/v1/studies/{job['job_id']}", headers=keys["a_viewer"]).json()
    assert got["status"] == "done" and got["progress"]["done"] == got["progress"]["total"] == 1
    assert got["result"]["pairs"] == 1 and got["result"]["page"] == "/study/tiny"
    assert got["result"]["recommendation"]["model"] == "x5np"
    [path] = settings.data_dir.glob("studies/tenant-*/tiny/results.json")  # under tenant A's own directory
    results = json.loads(path.read_text())
    assert [(p["model"], p["sensors"]) for p in results["pairs"]] == [("x5np", "y6")]
    assert results["pairs"][0]["verdict"] == "observable"
    # the generic job routes list it too, with no trip
    jobs = client.get("/api/v1/jobs", headers=keys["a_admin"]).json()["items"]
    assert [(j["kind"], j["trip_id"]) for j in jobs] == [("study", None)]
    # the name is taken now; another tenant does not see it
    assert client.post("/api/v1/studies", json=TINY, headers=keys["a_admin"]).status_code == 409
    assert client.get(f"/api/v1/studies/{job['job_id']}", headers=keys["b_admin"]).status_code == 404


def test_bad_study_requests_are_refused_naming_the_field(client, keys):
    r = client.post("/api/v1/studies", json={**TINY, "models": ["x99"]}, headers=keys["a_admin"])
    assert r.status_code == 422 and "models" in r.text
    r = client.post("/api/v1/studies", json={**TINY, "name": "../etc"}, headers=keys["a_admin"])
    assert r.status_code == 422 and "name" in r.text
    r = client.post("/api/v1/studies", json={**TINY, "trips": 0}, headers=keys["a_admin"])
    assert r.status_code == 422 and "trips" in r.text
    assert client.post("/api/v1/studies", json=TINY, headers=keys["a_viewer"]).status_code == 403
    assert client.post("/api/v1/studies", json=TINY, headers=keys["a_operator"]).status_code == 403
    # one running or queued study of a name at a time
    assert client.post("/api/v1/studies", json=TINY, headers=keys["a_admin"]).status_code == 202
    r = client.post("/api/v1/studies", json=TINY, headers=keys["a_admin"])
    assert r.status_code == 409 and "already queued or running" in r.text


def test_a_failed_study_says_why_and_its_retry_resumes_it(client, keys, ctx, monkeypatch):
    from liftcore.study import run as study_run

    jid = client.post("/api/v1/studies", json={**TINY, "name": "flaky"}, headers=keys["a_admin"]).json()["job_id"]
    real = study_run.run_study

    def broken(*a, **kw):
        raise ValueError("the synthetic trip left the travel")

    monkeypatch.setattr(study_run, "run_study", broken)
    assert runner.run_job(ctx, jid) == "failed"
    got = client.get(f"/api/v1/studies/{jid}", headers=keys["a_viewer"]).json()
    assert got["status"] == "failed" and got["error"].startswith("the study failed: ValueError: the synthetic trip left the travel")
    r = client.post("/api/v1/studies", json={**TINY, "name": "flaky"}, headers=keys["a_admin"])
    assert r.status_code == 409 and f"/api/v1/jobs/{jid}/retry" in r.text
    monkeypatch.setattr(study_run, "run_study", real)
    assert client.post(f"/api/v1/jobs/{jid}/retry", headers=keys["a_admin"]).status_code == 202
    assert runner.run_job(ctx, jid) == "done"
    got = client.get(f"/api/v1/studies/{jid}", headers=keys["a_viewer"]).json()
    assert got["status"] == "done" and got["error"] is None and got["result"]["pairs"] == 1
