"""Prometheus metrics of the API, in a registry of its own per app: what the store holds,
read at scrape time (alerts by the worst severity they reached and status, commands by reply
status, the diagnosis counters summed over every diagnosis process that saved some, the N
workers of a sharded diagnosis included, the command latency histogram), and the HTTP
requests answered by route and status."""

from __future__ import annotations

import logging

from prometheus_client import CollectorRegistry, Counter
from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily, HistogramMetricFamily

from fdir.service.store import NOT_SENT, REPLY_STATUSES, AlertStore
from fdir.telemetry import SEVERITIES

ALERT_STATUSES = ("open", "closed")
PENDING = "pending"  # a command with no reply recorded yet
LATENCY_BUCKETS_S = (0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0)
DROPPED_PREFIX = "dropped_"

log = logging.getLogger("fdir.api")


class StoreCollector:
    """Reads the store at each scrape; `fdir_store_up` is 0 when it cannot be read."""

    def __init__(self, store: AlertStore):
        self.store = store

    def describe(self):
        return []

    def collect(self):
        up = GaugeMetricFamily("fdir_store_up", "1 when the alert store could be read")
        try:
            families = self._families()
        except self.store.errors as e:
            log.warning("metrics: store %s cannot be read: %s", self.store.path, e)
            up.add_metric([], 0)
            yield up
            return
        up.add_metric([], 1)
        yield up
        yield from families

    def _families(self) -> list:
        alert_counts = self.store.alert_counts()
        command_counts = self.store.command_counts()
        counters = self.store.counters()
        latencies_ms = self.store.command_latencies_ms()

        alerts = GaugeMetricFamily("fdir_alerts", "Alerts in the store by status and by the"
                                   " worst severity they reached (an alert paged CRITICAL"
                                   " counts as CRITICAL after it was lowered)",
                                   labels=["severity", "status"])
        grid = {(s, st): 0 for s in SEVERITIES for st in ALERT_STATUSES}
        for (severity, status), n in {**grid, **alert_counts}.items():
            alerts.add_metric([severity, status], n)

        commands = GaugeMetricFamily("fdir_commands", "Commands in the store by the status of"
                                     f" their last reply ({PENDING}: none yet; {NOT_SENT}:"
                                     " decided on replayed telemetry, never sent)",
                                     labels=["reply_status"])
        by_status = {s: 0 for s in (*REPLY_STATUSES, NOT_SENT, PENDING)}
        for status, n in command_counts.items():
            by_status[status or PENDING] = n
        for status, n in by_status.items():
            commands.add_metric([status], n)

        samples = CounterMetricFamily("fdir_samples", "Samples diagnosed (diagnosis counters,"
                                      " summed over the diagnosis processes)")
        dropped = CounterMetricFamily("fdir_dropped", "Messages dropped by the diagnosis, by"
                                      " reason", labels=["reason"])
        other = GaugeMetricFamily("fdir_diagnose_counter", "The other diagnosis counters saved"
                                  " in the store, summed over the diagnosis processes",
                                  labels=["name"])
        for name, value in counters.items():
            if name == "samples":
                samples.add_metric([], value)
            elif name.startswith(DROPPED_PREFIX):
                dropped.add_metric([name[len(DROPPED_PREFIX):]], value)
            else:
                other.add_metric([name], value)

        latency = HistogramMetricFamily("fdir_command_latency_seconds", "From the arrival of"
                                        " the sample a command answers to its reply",
                                        labels=["reply_status"])
        for status in sorted({s for s, _ in latencies_ms}):
            values_s = [ms / 1e3 for s, ms in latencies_ms if s == status]
            buckets = [(repr(b), sum(v <= b for v in values_s)) for b in LATENCY_BUCKETS_S]
            latency.add_metric([status], buckets + [("+Inf", len(values_s))],
                               sum_value=sum(values_s))
        return [alerts, commands, samples, dropped, other, latency]


def registry_for(store: AlertStore) -> tuple[CollectorRegistry, Counter]:
    """A registry holding the store collector, and its HTTP request counter."""
    registry = CollectorRegistry()
    registry.register(StoreCollector(store))
    requests = Counter("fdir_api_requests", "HTTP requests answered",
                       ["method", "route", "status"], registry=registry)
    return registry, requests


class RequestCounting:
    """ASGI middleware counting answered requests by method, route template and status (the
    template, not the path, so that ids do not make new series)."""

    def __init__(self, app, counter: Counter):
        self.app = app
        self.counter = counter

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        status = [500]

        async def send_counted(message):
            if message["type"] == "http.response.start":
                status[0] = message["status"]
            await send(message)

        try:
            await self.app(scope, receive, send_counted)
        finally:
            route = getattr(scope.get("route"), "path", "unmatched")
            self.counter.labels(scope["method"], route, str(status[0])).inc()
