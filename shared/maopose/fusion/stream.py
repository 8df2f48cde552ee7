"""Fusion on the bus: the 2D people of every camera at a tick (those in by its deadline, from the
backbones alive) fused into 3D people, published as `pose3d` and `quality`, and scored against the
truth (`eval`) once that is in too."""

import time

import numpy as np

from ..metrics import (MISSING_ERROR_MM, match_people, mpjpe_mm, target_mpjpe_mm, visibility_per_person,
                       visibility_reward)
from ..plumbing.bus import now_ns
from ..plumbing.schema import joints_to_wire
from .ticks import TickViews, due_ticks, wait_s
from .views import fuse_views, known_ids, people_of


class FusionService:
    """Fuses each tick when its views are in or its deadline passed; `target`: the person whose
    MPJPE is given apart (the drones' world), else None."""

    def __init__(self, bus, recon, dome, cameras, deadline_ms, target=None):
        self.bus, self.recon, self.dome, self.cameras, self.target = bus, recon, dome, cameras, target
        self.deadline_ns = deadline_ms * 1e6
        self.pending = TickViews(expected=range(cameras))
        # cameras whose backbone left (its token went): fusion stops waiting for them. Every other
        # camera is waited for, up to the deadline: a backbone fusion has not heard of yet may be one
        # whose token is still on its way (waiting only for announced ones fused a first tick short)
        self.gone = set()   # under self.pending.cond, as the `expected` cameras made from it
        bus.watch_alive("backbone", self._on_backbone)
        bus.subscribe(bus.keys.pose2d(), "pose2d", lambda k, m: self.pending.add_view(m))
        bus.subscribe(bus.keys.truth, "truth", lambda k, m: self.pending.add_truth(m))

    def _on_backbone(self, ident, present):
        cams = {int(c) for c in ident.split(",") if c.isdigit()}
        with self.pending.cond:  # a tick that now has every view it waits for is fused at once
            (self.gone.difference_update if present else self.gone.update)(cams)
            self.pending.expected = set(range(self.cameras)) - self.gone
            self.pending.cond.notify_all()

    def run(self, stop):
        bus, pending = self.bus, self.pending
        last_fused, sleep_s = -1, 0.0
        estimates = {}  # fused ticks waiting for their truth: tick -> (estimate, viewpoints, identified)
        while not stop.is_set():
            with pending.cond:
                pending.cond.wait(sleep_s)
                due = [(t, pending.views.pop(t)) for t in due_ticks(pending.views, pending.capture_ns, last_fused,
                                                                      pending.expected, now_ns() - self.deadline_ns)]
                for t, _ in due:
                    pending.capture_ns.pop(t, None)
                for old in [t for t in pending.views if t <= last_fused]:  # views that came after their tick was fused
                    bus.telemetry.late_messages.labels(key=bus.keys.pose2d()).inc(len(pending.views.pop(old)))
                    pending.capture_ns.pop(old, None)
                # MPJPE for fused ticks whose truth is in (it may come after the views)
                scored = [(t, pending.truth.pop(t), estimates.pop(t)) for t in list(estimates) if t in pending.truth]
                for old in [t for t in pending.truth if t < last_fused - 10]:
                    pending.truth.pop(old)
                for old in [t for t in estimates if t < last_fused - 10]:
                    estimates.pop(old)
                # views that come while a tick is fused (outside the lock) wake nobody: look again at once
                sleep_s = 0.0 if due else wait_s(pending.capture_ns, last_fused, self.deadline_ns, now_ns())
            for t, truth, (estimate, viewpoints, identified) in scored:
                self.score(t, truth, estimate, viewpoints, identified)
            for t, views in due:
                last_fused = t
                try:
                    estimates[t] = (*self.fuse(t, views), known_ids(views))
                except Exception:  # a tick that cannot be fused is dropped and counted; the next is fused
                    bus.telemetry.bad_message(bus.keys.pose2d(), f"tick {t} could not be fused")
                    bus.log.exception("fusing tick %d failed", t)

    def fuse(self, tick, views):
        """Triangulate and filter one tick; publish 3D poses and quality. Returns (estimate, viewpoints)."""
        bus, recon = self.bus, self.recon
        start = time.perf_counter()
        cams, detections, viewpoints, estimate = fuse_views(recon, self.dome, views)
        stage_s = time.perf_counter() - start
        capture_ns = views[cams[0]]["capture_ns"]
        bus.telemetry.observe_stage("fusion", stage_s)
        published_ns = now_ns()
        bus.put(bus.keys.pose3d, "pose3d", tick=tick, capture_ns=capture_ns,
                people=joints_to_wire(people_of(estimate, recon.fresh)), ids=recon.ids.astype(np.int32),
                views=cams, stage_s=stage_s, published_ns=published_ns,
                backbone_s=np.array([views[c]["stage_s"] for c in cams]))
        bus.telemetry.end_to_end.labels(path="capture_to_pose3d").observe((published_ns - capture_ns) / 1e9)
        fraction, _ = visibility_per_person(detections)
        bus.put(bus.keys.quality, "quality", tick=tick, visibility=fraction.astype(float),
                reward_q=float(visibility_reward(detections)))
        return estimate, viewpoints

    def score(self, tick, truth, estimate, viewpoints, identified):
        if not identified:  # a CNN's people: scored against the truth person they match
            estimate = match_people(estimate, *truth)
        error_mm = mpjpe_mm(estimate, *truth) if truth[0].shape == estimate.shape else MISSING_ERROR_MM
        self.bus.telemetry.mpjpe_mm.set(error_mm)
        self.bus.put(self.bus.keys.eval, "eval", tick=tick, mpjpe_mm=error_mm, viewpoints=[int(v) for v in viewpoints],
                     target_mpjpe_mm=target_error_mm(self.target, estimate, *truth))


def target_error_mm(target, estimate, joints, valid):
    """The followed person's MPJPE (the drones' world), or None where there is none to give."""
    if target is None or target >= len(joints) or joints.shape != estimate.shape:
        return None
    error = target_mpjpe_mm(estimate, joints, valid, target)
    return None if np.isnan(error) else error
