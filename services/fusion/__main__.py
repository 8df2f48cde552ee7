"""Fusion: the 2D people of every camera at a tick (those that arrived by the deadline, from the
backbones alive) -> filtered 3D people, the visibility quality Q and, in simulation, MPJPE
(fusion/stream.py)."""

from maopose.fusion.reconstruct import FusionConfig, Reconstructor
from maopose.fusion.stream import FusionService
from maopose.plumbing.bus import Bus, run_service, stop_event
from maopose.plumbing.node import add_fusion_args, dome_of, parser
from maopose.plumbing.settings import DEFAULT_FUSION_DEADLINE_MS, env
from maopose.world.drones import DroneConfig


def main(argv=None):
    p = parser(__doc__)
    p.add_argument("--deadline-ms", type=float, default=env("FUSION_DEADLINE_MS", DEFAULT_FUSION_DEADLINE_MS, float),
                   help="fuse a tick this long after its capture even if some views are missing")
    args = add_fusion_args(p).parse_args(argv)
    target = DroneConfig.from_overrides(args.drones).target if args.world == "drones" else None
    recon = Reconstructor(FusionConfig(method=args.triangulation), args.fps)
    bus = Bus("fusion", 0, args, tx_queue=6)  # each tick: pose3d, quality, eval (and a late eval)
    stop = stop_event()
    fusion = FusionService(bus, recon, dome_of(args), args.cameras, args.deadline_ms, target)
    bus.announce()
    fusion.run(stop)
    bus.close()


if __name__ == "__main__":
    run_service(main)
