"""The world: captures each tick at the committed camera positions and publishes one frame per
camera (and, in simulation, the truth), then waits for the next commit and the clock's slot. The
dome's exposure (its images rendered, where asked for) is simulated as soon as the commit is in and
sent at the slot, as real cameras would have their images then. In the drones' world the drones
fly towards the committed viewpoints, each frame says where its drone was, and the virtual dome
follows fusion's estimate of the target, so its exposure waits for the slot and that estimate."""

import numpy as np

from maopose.plumbing.bus import Bus, run_service, stop_event
from maopose.plumbing.node import CommitClock, parser, world_of
from maopose.plumbing.settings import env
from maopose.world import exposures_cache
from maopose.world.drones import DroneWorld
from maopose.world.publish import Exposures, Follower, RenderedImages, expose, image_size, publish
from maopose.world.video import video_frames


def main(argv=None):
    p = parser(__doc__)
    p.add_argument("--images", default=env("IMAGES", "none"), choices=("none", "jpeg"),
                   help="render each camera's image into its frame (jpeg), for backbones that read pixels "
                        "(env MAOPOSE_IMAGES)")
    p.add_argument("--image-size", default=env("IMAGE_SIZE", "456x256"), help="rendered images' WxH in px")
    p.add_argument("--follow-wait-ms", type=float, default=env("FOLLOW_WAIT_MS", 50.0, float),
                   help="the drones' world: how long a capture may wait for the last tick's estimate of the target "
                        "(env MAOPOSE_FOLLOW_WAIT_MS)")
    p.add_argument("--exposures-cache", default=env("EXPOSURES_CACHE", str(exposures_cache.default_folder())),
                   metavar="DIR", help="keep the table of exposures of the scene in DIR and read it from there in a later "
                                       "run or at a restart; 'none': compute it every time (env MAOPOSE_EXPOSURES_CACHE; "
                                       "default: %(default)s)")
    args = p.parse_args(argv)
    cache = None if args.exposures_cache.lower() == "none" else args.exposures_cache
    world = world_of(args)
    drones = isinstance(world, DroneWorld)
    exposures = None if drones else Exposures(world, cache)   # the drones' cameras are wherever they flew
    # recorded cameras: each frame's image is its camera's video frame; else rendered, if asked for
    images = video_frames(args.scene, world.dome, args.fps)
    if images is None and args.images != "none":
        images = RenderedImages(args.seed, image_size(args.image_size), world)
    bus = Bus("world", 0, args, tx_queue=min(args.cameras + 4, 16))  # each tick: the truth, a frame per camera
    stop = stop_event()
    clock = CommitClock(bus)
    bus.announce()
    bus.log.info("scene %s seed %d: %d people, %d frames; waiting for commits", args.scene, args.seed,
                 world.people.joints_cm.shape[1], world.frames)
    if exposures is not None and exposures.table is not None:
        bus.log.info("table of exposures %s", f"read from {exposures.read_from}" if exposures.read_from else
                     "computed" + (f", kept in {cache}" if cache else ""))
    # a coordinator that (re)starts asks where the run is, and resumes from there
    state = {"tick": -1, "targets": []}
    bus.queryable(bus.keys.world_state, lambda request, respond: respond(dict(state)),
                  request_kind="state_request", reply_kind="world_state")
    follower = Follower(bus, world, args.follow_wait_ms / 1e3) if drones else None
    for tick, commit in clock.commits(stop):
        previous = state["targets"] or None   # where the cameras were (None: the run's first capture)
        targets = np.asarray(commit["targets"])
        exposure = None if drones else expose(world, exposures, tick, targets, world.frames, images)
        if clock.wait_for_slot(commit, stop):
            break
        if drones:
            if previous:
                follower.wait_for(tick - 1, stop)
            exposure = expose(world, None, tick, targets, world.frames, images, previous)
        publish(bus, exposure)
        state.update(tick=tick, targets=[int(v) for v in commit["targets"]])
    bus.close()


if __name__ == "__main__":
    run_service(main)
