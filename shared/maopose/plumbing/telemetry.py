"""Prometheus metrics of one service (one process, one port), with the names every dashboard reads.

Seconds are the unit; the latency buckets have one at exactly 0.1 s, the 10 Hz budget.
"""

import logging
import time

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, start_http_server

BUDGET_S = 0.1
BUCKETS_S = (0.0005, 0.001, 0.002, 0.003, 0.005, 0.0075, 0.01, 0.02, 0.05, 0.075, BUDGET_S, 0.2, 0.5, 1.0)
BAD_LOG_INTERVAL_S = 10.0


class Telemetry:
    def __init__(self, service, port=None, log=None, host="127.0.0.1"):
        """`port`: serve /metrics there (0: any free one; None: not at all), on `host` only
        (127.0.0.1 by default: a loopback stack shows its metrics to no other machine)."""
        self.service, self.log = service, log or logging.getLogger(service)
        self.registry = CollectorRegistry()
        r = self.registry
        self.stage = Histogram("maopose_stage_seconds", "time one pipeline stage took", ["stage", "service"],
                               buckets=BUCKETS_S, registry=r)
        self.end_to_end = Histogram("maopose_end_to_end_seconds", "from a frame's capture to its commit or 3D pose",
                                    ["path"], buckets=BUCKETS_S, registry=r)
        self.deadline_miss = Counter("maopose_tick_deadline_miss", "ticks committed after their deadline",
                                     registry=r)
        self.fallback = Counter("maopose_agent_fallback", "agents that held their position (late, dead, garbage)",
                                ["agent"], registry=r)
        self.bad_messages = Counter("maopose_bad_messages", "messages dropped as unusable", ["key"], registry=r)
        self.ticks = Counter("maopose_ticks", "ticks committed", registry=r)
        self.mpjpe_mm = Gauge("maopose_mpjpe_mm", "MPJPE of the last fused tick against the truth (simulation)",
                              registry=r)
        self.late_messages = Counter("maopose_late_messages", "good messages that came after their tick was done",
                                     ["key"], registry=r)
        self.service_restarts = Counter("maopose_service_restarts", "service processes started again after they died",
                                        ["service"], registry=r)
        self.deadline_miss.inc(0)
        self._bad_logged = {}
        self.port = None
        if port is not None:
            server, _ = start_http_server(port, addr=host, registry=r)
            self.port = server.server_port

    def observe_stage(self, stage, seconds):
        self.stage.labels(stage=stage, service=self.service).observe(seconds)

    def bad_message(self, key, reason):
        """Count a dropped message; log the first of each key and then one line per interval."""
        self.bad_messages.labels(key=key).inc()
        count, last = self._bad_logged.get(key, (0, -1e9))
        count += 1
        now = time.monotonic()
        if now - last >= BAD_LOG_INTERVAL_S:
            self.log.warning("dropped bad message on %s: %s (%d dropped on this key since the last line)",
                             key, reason, count)
            count, last = 0, now
        self._bad_logged[key] = (count, last)


class RecorderMetrics:
    """The recorder's own series, on its service's registry."""

    def __init__(self, telemetry):
        r = telemetry.registry
        self.recorded = Counter("maopose_recorded_messages", "good bus messages recorded, by kind", ["kind"],
                                registry=r)
        self.dropped = Counter("maopose_recorder_dropped_messages", "messages the recorder could not keep up with",
                               registry=r)
        self.recording = Gauge("maopose_recorder_recording", "1 while a session file is being written", registry=r)
        self.written = Gauge("maopose_recorder_file_bytes", "size of the session file so far", registry=r)
