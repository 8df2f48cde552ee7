"""A 2D backbone worker for one or several cameras: each frame becomes 2D people (to fusion) and a
feature map (to the camera's agent)."""

import time

from maopose.backbones import make_backend
from maopose.bus import Bus, env, run_service, service_parser, stop_event
from maopose.node import add_detector_arg
from maopose.schema import joints_to_wire
from maopose.world.detector import DetectorConfig


def main(argv=None):
    p = service_parser(__doc__)
    p.add_argument("--camera", type=int, action="append",
                   help="camera id to serve (repeatable; env MAOPOSE_BACKBONE_CAMERAS='0,1,...')")
    p.add_argument("--backend", default=env("BACKEND", "sim"), help="2D backbone backend (sim)")
    add_detector_arg(p)  # the sim backend's
    args = p.parse_args(argv)
    cameras = args.camera or [int(c) for c in env("BACKBONE_CAMERAS", "0").split(",") if c != ""]
    options = {"detector": DetectorConfig.from_overrides(args.detector)} if args.detector else {}
    backend = make_backend(args.backend, **options)
    # each frame: a feature and a pose2d per camera served, put at once
    bus = Bus("backbone", ",".join(map(str, cameras)), args, tx_queue=min(2 * len(cameras) + 2, 16))
    stop = stop_event()

    def on_frame(key, payload, received_ns):
        frame = bus.decode(key, "frame", payload)
        if frame is None:
            return
        start = time.perf_counter()
        out = backend.infer(frame)
        stage_s = time.perf_counter() - start
        bus.telemetry.observe_stage("backbone", stage_s)
        cam = frame["camera"]
        header = dict(tick=frame["tick"], capture_ns=frame["capture_ns"], camera=cam, viewpoint=frame["viewpoint"],
                      stage_s=stage_s)
        bus.put(bus.keys.feature(cam), "feature", **header, feature=out.feature, n_people=out.n_people)
        bus.put(bus.keys.pose2d(cam), "pose2d", **header, people=joints_to_wire(out.people), ids=out.ids,
                id_space=out.id_space)

    bus.subscribe_raw([bus.keys.frame(cam) for cam in cameras], on_frame)
    for cam in cameras:
        bus.announce(ident=cam)
    bus.log.info("backend %s serving cameras %s", backend.name, cameras)
    stop.wait()
    bus.close()


if __name__ == "__main__":
    run_service(main)
