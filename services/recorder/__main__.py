"""Recorder: every message on the bus, as it came, into an MCAP file, beside what Foxglove draws of
it (skeletons, cameras, the dome, 2D keypoints, the truth); with --live, the same drawings on a
Foxglove WebSocket server while the run goes on.

zenoh callbacks only queue the bytes; the main loop writes, so a slow disk never stalls the bus. A
write that fails (disk full) stops the recording with one clear log line; the service, its live
view and the rest of the stack go on.
"""

import os
import queue
import socket
import time
from pathlib import Path

from prometheus_client import Counter, Gauge

from maopose.plumbing.bus import Bus, now_ns, run_service, stop_event
from maopose.fusion.reconstruct import FusionConfig
from maopose.plumbing.node import add_fusion_args, dome_of, parser
from maopose.record.live import LiveView
from maopose.record.scene import TOPIC_STATS, SceneDrawer, drawn_topics
from maopose.record.session import RecordingError, SessionWriter
from maopose.plumbing.schema import SCHEMA_VERSION, BadMessage, decode
from maopose.plumbing.settings import env

VIEWPOINTS_EVERY_TICKS = 10  # the dome is redrawn once a second, for viewers that join late
STATS_SCHEMA = {"title": "maopose.stats", "type": "object",
                "properties": {"tick": {"type": "integer"}, "capture_to_commit_ms": {"type": "number"},
                               "consensus_ms": {"type": "number"}, "fallbacks": {"type": "integer"},
                               "mpjpe_mm": {"type": "number"}}}


def session_metadata(args):
    return {"scene": args.scene, "people": args.people or "", "frames": args.frames, "seed": args.seed,
            "fps": args.fps, "dome": args.dome, "calibration": args.calibration or "", "cameras": args.cameras,
            "prefix": args.prefix, "triangulation": args.triangulation,
            "min_confidence": FusionConfig().min_confidence, "schema_version": SCHEMA_VERSION,
            "started_ns": now_ns(), "host": socket.gethostname()}


def session_path(out):
    """`out` itself, or a new time-stamped file in it when it is a directory (a restarted recorder
    starts a new file rather than overwrite the last)."""
    if not out:
        return None
    path = Path(out)
    if out.endswith("/") or path.is_dir():
        path.mkdir(parents=True, exist_ok=True)
        return path / time.strftime("session-%Y%m%d-%H%M%S.mcap")
    return path


def drawings(drawer, kind, m):
    """(topic, Foxglove message or JSON) pairs for one good bus message."""
    if kind == "frame":
        return drawer.camera(m)
    if kind == "pose2d":
        return drawer.keypoints(m)
    if kind == "pose3d":
        return drawer.pose3d(m)
    if kind == "truth":
        return drawer.truth(m)
    if kind == "commit":
        stats = {"tick": m["tick"], "capture_to_commit_ms": (m["commit_ns"] - m["capture_ns"]) / 1e6,
                 "consensus_ms": m["consensus_s"] * 1e3, "fallbacks": len(m["fallbacks"])}
        out = [(TOPIC_STATS, stats)]
        if m["tick"] % VIEWPOINTS_EVERY_TICKS == 0 or m["tick"] < 0:
            out += drawer.viewpoints(m["capture_ns"], active=m["targets"])
        return out
    if kind == "eval":
        return [(TOPIC_STATS, {"tick": m["tick"], "mpjpe_mm": m["mpjpe_mm"]})]
    return []


