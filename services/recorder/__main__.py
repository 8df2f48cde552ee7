"""Recorder: every message on the bus, as it came, into an MCAP file, beside what Foxglove draws of
it (skeletons, cameras, the dome, 2D keypoints, the truth); with --live, the same drawings on a
Foxglove WebSocket server while the run goes on.

zenoh callbacks only queue the bytes; the main loop writes, so a slow disk never stalls the bus. A
write that fails (disk full) stops the recording with one clear log line; the service, its live
view and the rest of the stack go on.
"""

import os

from maopose.fusion.reconstruct import FusionConfig
from maopose.plumbing.bus import Bus, run_service, stop_event
from maopose.plumbing.node import add_fusion_args, dome_of, parser
from maopose.plumbing.settings import env
from maopose.plumbing.telemetry import RecorderMetrics
from maopose.record.live import LiveView
from maopose.record.recorder import Recorder
from maopose.record.scene import STATS_SCHEMA, TOPIC_STATS, SceneDrawer, drawn_topics
from maopose.record.session import Recording, session_metadata, session_path
from maopose.world.scenes import SCENES, make_people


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
    if args.scene in SCENES:   # the scene's furniture: where its people sit
        drawer.chairs = make_people(args.scene, 1, args.fps, args.people, args.seed).chairs
    bus = Bus("recorder", 0, args)
    metrics = RecorderMetrics(bus.telemetry)
    stop = stop_event()
    metadata = session_metadata(args, FusionConfig().min_confidence, args.triangulation)
    session = Recording(session_path(args.out), metadata, args.chunk_size_kb * 1024, bus.log,
                        metrics.recording, metrics.written)
    live = LiveView(args.live_host, args.live_port, drawn_topics(args.cameras),
                    [(TOPIC_STATS, STATS_SCHEMA)]) if args.live else None
    if live:
        bus.log.info("live Foxglove view on ws://%s:%d", args.live_host, live.port)
    recorder = Recorder(bus, session, drawer, metrics, live, args.queue_limit)
    bus.subscribe_raw(f"{args.prefix}/**", recorder.on_sample, capacity=4096)
    bus.announce()
    bus.log.info("recording %s to %s", f"{args.prefix}/**", session.writer.path if session.writer else "(no file)")
    recorder.run(stop)
    session.close()
    if live:
        live.close()
    bus.close()


if __name__ == "__main__":
    run_service(main)
