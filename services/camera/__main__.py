"""A real camera on the bus: frames from a video file, a stream URL or a capture device (OpenCV),
published as `frame/{camera}` with the image, at each commit's clock slot, in place of the world's.
The camera stands at its calibration's viewpoint (`--viewpoint`, the calibration's order); with no
simulation behind it the frame carries no people's truth, and a backbone that reads pixels (`cnn`,
`onnx`) finds them."""

import cv2
import numpy as np

from maopose.plumbing.bus import Bus, now_ns, run_service, service_parser, stop_event
from maopose.plumbing.node import CommitClock
from maopose.dome import DEFAULT_CALIBRATION, load_panoptic
from maopose.errors import InputError
from maopose.plumbing.settings import env
from maopose.skeleton import J
from maopose.world.render import encode_jpeg


def open_source(source):
    """A cv2.VideoCapture of a file, a URL or a device number; refused in one line if it does not open."""
    capture = cv2.VideoCapture(int(source) if source.isdigit() else source)
    if not capture.isOpened():
        raise InputError(f"--source {source}: the video does not open (expected a video file, a stream URL or a "
                         "capture device number)")
    return capture


def main(argv=None):
    p = service_parser(__doc__)
    p.add_argument("--source", default=env("CAMERA_SOURCE"),
                   help="video file, URL or device (env MAOPOSE_CAMERA_SOURCE)")
    p.add_argument("--calibration", default=env("CALIBRATION"), help="Panoptic calibration JSON (default: shipped)")
    p.add_argument("--camera", type=int, default=env("CAMERA", 0, int), help="this camera's id on the bus")
    p.add_argument("--viewpoint", type=int, default=None,
                   help="its camera in the calibration (the calibration's HD order; default: --camera)")
    p.add_argument("--loop", action="store_true", help="play a file again from its start at its end")
    args = p.parse_args(argv)
    if not args.source:
        raise InputError("--source: expected a video file, a stream URL or a capture device number")
    dome = load_panoptic(args.calibration or DEFAULT_CALIBRATION, "hd")
    viewpoint = args.camera if args.viewpoint is None else args.viewpoint
    if not 0 <= viewpoint < dome.size:
        raise InputError(f"--viewpoint {viewpoint}: expected 0 to {dome.size - 1} (the calibration's HD cameras)")
    capture = open_source(args.source)
    bus = Bus("camera", args.camera, args, tx_queue=4)
    stop = stop_event()
    clock = CommitClock(bus)
    bus.announce()
    nobody = dict(uv_px=np.zeros((0, J, 2)), depth_cm=np.zeros((0, J)), in_view=np.zeros((0, J), bool),
                  seen=np.zeros((0, J), bool), valid=np.zeros((0, J), bool))
    bus.log.info("camera %d at viewpoint %d (%s) reading %s", args.camera, viewpoint, dome.names[viewpoint],
                 args.source)
    for tick, _ in clock.ticks(stop):
        ok, image = capture.read()
        if not ok and args.loop:
            capture.set(cv2.CAP_PROP_POS_FRAMES, 0)
            ok, image = capture.read()
        if not ok:
            bus.log.warning("%s: no more frames", args.source)
            stop.wait()
            break
        data = encode_jpeg(cv2.cvtColor(image, cv2.COLOR_BGR2RGB))
        bus.put(bus.keys.frame(args.camera), "frame", tick=tick, capture_ns=now_ns(), stage_s=0.0, camera=args.camera,
                viewpoint=viewpoint, seed=0, resolution_px=[int(x) for x in dome.resolution[viewpoint]], **nobody,
                image=data, image_encoding="jpeg", image_size_px=[image.shape[1], image.shape[0]])
    bus.close()


if __name__ == "__main__":
    run_service(main)
