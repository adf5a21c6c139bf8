"""Trip upload: 202 with ids, idempotency, 409, 413, 422 naming channel and row, durable storage."""

import hashlib

import numpy as np
import pytest
from sqlalchemy import func, select

from app.models import Job, Trip
from liftcore.trip.codecs import write_trip_bytes
from liftcore.trip.triplog import TripLog
from tests.app.factories import CTYPE, trip_bytes, trip_log, upload


def _url(inst):
    return f"/api/v1/installations/{inst['id']}/trips"


@pytest.mark.parametrize("fmt", ["parquet", "csv", "json"])
def test_upload_accepted_stored_and_job_queued(client, keys, installation, sessions, settings, fmt):
    body = trip_bytes(fmt)
    r = upload(client, installation["id"], keys["a_uploader"], fmt, body=body)
    assert r.status_code == 202, r.text
    out = r.json()
    assert out["created"] is True and out["trip_uid"] == "trip-0001"
    assert out["sha256"] == hashlib.sha256(body).hexdigest()
    with sessions() as s:
        trip = s.get(Trip, out["trip_id"])
        job = s.get(Job, out["job_id"])
        assert job.trip_id == trip.id and job.status == "queued" and job.dispatched_at is not None
        assert trip.fmt == fmt and trip.n_samples == trip_log().n_rows and trip.mode == "service"
        stored = settings.data_dir / trip.storage_path
    assert stored.read_bytes() == body
    assert list(settings.tmp_dir.iterdir()) == []  # no temp file left behind


def test_reupload_same_content_returns_same_ids(client, keys, installation, sessions):
    first = upload(client, installation["id"], keys["a_uploader"]).json()
    again = upload(client, installation["id"], keys["a_uploader"])
    assert again.status_code == 202
    assert again.json() == {**first, "created": False}
    with sessions() as s:
        assert s.scalar(select(func.count()).select_from(Trip)) == 1
        assert s.scalar(select(func.count()).select_from(Job)) == 1


def test_same_trip_id_different_content_is_409(client, keys, installation, sessions):
    upload(client, installation["id"], keys["a_uploader"])
    r = upload(client, installation["id"], keys["a_uploader"], seed=7)
    assert r.status_code == 409
    assert "different content" in r.json()["detail"]
    with sessions() as s:
        assert s.scalar(select(func.count()).select_from(Trip)) == 1


def test_query_metadata_overrides_file(client, keys, installation, sessions):
    r = upload(client, installation["id"], keys["a_uploader"],
               params={"trip_id": "from-query", "load_kg": 3.5, "start_time": "2026-02-03T04:05:06+01:00"})
    assert r.status_code == 202, r.text
    with sessions() as s:
        trip = s.get(Trip, r.json()["trip_id"])
        assert trip.trip_uid == "from-query" and trip.load_kg == 3.5
        assert trip.started_at.isoformat() == "2026-02-03T03:05:06+00:00"


def test_csv_without_meta_line_needs_query_metadata(client, keys, installation, sessions):
    csv = trip_bytes("csv").split(b"\n", 1)[1]  # strip the '# liftmon.meta:' line (a device export)
    r = upload(client, installation["id"], keys["a_uploader"], "csv", body=csv)
    assert r.status_code == 422
    assert "metadata" in r.json()["detail"]
    r = upload(client, installation["id"], keys["a_uploader"], "csv", body=csv,
               params={"trip_id": "dev-1", "start_time": "2026-01-01T00:00:00Z", "rate_hz": 500, "mode": "service",
                       "start_height_m": 0.4})
    assert r.status_code == 202, r.text
    with sessions() as s:
        trip = s.get(Trip, r.json()["trip_id"])
        assert trip.meta["extra"] == {"start_height_m": 0.4} and trip.meta["rate_hz"] == 500


def test_413_from_content_length_before_reading(client, keys, installation, settings):
    r = client.post(_url(installation), content=b"x" * (settings.max_upload_bytes + 1),
                    headers={**keys["a_uploader"], "Content-Type": CTYPE["parquet"]})
    assert r.status_code == 413
    assert str(settings.max_upload_bytes) in r.json()["detail"]


def test_413_when_streamed_body_passes_the_cap(client, keys, installation, settings):
    sent = []

    def chunks():  # no Content-Length: the server must stop at the cap, not buffer the body
        for _ in range(200):
            sent.append(1)
            yield b"y" * 65536

    r = client.post(_url(installation), content=chunks(),
                    headers={**keys["a_uploader"], "Content-Type": CTYPE["csv"]})
    assert r.status_code == 413
    assert list(settings.tmp_dir.iterdir()) == []


def _bad(kind: str) -> TripLog:
    good = trip_log()
    cols = {k: np.array(v) for k, v in good.columns.items()}
    meta = good.meta
    if kind == "missing channel":
        cols.pop("i_q")
    elif kind == "nan":
        cols["v_q"][17] = np.nan
    elif kind == "inf":
        cols["alpha"][5] = np.inf
    elif kind == "non-monotonic time":
        cols["t"][300] = cols["t"][299]
    elif kind == "implausible units":
        cols["i_d"][42] = 1e6  # mA, not A
    elif kind == "gap":
        cols["t"][500:] += 0.5
    elif kind == "wrong rate":
        meta = meta.model_copy(update={"rate_hz": 1000.0})
    elif kind == "unknown channel":
        cols["temperature"] = np.zeros(len(cols["t"]))
    return TripLog(meta, cols)


