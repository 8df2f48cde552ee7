"""What `maopose up` reads off the bus: commits, 3D poses, MPJPE, each stage's timing, and which
stage has gone quiet (a service that produced nothing for longer than a tick or two)."""

import threading
import time
from array import array

import numpy as np

from .metrics import SUCCESS_MM
from .timing import commit_timing, percentiles_ms

# the stages timed as messages come; the Consensus round is read from the commits (commit_timing)
STAGES = ("capture", "backbone", "agent_encode", "agent_plan", "fusion")
# what is kept of each commit for the run's summary (a run of hours keeps one a tick)
COMMIT_KEPT = ("tick", "targets", "fallbacks", "deadline_missed", "capture_ns", "commit_ns", "consensus_s")


def stale_after_s(rate_hz):
    """How long a stage may produce nothing before it counts as down: a second, or two ticks of a
    slower clock."""
    return max(1.0, 2.0 / rate_hz) if rate_hz > 0 else 1.0


class Outages:
    """When each producer (world, coordinator, fusion, a camera's backbone, an agent) last produced
    something, and every span it produced nothing for longer than `stale_s`."""

    def __init__(self, stale_s):
        self.stale_s = stale_s
        self.last = {}    # name -> monotonic time of its last output
        self.spans = {}   # name -> lengths (s) of its closed outages
        self.recovered_at = {}  # name -> when its last outage ended
        self.upstream = {}      # name -> the producers its output waits for

    def seen(self, name, now, upstream=()):
        """`name` produced something at `now`. `upstream`: the producers whose output `name` waits
        for or is seen through (a camera's backbone in fusion's 3D poses); a quiet span of `name`
        that began before one of them came back from one of its own is that one's outage, not name's."""
        last = self.last.get(name)
        self.upstream[name] = upstream
        if last is not None and now - last > self.stale_s:
            if not self._because_of_upstream(name, last, quiet=()):
                self.spans.setdefault(name, []).append(now - last)
            self.recovered_at[name] = now
        self.last[name] = now

    def _because_of_upstream(self, name, last, quiet):
        """Whether name, quiet since `last`, is so because an upstream producer is quiet too (in
        `quiet`) or came back after `last` (name is catching up)."""
        return any(u in quiet or last < self.recovered_at.get(u, float("-inf")) for u in self.upstream.get(name, ()))

    def down(self, now):
        """{name: seconds since its last output} for every producer quiet longer than stale_s on its
        own account: not one quiet because of an upstream one."""
        quiet = {name: now - last for name, last in self.last.items() if now - last > self.stale_s}
        return {name: s for name, s in quiet.items() if not self._because_of_upstream(name, self.last[name], quiet)}

    def summary(self, now):
        """{name: {"count", "total_s", "longest_s", "open"}} for every producer that went quiet (an
        outage still going at `now` counts, with "open": true)."""
        out = {}
        for name in sorted(set(self.spans) | set(self.down(now))):
            spans = list(self.spans.get(name, []))
            still = self.down(now).get(name)
            if still is not None:
                spans.append(still)
            out[name] = {"count": len(spans), "total_s": round(float(sum(spans)), 3),
                         "longest_s": round(float(max(spans)), 3), "open": still is not None}
        return out


# what each producer's output waits for: the world captures on a commit, fusion fuses the world's
# frames, a camera's backbone is seen in fusion's 3D poses and an agent in the commits
UPSTREAM = {"world": ("coordinator",), "fusion": ("world",), "backbone": ("fusion",),
            "agent": ("coordinator", "world")}   # an agent plans when asked, for the frames the world captured


def down_text(down):
    """'fusion down 3.2 s, backbone 1 down 1.4 s' from Outages.down(), the longest first."""
    return ", ".join(f"{name} down {seconds:.1f} s" for name, seconds in sorted(down.items(), key=lambda item: -item[1]))


