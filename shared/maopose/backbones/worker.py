"""A backbone worker on the bus: the frames of the cameras one process serves in, each camera's 2D
people (to fusion) and feature map (to its agent) out. The backbone service is this worker alone;
an agent process with its cameras' backbone on board runs it too and takes the features directly."""

import time

from ..plumbing.schema import joints_to_wire

# after a tick's first frame, how long the others may take to come before the batch goes without
# them (the world puts a tick's frames back to back: they come within a fraction of a millisecond)
BATCH_WAIT_S = 0.003


class BackboneWorker:
    def __init__(self, bus, backend, cameras, on_features=None):
        """`on_features([(camera, feature message fields)])`: called with a tick's features after
        their pose2d are out and before the features are put (the agents on board encode them
        first: the commit waits for that, not for the bus copy)."""
        self.bus, self.backend, self.cameras, self.on_features = bus, backend, list(cameras), on_features
        backend.warm_up(len(self.cameras))
        bus.subscribe_raw([bus.keys.frame(cam) for cam in self.cameras], self.on_frames, batch_wait_s=BATCH_WAIT_S)
        for cam in self.cameras:  # fusion waits only for the cameras whose backbone lives
            bus.announce("backbone", cam)

    def on_frames(self, received):
        frames = [f for f in (self.bus.decode(key, "frame", payload) for key, payload, _ in received) if f is not None]
        if not frames:
            return
        start = time.perf_counter()
        inferred = self.backend.infer_batch(frames)
        stage_s = time.perf_counter() - start  # each camera's latency is the whole batch's
        headers = []
        for frame, out in zip(frames, inferred):
            self.bus.telemetry.observe_stage("backbone", stage_s)
            header = dict(tick=frame["tick"], capture_ns=frame["capture_ns"], camera=frame["camera"],
                          viewpoint=frame["viewpoint"], stage_s=stage_s)
            self.bus.put(self.bus.keys.pose2d(frame["camera"]), "pose2d", **header, people=joints_to_wire(out.people),
                         ids=out.ids, id_space=out.id_space, camera_pose=frame.get("camera_pose"))
            headers.append(header)
        features = [dict(header, feature=out.feature, n_people=out.n_people) for header, out in zip(headers, inferred)]
        if self.on_features:
            self.on_features([(f["camera"], f) for f in features])
        for feature in features:
            self.bus.put(self.bus.keys.feature(feature["camera"]), "feature", **feature)
