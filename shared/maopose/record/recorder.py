"""The recorder on the bus: every message queued as it came (zenoh's callbacks only queue the bytes,
so a slow disk never stalls the bus) and written by the service's main loop into the session file,
beside what Foxglove draws of it, and on the live view where one runs."""

import queue
import time

from ..plumbing.schema import BadMessage, decode
from .scene import STATS_SCHEMA, drawings


class Recorder:
    def __init__(self, bus, session, drawer, metrics, live=None, queue_limit=50000):
        """`session` a record/session.Recording, `metrics` the RecorderMetrics it reports to."""
        self.bus, self.session, self.drawer, self.metrics, self.live = bus, session, drawer, metrics, live
        self.pending = queue.Queue(maxsize=queue_limit)
        self.drops = 0

    def on_sample(self, key, payload, received_ns):
        try:
            self.pending.put_nowait((key, payload, received_ns))
        except queue.Full:
            self.metrics.dropped.inc()
            self.drops += 1
            if self.drops % 1000 == 1:  # the first drop, then one line per thousand
                self.bus.log.error("writing cannot keep up: %d messages dropped so far", self.drops)

    def record(self, key, payload, log_ns):
        start = time.perf_counter()
        bus, session, live = self.bus, self.session, self.live
        kind = bus.keys.kind_of(key)
        session.write(lambda w: w.raw(key, kind, payload, log_ns))
        try:
            message = decode(kind, payload) if kind else None
        except BadMessage as exc:
            bus.telemetry.bad_message(key, str(exc))  # kept in the file as it came, not drawn
            message = None
        if message is not None:
            self.metrics.recorded.labels(kind=kind).inc()
        if message is not None and (session.writer or live):
            for topic, drawn in drawings(self.drawer, kind, message):
                if isinstance(drawn, dict):
                    session.write(lambda w: w.json(topic, STATS_SCHEMA, drawn, log_ns))
                    if live:
                        live.log_json(topic, STATS_SCHEMA, drawn, log_ns)
                else:
                    session.write(lambda w: w.drawn(topic, drawn, log_ns))
                    if live:
                        live.log(topic, drawn, log_ns)
        bus.telemetry.observe_stage("record", time.perf_counter() - start)

    def run(self, stop):
        """Write what comes until `stop`, then what came before it."""
        while not stop.is_set():
            try:
                self.record(*self.pending.get(timeout=0.1))
            except queue.Empty:
                pass
        while not self.pending.empty():
            self.record(*self.pending.get_nowait())
