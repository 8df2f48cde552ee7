"""The coordinator: the tick clock, Consensus in ID order over zenoh queries, one commit per tick.

Learned agents plan in their own services: the coordinator asks each in turn, with the plans so far
and a deadline; an agent that is late, dead (no liveliness token) or answers garbage holds its
position, which is counted; a tick nothing answers (every camera cut off) is committed again once,
then as lost, every camera holding, and the clock goes on. By default the round starts once every
live agent has encoded its feature (its `ready` is in): on two cores, a round run beside the last
encodings waits for a core at every hop. Policies that plan jointly (the baselines, ACTOR) run
here, through the same Planner the in-process `maopose eval` uses (policy/coordinator.py).
"""

import numpy as np

from maopose.plumbing.bus import Bus, run_service, stop_event
from maopose.plumbing.node import parser, world_of
from maopose.plumbing.settings import DEFAULT_PLAN_DEADLINE_MS, DEFAULT_RATE_HZ, DEFAULT_READY_DEADLINE_MS, env
from maopose.policy.coordinator import Coordinator, TickTiming
from maopose.policy.planner import ActorPlanner, make_planner


def main(argv=None):
    p = parser(__doc__)
    p.add_argument("--policy", default=env("POLICY", "random"),
                   help="random | anglespread | greedy | greedy-expected | fixed | fixed=V,V,... | "
                        "actor=PATH (planned here) | maopose=PATH (agents)")
    p.add_argument("--rate", type=float, default=env("RATE", DEFAULT_RATE_HZ, float),
                   help="ticks per second; 0 free-running")
    p.add_argument("--ticks", type=int, default=env("TICKS", 0, int), help="stop after this many ticks (0: never)")
    p.add_argument("--ready-deadline-ms", type=float,
                   default=env("READY_DEADLINE_MS", DEFAULT_READY_DEADLINE_MS, float),
                   help="how long after capture to wait for the agents' features")
    p.add_argument("--plan-deadline-ms", type=float, default=env("PLAN_DEADLINE_MS", DEFAULT_PLAN_DEADLINE_MS, float),
                   help="how long one agent may take to answer its plan query")
    p.add_argument("--round-start", default=env("ROUND_START", "ready"), choices=("ready", "slot"),
                   help="ready: start Consensus when every live agent's `ready` is in (a shorter round); slot: "
                        "ask agent 0 at the clock's slot, each agent answering once its feature is in (the "
                        "round overlaps the encodings: a sooner commit, a longer round)")
    p.add_argument("--backbones-on-board", action="store_true", default=env("BACKBONES_ON_BOARD", "") == "1",
                   help="the agent services run their cameras' backbones: a tick is dated by the agents' `ready`, "
                        "and the cameras' pose2d are not read")
    p.add_argument("--startup-timeout-s", type=float, default=env("STARTUP_TIMEOUT_S", 60.0, float),
                   help="how long to wait for every service before the first tick")
    args = p.parse_args(argv)

    planner = make_planner(args.policy, args.world)
    # planners that look through every viewpoint of a tick (Greedy, ACTOR) keep them for the tick
    world = world_of(args, cache=planner.uses_truth or isinstance(planner, ActorPlanner))
    if hasattr(planner, "check"):
        planner.check(world.dome, args.cameras)
    planner.reset(world, args.cameras, np.random.default_rng([args.seed, 1]))
    bus = Bus("coordinator", 0, args)
    stop = stop_event()
    coordinator = Coordinator(bus, planner, world, args.cameras, args.fps,
                              TickTiming(args.rate, args.ready_deadline_ms, args.plan_deadline_ms, args.round_start,
                                         args.ticks, args.backbones_on_board))
    live = coordinator.wait_for_services(args.startup_timeout_s, stop)
    bus.log.info("starting: %s; %s", args.policy, ", ".join(f"{n} live {s}s" for s, n in live.items()))
    coordinator.run(stop)
    bus.close()


if __name__ == "__main__":
    run_service(main)