EXPECTED = {  # kind -> (channel, row)
    "missing channel": ("i_q", None),
    "nan": ("v_q", 17),
    "inf": ("alpha", 5),
    "non-monotonic time": ("t", 300),
    "implausible units": ("i_d", 42),
    "gap": ("t", 500),
    "wrong rate": ("t", None),
    "unknown channel": ("temperature", None),
}


@pytest.mark.parametrize("kind", list(EXPECTED))
def test_422_names_channel_and_row(client, keys, installation, settings, kind):
    body = write_trip_bytes(_bad(kind), "parquet")
    r = upload(client, installation["id"], keys["a_uploader"], body=body)
    assert r.status_code == 422, r.text
    channel, row = EXPECTED[kind]
    problems = r.json()["problems"]
    assert {"channel": channel, "row": row} in [{"channel": p["channel"], "row": p["row"]} for p in problems], problems
    assert channel in r.json()["detail"]
    assert list(settings.tmp_dir.iterdir()) == []
    assert not (settings.trips_dir).exists() or not any(settings.trips_dir.rglob("*.parquet"))


@pytest.mark.parametrize("body, ctype, what", [
    (b"", "application/vnd.apache.parquet", "empty body"),
    (b"PAR1 not really", "application/vnd.apache.parquet", "Parquet"),
    (b"{not json", "application/json", "JSON"),
    (b'{"meta": {}, "columns": {}}', "application/json", "metadata field"),
])
def test_422_unreadable_bodies(client, keys, installation, body, ctype, what):
    r = client.post(_url(installation), content=body, headers={**keys["a_uploader"], "Content-Type": ctype})
    assert r.status_code == 422, r.text
    assert what in r.json()["detail"]


def test_415_unknown_content_type(client, keys, installation):
    r = client.post(_url(installation), content=b"abc", headers={**keys["a_uploader"], "Content-Type": "image/png"})
    assert r.status_code == 415
    assert "image/png" in r.json()["detail"]


def test_bad_query_metadata_is_422_naming_field(client, keys, installation):
    r = upload(client, installation["id"], keys["a_uploader"], params={"trip_id": "bad id with spaces"})
    assert r.status_code == 422
    assert r.json()["problems"][0]["channel"] == "query.trip_id"


def _raw_files(settings):
    return sorted(p for p in settings.trips_dir.rglob("*") if p.is_file()) if settings.trips_dir.exists() else []


def test_reupload_keeps_one_raw_file(client, keys, installation, settings):
    upload(client, installation["id"], keys["a_uploader"])
    assert upload(client, installation["id"], keys["a_uploader"]).status_code == 202
    assert upload(client, installation["id"], keys["a_uploader"], seed=7).status_code == 409
    assert len(_raw_files(settings)) == 1
    assert list(settings.tmp_dir.iterdir()) == []


def _failing_commit(monkeypatch, *, after: bool):
    """Make the next transaction commit fail like a connection lost during COMMIT: before the
    database committed (``after=False``) or after it did, the answer lost (``after=True``)."""
    from sqlalchemy.engine.base import RootTransaction
    from sqlalchemy.exc import OperationalError

    real = RootTransaction.commit

    def commit(self):
        monkeypatch.setattr(RootTransaction, "commit", real)
        if after:
            real(self)
        raise OperationalError("COMMIT", {}, ConnectionError("server closed the connection unexpectedly"))

    monkeypatch.setattr(RootTransaction, "commit", commit)


def test_failed_commit_leaves_no_raw_file(client, keys, installation, sessions, settings, monkeypatch):
    _failing_commit(monkeypatch, after=False)
    r = upload(client, installation["id"], keys["a_uploader"])
    assert r.status_code == 503 and r.headers["retry-after"].isdigit()
    assert _raw_files(settings) == [] and list(settings.tmp_dir.iterdir()) == []
    with sessions() as s:
        assert s.scalar(select(func.count()).select_from(Trip)) == 0
        assert s.scalar(select(func.count()).select_from(Job)) == 0
    r = upload(client, installation["id"], keys["a_uploader"])  # the client's retry
    assert r.status_code == 202 and r.json()["created"] is True
    assert len(_raw_files(settings)) == 1


def test_commit_lost_after_success_keeps_the_stored_trips_file(client, keys, installation, sessions, settings,
                                                               monkeypatch):
    _failing_commit(monkeypatch, after=True)
    r = upload(client, installation["id"], keys["a_uploader"])
    assert r.status_code == 503  # the server cannot know the outcome; the client retries
    with sessions() as s:
        trip = s.scalars(select(Trip)).one()
        assert (settings.data_dir / trip.storage_path).read_bytes() == trip_bytes()
    again = upload(client, installation["id"], keys["a_uploader"])
    assert again.status_code == 202 and again.json()["created"] is False and again.json()["trip_id"] == trip.id
    assert _raw_files(settings) == [settings.data_dir / trip.storage_path]


@pytest.mark.parametrize("keep", [1 << 20, 100])  # held in memory until finish(), or spilled as it comes
def test_upload_buffer_writes_hashes_and_fsyncs(tmp_path, keep):
    from app.services.storage import Upload, place

    body = bytes(range(256)) * 40
    up = Upload(tmp_path / "tmp", cap=len(body), keep_in_memory=keep)
    for k in range(0, len(body), 1000):
        up.write(body[k:k + 1000])
    assert up.read() == body
    up.finish()
    assert up.sha256 == hashlib.sha256(body).hexdigest() and up.size == len(body)
    dest = place(up, tmp_path / "trips", "1/2/x.parquet")
    assert dest.read_bytes() == body and list((tmp_path / "tmp").iterdir()) == []
    with pytest.raises(Exception, match="exceeds the limit"):
        Upload(tmp_path / "tmp", cap=10, keep_in_memory=keep).write(b"x" * 11)
