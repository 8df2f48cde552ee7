"""One camera's MAO-Pose agent: encodes its camera's feature map as soon as it arrives, says it is
ready, and answers the coordinator's plan query (Consensus) with only the work that depends on the
earlier agents' plans. A query that comes before this tick's feature is answered when the feature
is in (the asker's timeout is its deadline), so the coordinator need not wait for every `ready`."""

import os
import threading
import time

import numpy as np
import torch

from maopose.bus import Bus, env, run_service, stop_event
from maopose.node import dome_of, parser
from maopose.policy.camera_agent import CameraAgent
from maopose.policy.planner import load_planner

DEFAULT_POLICY = os.path.join("models", "maopose-5cam.pt")


def main(argv=None):
    p = parser(__doc__)
    p.add_argument("--agent", type=int, default=int(env("AGENT", "0")), help="agent id = its camera (env MAOPOSE_AGENT)")
    p.add_argument("--policy", default=env("POLICY", DEFAULT_POLICY), help="trained checkpoint (any agents variant)")
    args = p.parse_args(argv)
    torch.set_num_threads(1)  # many small processes share the cores; one thread each is fastest
    dome = dome_of(args)
    planner = load_planner(args.policy)
    planner.check(dome, args.cameras)
    agent = CameraAgent(planner.agents, args.agent, dome, planner.kappa, planner.communicate)
    feature_shape = tuple(planner.meta["feature_shape"])
    warm_up(agent, feature_shape)

    bus = Bus("agent", args.agent, args)
    stop = stop_event()
    state = threading.Condition()   # guards the agent between the feature thread and the query callback
    encoded = {"tick": None, "capture_ns": 0, "encode_s": 0.0}

    pending = {}  # a plan query that came before its tick's feature: request, respond, arrival

    def answer(request, respond, arrived):
        start = time.perf_counter()
        plan = agent.plan(agent.heard(request["earlier"]))
        compute_s = time.perf_counter() - start
        bus.telemetry.observe_stage("agent_plan", compute_s)
        respond(dict(tick=request["tick"], capture_ns=encoded["capture_ns"], agent=args.agent,
                     viewpoint=plan.viewpoint, azimuth=plan.azimuth, elevation=plan.elevation, logp=plan.logp,
                     compute_s=compute_s, encode_s=encoded["encode_s"], waited_s=start - arrived))

    def on_feature(key, m):
        if m["feature"].shape != feature_shape or not 0 <= m["viewpoint"] < dome.size:
            bus.telemetry.bad_message(key, f"feature {list(m['feature'].shape)} at viewpoint {m['viewpoint']}, "
                                           f"the policy wants {list(feature_shape)} on a {dome.size}-viewpoint dome")
            return
        start = time.perf_counter()
        with state:
            agent.ingest(m["tick"], m["feature"], m["n_people"], m["viewpoint"], first=m["tick"] == 0)
            stage_s = time.perf_counter() - start
            encoded.update(tick=m["tick"], capture_ns=m["capture_ns"], encode_s=stage_s)
            waiting = pending.pop("query", None)
            if waiting and waiting[0]["tick"] == m["tick"]:
                answer(*waiting)
            elif waiting and waiting[0]["tick"] > m["tick"]:
                pending["query"] = waiting
            elif waiting:
                waiting[1](f"agent {args.agent}: the feature of tick {waiting[0]['tick']} never came")
        bus.telemetry.observe_stage("agent_encode", stage_s)
        bus.put(bus.keys.ready(args.agent), "ready", tick=m["tick"], capture_ns=m["capture_ns"], agent=args.agent,
                viewpoint=m["viewpoint"], stage_s=stage_s)

    def on_plan(request, respond):
        tick, earlier = request["tick"], request["earlier"]
        if len(earlier) != args.agent or not all(0 <= v < dome.size for v in earlier):
            respond(f"agent {args.agent} expected {args.agent} earlier plans on the dome, got {earlier}")
            return
        with state:
            if encoded["tick"] == tick:
                answer(request, respond, time.perf_counter())
            elif encoded["tick"] is not None and encoded["tick"] > tick:
                respond(f"agent {args.agent} is past tick {tick} (at {encoded['tick']})")
            else:  # answered when the feature comes; a newer query replaces an older one
                older = pending.pop("query", None)
                if older:
                    older[1](f"agent {args.agent}: superseded by the query of tick {tick}")
                pending["query"] = (request, respond, time.perf_counter())

    # Features come through a channel read by a thread of our own, so that encoding never holds up
    # the session's callbacks (zenoh runs them one after another).
    def on_feature_bytes(key, payload, received_ns):
        message = bus.decode(key, "feature", payload)
        if message is not None:
            on_feature(key, message)

    bus.subscribe_raw(bus.keys.feature(args.agent), on_feature_bytes)
    bus.queryable(bus.keys.plan(args.agent), on_plan)
    bus.announce()
    bus.log.info("policy %s (%s) ready on camera %d", args.policy, planner.name, args.agent)
    stop.wait()
    bus.close()  # ends the feature thread's recv() too


def warm_up(agent, feature_shape):
    """First forward passes are slow (allocation, kernel choice): pay for them before joining."""
    for _ in range(3):
        agent.ingest(-1, np.zeros(feature_shape, np.float16), 0, 0, first=True)
        agent.plan(agent.heard([]))


if __name__ == "__main__":
    run_service(main)