class Monitor:
    """What `maopose up` reads off the bus: commits, 3D poses, MPJPE and each stage's timing."""

    def __init__(self, bus, expected_tokens=None, rate_hz=10.0, agents=True):
        """`expected_tokens`: the liveliness tokens of a whole stack (world, fusion, a backbone per
        camera, an agent per camera where agents plan), for the status line while it starts;
        `agents`: agent services plan (a camera that holds is then its agent's outage)."""
        self.expected_tokens, self.agents = expected_tokens, agents
        self.lock = threading.Lock()
        self.commits, self.evals, self.pose3d = {}, {}, {}
        self.target_evals, self.flown = {}, {}   # the drones' world: the target's MPJPE, each tick's flight
        self.views = {}      # tick -> the cameras its 3D pose was fused from
        self.stage_s = {s: array("d") for s in STAGES}   # 8 bytes a figure, not a Python float's 32
        self.first_tick_at = None   # when the first frame's truth came
        self.first_commit_at = None  # when the first tick's commit came
        self.joined = {}     # (service, id) -> monotonic times its liveliness token appeared
        self.outages = Outages(stale_after_s(rate_hz))
        self.last_eval_at = None
        # what the run's loop asks 20 times a second and the status line once, kept as the messages
        # come: scanning every commit each time cost 0.4 ms a tick after 60 s and 14 ms after an hour
        self._ticks, self._last_commit_at, self._fallbacks, self._misses = 0, None, 0, 0
        self._last = {"commits": -1, "evals": -1, "target_evals": -1}   # the highest tick of each
        k = bus.keys
        for service in ("agent", "backbone", "world", "fusion", "recorder"):
            bus.watch_alive(service, self._presence(service))
        bus.subscribe(k.commit, "commit", self._on_commit)
        bus.subscribe(k.eval, "eval", self._on_eval)
        bus.subscribe(k.pose3d, "pose3d", self._on_pose3d)
        bus.subscribe(k.truth, "truth", self._on_truth)
        bus.subscribe(k.drones, "drones", self._on_drones)

    def _on_drones(self, key, m):
        with self.lock:
            self.flown[m["tick"]] = (m["travel_cm"], m["collided"])

    def _presence(self, service):
        def on_change(ident, present):
            if present:
                with self.lock:
                    self.joined.setdefault((service, ident), []).append(time.monotonic())
        return on_change

    def _on_eval(self, key, m):
        with self.lock:
            self.evals[m["tick"]] = m["mpjpe_mm"]
            self._last["evals"] = max(self._last["evals"], m["tick"])
            if m["target_mpjpe_mm"] is not None:
                self.target_evals[m["tick"]] = m["target_mpjpe_mm"]
                self._last["target_evals"] = max(self._last["target_evals"], m["tick"])
            self.last_eval_at = time.monotonic()

    def _on_truth(self, key, m):
        now = time.monotonic()
        with self.lock:
            if self.first_tick_at is None:
                self.first_tick_at = now
            self.stage_s["capture"].append(m["stage_s"])
            self.outages.seen("world", now, upstream=UPSTREAM["world"])

    def _on_commit(self, key, m):
        now = time.monotonic()
        with self.lock:
            before = self.commits.get(m["tick"])      # a commit repeated for its tick replaces the first
            if before is None and m["tick"] >= 0:
                self._ticks += 1
            if before is not None:
                self._fallbacks -= len(before["fallbacks"])
                self._misses -= bool(before["deadline_missed"])
            self.commits[m["tick"]] = {**{k: m[k] for k in COMMIT_KEPT}, "received_at": now}
            self._fallbacks += len(m["fallbacks"])
            self._misses += bool(m["deadline_missed"])
            self._last_commit_at = now
            self._last["commits"] = max(self._last["commits"], m["tick"])
            if m["tick"] >= 0 and self.first_commit_at is None:
                self.first_commit_at = now
            if m["tick"] >= 0:
                planned = [i for i, s in enumerate(m["plan_s"]) if i not in m["fallbacks"] and s > 0]
                self.stage_s["agent_plan"].extend(m["plan_s"][planned])
                self.stage_s["agent_encode"].extend(m["encode_s"][planned])
                self.outages.seen("coordinator", now)
                for i in set(range(len(m["targets"]))) - set(m["fallbacks"]) if self.agents else ():
                    self.outages.seen(f"agent {i}", now, upstream=UPSTREAM["agent"])  # one that held is down

    def _on_pose3d(self, key, m):
        now = time.monotonic()
        with self.lock:
            self.pose3d[m["tick"]] = (m["published_ns"] - m["capture_ns"]) / 1e9
            self.views[m["tick"]] = [int(c) for c in m["views"]]
            self.stage_s["fusion"].append(m["stage_s"])
            self.stage_s["backbone"].extend(m["backbone_s"])
            self.outages.seen("fusion", now, upstream=UPSTREAM["fusion"])
            for camera in m["views"]:
                self.outages.seen(f"backbone {int(camera)}", now, upstream=UPSTREAM["backbone"])

    def ticks(self):
        with self.lock:
            return self._ticks

    def last_commit_at(self):
        with self.lock:
            return self._last_commit_at

    def _latest(self, name, n=50):
        """The values of the last `n` ticks (of ticks 0 on) of self.<name>, in tick order; under self.lock."""
        by_tick, last = getattr(self, name), self._last[name]
        return [by_tick[t] for t in range(max(0, last - n + 1), last + 1) if t in by_tick]

    def down(self):
        """(Outages.down() now, the age in seconds of the last MPJPE where it is stale, else None)."""
        now = time.monotonic()
        with self.lock:
            down = self.outages.down(now)
            age = None if self.last_eval_at is None else now - self.last_eval_at
        return down, age if age is not None and age > self.outages.stale_s else None

    def paths(self):
        """(T, N) viewpoints of frames 0..T-1 (frame t at the targets of commit t-1)."""
        with self.lock:
            ticks = sorted(t for t in self.commits if t >= 0)
            return np.array([self.commits[t - 1]["targets"] for t in ticks if t - 1 in self.commits], int)

    def summary(self, dome):
        with self.lock:
            commits = [self.commits[t] for t in sorted(self.commits) if t >= 0]
            evals = [self.evals[t] for t in sorted(self.evals)]
            e2e_pose = list(self.pose3d.values())
            stages = {s: percentiles_ms(v) for s, v in self.stage_s.items() if v}
            outages = self.outages.summary(time.monotonic())
            target = [self.target_evals[t] for t in sorted(self.target_evals)]
            flown = [self.flown[t] for t in sorted(self.flown)]
        paths = self.paths()
        span_s = (commits[-1]["commit_ns"] - commits[0]["commit_ns"]) / 1e9 if len(commits) > 1 else 0.0
        moves = [float(np.mean(dome.geodesic_cm(a, b))) for a, b in zip(paths[:-1], paths[1:])]
        if flown:  # drones: the paths they flew, not the viewpoints they were sent to
            moves = [float(np.mean(travel)) for travel, _ in flown[1:]]
        timing = commit_timing(commits)
        drones = {} if not flown else {
            "target_mpjpe_mm": float(np.mean(target)) if target else None, "target_mpjpe_ticks": len(target),
            "success_rate": float(np.mean(np.array(target) < SUCCESS_MM)) if target else None,
            "collisions_per_1000_drone_ticks": 1000.0 * sum(int(c.sum()) for _, c in flown) / sum(len(c) for _, c in flown)}
        return {**drones,
            "ticks": len(commits),
            "rate_hz": (len(commits) - 1) / span_s if span_s > 0 else 0.0,
            "deadline_misses": timing["deadline_misses"],
            "fallbacks": timing["fallbacks"],
            "mpjpe_mm": float(np.mean(evals)) if evals else None,
            "mpjpe_ticks": len(evals),  # the ticks fused and scored by the end (the last may not be)
            "camdist_cm": float(np.mean(moves)) if moves else 0.0,
            "latency_ms": {"capture_to_commit": timing["capture_to_commit"],
                           "capture_to_pose3d": percentiles_ms(e2e_pose), **stages, "consensus": timing["consensus"]},
            "consensus_ms": timing["consensus"],
            "outages": outages,
            "paths": paths.tolist(),
            "mpjpe_mm_per_tick": evals,
        }

    def status_line(self):
        with self.lock:
            commits, mpjpe, target = (self._latest(name) for name in ("commits", "evals", "target_evals"))
            fallbacks, misses = self._fallbacks, self._misses
            up = sum(service != "recorder" for service, _ in self.joined)  # the recorder is not waited for
        if not commits:  # the start takes seconds on few cores (13 processes importing their libraries)
            ready = f": {up} of {self.expected_tokens} ready (world, fusion, each camera's backbone and agent)" \
                if self.expected_tokens else ""
            return f"waiting for the first tick{ready} ..."
        e2e = percentiles_ms([(c["commit_ns"] - c["capture_ns"]) / 1e9 for c in commits])
        span = (commits[-1]["commit_ns"] - commits[0]["commit_ns"]) / 1e9
        rate = (len(commits) - 1) / span if span > 0 else 0.0
        down, mpjpe_age = self.down()
        m = f"{np.mean(mpjpe):6.1f} mm" if mpjpe else "   -  mm"
        if mpjpe_age is not None:  # the last value is not the run's now: say so rather than repeat it
            m = f"stale (last {np.mean(mpjpe):.1f} mm, {mpjpe_age:.1f} s ago)"
        if target:  # the drones' world: what counts is the target's
            m = f"{m}  target {np.mean(target):6.1f} mm"
        line = (f"tick {commits[-1]['tick']:6d}  {rate:5.1f} Hz  capture->commit p50 {e2e['p50']:5.1f} "
                f"p99 {e2e['p99']:5.1f} ms  MPJPE {m}  fallbacks {fallbacks}  misses {misses}")
        return line + (f"  {down_text(down)}" if down_text(down) else "")
