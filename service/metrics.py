"""Prometheus metrics of the diagnosis process (`fdir diagnose --metrics-port`), on its own
registry so that several services in one process (tests, in-process runs) never share one.

    fdir_samples_total{satellite}            estimates taken by the pipeline
    fdir_dropped_total{reason}               messages refused, by reason (pipeline and bus)
    fdir_alert_events_total{kind,event,severity}
    fdir_commands_total{action,status}       exclusion commands by outcome (ack/refused/no_reply)
    fdir_command_latency_seconds             sensor sample arrival -> command reply (acked)
    fdir_decision_latency_seconds            estimate arrival -> its diagnosis done
    fdir_last_sample_age_seconds{satellite}  age of the satellite's last estimate
"""

from __future__ import annotations

import collections

from prometheus_client import CollectorRegistry, Counter, Histogram, start_http_server
from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily

LATENCY_BUCKETS_S = (0.0005, 0.001, 0.002, 0.005, 0.01, 0.02, 0.05, 0.1, 0.2, 0.5, 1.0, 2.0, 5.0)


class _Live:
    """Figures read from the diagnosis service at scrape time (its own counters stay the
    truth)."""

    def __init__(self, service):
        self.service = service

    def collect(self):
        service = self.service
        samples = CounterMetricFamily("fdir_samples", "estimates taken by the pipeline",
                                      labels=["satellite"])
        for satellite, n in list(service.samples_by_satellite.items()):
            samples.add_metric([satellite], n)
        dropped = CounterMetricFamily("fdir_dropped", "messages refused, by reason",
                                      labels=["reason"])
        dropped_now = (collections.Counter(service.pipeline.dropped)
                       + collections.Counter(service.bus.dropped))
        for reason, n in dropped_now.items():
            dropped.add_metric([reason], n)
        ages = GaugeMetricFamily("fdir_last_sample_age_seconds",
                                 "age of each satellite's last estimate", labels=["satellite"])
        for satellite, health in service.watch.snapshot(service.clock()).items():
            ages.add_metric([satellite], health["last_sample_age_s"])
        return [samples, dropped, ages]


class DiagnoseMetrics:
    """The service registers itself (`bind`) when it is given one of these."""

    def __init__(self):
        self.registry = CollectorRegistry()
        self.alert_events = Counter("fdir_alert_events", "alert events",
                                    ["kind", "event", "severity"], registry=self.registry)
        self.commands = Counter("fdir_commands", "exclusion commands by outcome",
                                ["action", "status"], registry=self.registry)
        self.command_latency = Histogram("fdir_command_latency_seconds",
                                         "sensor sample arrival to command reply (acked)",
                                         buckets=LATENCY_BUCKETS_S, registry=self.registry)
        self.decision_latency = Histogram("fdir_decision_latency_seconds",
                                          "estimate arrival to its diagnosis done",
                                          buckets=LATENCY_BUCKETS_S, registry=self.registry)
        self._server = None

    def bind(self, service):
        self.registry.register(_Live(service))

    def serve(self, port: int, host: str = "127.0.0.1") -> int:
        """Serve /metrics on host:port (0: a free port); returns the port."""
        self._server, thread = start_http_server(port, addr=host, registry=self.registry)
        return self._server.server_port

    def close(self):
        if self._server is not None:
            self._server.shutdown()
            self._server.server_close()
            self._server = None
