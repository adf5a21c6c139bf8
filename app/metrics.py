"""Prometheus metrics. One registry per app (no global state at import). Job gauges and the job
duration histogram are read from the ``jobs`` table at scrape time, so they cover every worker on
every machine, not only this process."""

from __future__ import annotations

import logging

from prometheus_client import CollectorRegistry, Counter, Histogram
from prometheus_client.core import GaugeMetricFamily, HistogramMetricFamily
from sqlalchemy import case, func, select
from sqlalchemy.orm import Session, sessionmaker

from app.models import JOB_STATES, Job

log = logging.getLogger(__name__)

DURATION_BUCKETS = (0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0, 60.0, 300.0)


class JobCollector:
    """Job gauges and durations from the ``jobs`` table: every tenant's, or one tenant's only
    (``tenant_id``: what a tenant's own admin may see)."""

    def __init__(self, sessions: sessionmaker[Session], tenant_id: int | None = None):
        self.sessions = sessions
        self.tenant_id = tenant_id

    def collect(self):
        scope = [] if self.tenant_id is None else [Job.tenant_id == self.tenant_id]
        try:
            with self.sessions() as s:
                counts = dict(s.execute(select(Job.status, func.count()).where(*scope).group_by(Job.status)).all())
                cols = [func.sum(case((Job.duration_s <= b, 1), else_=0)) for b in DURATION_BUCKETS]
                row = s.execute(select(func.count(Job.duration_s), func.coalesce(func.sum(Job.duration_s), 0.0),
                                       *cols).where(Job.status == "done", *scope)).one()
        except Exception as exc:  # the database is down: say so instead of failing the scrape
            log.warning("metrics: job query failed: %s", type(exc).__name__)
            up = GaugeMetricFamily("liftmon_database_up", "1 if the jobs table could be read")
            up.add_metric([], 0)
            yield up
            return
        up = GaugeMetricFamily("liftmon_database_up", "1 if the jobs table could be read")
        up.add_metric([], 1)
        yield up
        g = GaugeMetricFamily("liftmon_jobs", "jobs by state", labels=["state"])
        for st in JOB_STATES:
            g.add_metric([st], counts.get(st, 0))
        yield g
        n, total = int(row[0] or 0), float(row[1] or 0.0)
        buckets = [(str(b), int(c or 0)) for b, c in zip(DURATION_BUCKETS, row[2:])] + [("+Inf", n)]
        h = HistogramMetricFamily("liftmon_job_duration_seconds", "wall time of finished jobs, claim to done")
        h.add_metric([], buckets, total)
        yield h


class Metrics:
    def __init__(self, sessions: sessionmaker[Session]):
        self.registry = CollectorRegistry()
        self.uploads = Counter("liftmon_uploads", "trip uploads by result", ["result"], registry=self.registry)
        self.upload_bytes = Counter("liftmon_upload_bytes", "bytes of accepted trip uploads", registry=self.registry)
        self.dispatch_failures = Counter("liftmon_dispatch_failures", "jobs whose dispatch failed at upload "
                                         "(left to the reconciler)", registry=self.registry)
        self.request_latency = Histogram("liftmon_upload_latency_seconds", "trip upload handling time",
                                         registry=self.registry)
        self.registry.register(JobCollector(sessions))


def tenant_registry(sessions: sessionmaker[Session], tenant_id: int) -> CollectorRegistry:
    """A registry with one tenant's job figures only (no process counters: they sum all tenants)."""
    reg = CollectorRegistry()
    reg.register(JobCollector(sessions, tenant_id))
    return reg
