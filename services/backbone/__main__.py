"""A 2D backbone worker for one or several cameras: each frame becomes 2D people (to fusion) and a
feature map (to the camera's agent)."""

from maopose.backbones import backend_options, make_backend
from maopose.backbones.worker import BackboneWorker
from maopose.plumbing.bus import Bus, run_service, service_parser, stop_event
from maopose.plumbing.settings import add_detector_flag, env, id_list


def main(argv=None):
    p = service_parser(__doc__)
    p.add_argument("--camera", type=int, action="append",
                   help="camera id to serve (repeatable; env MAOPOSE_BACKBONE_CAMERAS='0,1,...')")
    p.add_argument("--backend", default=env("BACKEND", "sim"),
                   help="2D backbone backend: sim | cnn[=PATH] | onnx=FILE (env MAOPOSE_BACKEND)")
    p.add_argument("--backend-threads", type=int, default=env("BACKEND_THREADS", 1, int),
                   help="threads a CNN backend computes with (env MAOPOSE_BACKEND_THREADS)")
    p.add_argument("--tta", default=env("TTA", "none"), choices=("none", "rotate"),
                   help="a CNN's test-time augmentation: rotate reads each image turned 0/90/180/270 degrees too "
                        "(env MAOPOSE_TTA)")
    add_detector_flag(p)  # the sim backend's
    args = p.parse_args(argv)
    cameras = args.camera or env("BACKBONE_CAMERAS", [0], id_list)
    backend = make_backend(args.backend, threads=args.backend_threads, tta=args.tta, **backend_options(args))
    # each frame: a feature and a pose2d per camera served, put at once
    bus = Bus("backbone", ",".join(map(str, cameras)), args, tx_queue=min(2 * len(cameras) + 2, 16))
    stop = stop_event()

    BackboneWorker(bus, backend, cameras)
    bus.log.info("backend %s serving cameras %s", backend.name, cameras)
    stop.wait()
    bus.close()


if __name__ == "__main__":
    run_service(main)