def main(argv=None):
    p = add_fusion_args(parser(__doc__))
    p.add_argument("--out", default=env("RECORD", ""),
                   help="MCAP file to write, or a directory for session-<time>.mcap (env MAOPOSE_RECORD; empty: none)")
    p.add_argument("--live", action="store_true", default=env("LIVE", "") == "1",
                   help="serve a live Foxglove WebSocket view (env MAOPOSE_LIVE=1)")
    p.add_argument("--live-host", default=env("LIVE_HOST", "127.0.0.1"))
    p.add_argument("--live-port", type=int, default=env("LIVE_PORT", 8765, int))
    p.add_argument("--chunk-size-kb", type=int, default=env("RECORD_CHUNK_KB", 1024, int),
                   help="MCAP chunk size: what a killed recorder can lose at most")
    p.add_argument("--nice", type=int, default=env("RECORDER_NICE", 10, int),
                   help="lower this process's CPU priority: the pipeline's deadlines come first, the recorder has a queue")
    p.add_argument("--queue-limit", type=int, default=50000, help="messages waiting to be written before drops")
    args = p.parse_args(argv)
    os.nice(max(args.nice, 0))
    drawer = SceneDrawer(dome_of(args))
    bus = Bus("recorder", 0, args)
    registry = bus.telemetry.registry
    recorded = Counter("maopose_recorded_messages", "good bus messages recorded, by kind", ["kind"],
                       registry=registry)
    dropped = Counter("maopose_recorder_dropped_messages", "messages the recorder could not keep up with",
                      registry=registry)
    recording = Gauge("maopose_recorder_recording", "1 while a session file is being written", registry=registry)
    written = Gauge("maopose_recorder_file_bytes", "size of the session file so far", registry=registry)
    stop = stop_event()
    session = Recording(session_path(args.out), session_metadata(args), args.chunk_size_kb * 1024, bus.log,
                        recording, written)
    live = LiveView(args.live_host, args.live_port, drawn_topics(args.cameras),
                    [(TOPIC_STATS, STATS_SCHEMA)]) if args.live else None
    if live:
        bus.log.info("live Foxglove view on ws://%s:%d", args.live_host, live.port)
    pending = queue.Queue(maxsize=args.queue_limit)

    drops = 0

    def on_sample(key, payload, received_ns):
        nonlocal drops
        try:
            pending.put_nowait((key, payload, received_ns))
        except queue.Full:
            dropped.inc()
            drops += 1
            if drops % 1000 == 1:  # the first drop, then one line per thousand
                bus.log.error("writing cannot keep up: %d messages dropped so far", drops)

    bus.subscribe_raw(f"{args.prefix}/**", on_sample, capacity=4096)
    bus.announce()
    bus.log.info("recording %s to %s", f"{args.prefix}/**", session.writer.path if session.writer else "(no file)")

    def record(key, payload, log_ns):
        start = time.perf_counter()
        kind = bus.keys.kind_of(key)
        session.write(lambda w: w.raw(key, kind, payload, log_ns))
        try:
            message = decode(kind, payload) if kind else None
        except BadMessage as exc:
            bus.telemetry.bad_message(key, str(exc))  # kept in the file as it came, not drawn
            message = None
        if message is not None:
            recorded.labels(kind=kind).inc()
        if message is not None and (session.writer or live):
            for topic, drawn in drawings(drawer, kind, message):
                if isinstance(drawn, dict):
                    session.write(lambda w: w.json(topic, STATS_SCHEMA, drawn, log_ns))
                    if live:
                        live.log_json(topic, STATS_SCHEMA, drawn, log_ns)
                else:
                    session.write(lambda w: w.drawn(topic, drawn, log_ns))
                    if live:
                        live.log(topic, drawn, log_ns)
        bus.telemetry.observe_stage("record", time.perf_counter() - start)

    while not stop.is_set():
        try:
            record(*pending.get(timeout=0.1))
        except queue.Empty:
            pass
    while not pending.empty():  # what came before the stop is still written
        record(*pending.get_nowait())
    session.close()
    if live:
        live.close()
    bus.close()


class Recording:
    """The session file, until a write fails: then one log line, and the stack goes on without it."""

    def __init__(self, path, metadata, chunk_size, log, recording, written):
        self.writer = SessionWriter(path, metadata, chunk_size) if path else None
        self.log, self.recording, self.written = log, recording, written
        recording.set(self.writer is not None)

    def write(self, action):
        if self.writer is None:
            return
        try:
            action(self.writer)
            self.written.set(self.writer.file.tell())
        except RecordingError as exc:
            self.log.error("recording stopped: %s; the stack goes on without it", exc)
            self.writer.abandon()
            self.writer = None
            self.recording.set(0)

    def close(self):
        if self.writer:
            self.writer.close()
            self.log.info("closed %s: %d messages", self.writer.path, self.writer.messages)


if __name__ == "__main__":
    run_service(main)
