"""MAO-Pose agents, one per camera, in one process or several: a process encodes its cameras'
feature maps as soon as they arrive (a tick's together), each agent says it is ready, and answers
the coordinator's plan query (Consensus) with only the work that depends on the earlier agents'
plans. With --backbone the process runs its cameras' 2D backbone itself and encodes what it makes.
A query that comes before this tick's feature is answered when the feature is in (the asker's
timeout is its deadline). As soon as agent i has answered, agent i+1 plans for the plans so far
plus i's, while the answer travels: in the same process directly, across processes told by a
`planned` message from i. The coordinator's next query then finds the plan made (it is used only
if that query carries exactly those plans)."""

import os
import time

import numpy as np

from maopose.backbones import backend_options, make_backend
from maopose.backbones.worker import BATCH_WAIT_S, BackboneWorker
from maopose.plumbing.bus import Bus, run_service, stop_event
from maopose.errors import InputError
from maopose.plumbing.node import dome_of, parser
from maopose.policy.answer import AgentService
from maopose.policy.camera_agent import CameraAgent, Encoder
from maopose.policy.planner import load_planner
from maopose.plumbing.settings import env, id_list

DEFAULT_POLICY = os.path.join("models", "maopose-5cam.pt")


def main(argv=None):
    p = parser(__doc__)
    p.add_argument("--agent", type=int, action="append",
                   help="agent id = its camera (repeatable; env MAOPOSE_AGENT='0' or '0,1,...')")
    p.add_argument("--policy", default=env("POLICY", DEFAULT_POLICY), help="trained checkpoint (any agents variant)")
    p.add_argument("--backend-threads", type=int, default=env("BACKEND_THREADS", 1, int),
                   help="threads an onboard CNN backbone computes with (env MAOPOSE_BACKEND_THREADS)")
    p.add_argument("--tta", default=env("TTA", "none"), choices=("none", "rotate"),
                   help="an onboard CNN's test-time augmentation (env MAOPOSE_TTA)")
    p.add_argument("--backbone", default=env("AGENT_BACKBONE", ""),
                   help="run this 2D backbone (sim | cnn[=PATH] | onnx=FILE) in this process on its cameras' frames "
                        "and take the features from it directly, as a camera's onboard computer would (it still "
                        "puts the 2D people and "
                        "features on the bus); default: the features of the backbone services "
                        "(env MAOPOSE_AGENT_BACKBONE)")
    args = p.parse_args(argv)
    ids = args.agent or env("AGENT", [0], id_list)
    outside = [i for i in ids if not 0 <= i < args.cameras]
    if outside:
        raise InputError(f"--agent {outside[0]}: expected an agent id from 0 to {args.cameras - 1} "
                         f"(--cameras {args.cameras})")
    dome = dome_of(args)
    planner = load_planner(args.policy)
    planner.check(dome, args.cameras)
    feature_shape = tuple(planner.meta["feature_shape"])
    agents = {}
    for i in ids:
        agent = CameraAgent(planner.weights(i), i, dome, planner.kappa, planner.communicate)
        agents[i] = agent
    encoders = {tuple(ids): Encoder([agents[i].weights for i in ids])}  # by the agents a tick's features are for
    warm_up(encoders[tuple(ids)], [agents[i] for i in ids], feature_shape)

    backend = make_backend(args.backbone, threads=args.backend_threads, tta=args.tta, **backend_options(args)) \
        if args.backbone else None
    # each tick: a `ready` per agent served (and with the backbone on board, a pose2d and a feature)
    burst = len(ids) * (3 if backend else 1)
    bus = Bus("agent", ",".join(map(str, ids)), args, tx_queue=min(burst + 1, 16) if burst > 1 else None)
    stop = stop_event()
    services = {bus.keys.feature(i): AgentService(bus, agents[i], feature_shape, dome) for i in ids}
    by_id = {service.id: service for service in services.values()}
    for service in services.values():
        service.next = by_id.get(service.id + 1)
        if service.next is None and service.id + 1 < args.cameras:
            service.tell_next = lambda tick, plans, i=service.id: bus.put(bus.keys.planned(i), "planned",
                                                                          tick=tick, earlier=plans)
        if service.id > 0 and service.id - 1 not in by_id:
            bus.subscribe(bus.keys.planned(service.id - 1), "planned", service.on_planned)


    def on_features(items):
        """A tick's features [(key, fields)], encoded together, then each agent's own work."""
        fit = [(services[key], m) for key, m in items if services[key].fits(key, m)]
        if not fit:
            return
        these = tuple(service.id for service, _ in fit)
        if these not in encoders:
            encoders[these] = Encoder([agents[i].weights for i in these])
        start = time.perf_counter()
        z = encoders[these](np.stack([m["feature"] for _, m in fit]))
        encoded_s = time.perf_counter() - start
        for (service, m), z_i in zip(fit, z):
            service.on_feature(m, z_i, encoded_s)

    def on_feature_bytes(batch):
        decoded = [(key, bus.decode(key, "feature", payload)) for key, payload, _ in batch]
        on_features([(key, m) for key, m in decoded if m is not None])

    if backend:
        BackboneWorker(bus, backend, ids, on_features=lambda items: on_features(
            [(bus.keys.feature(cam), m) for cam, m in items]))
    else:  # on a thread of our own, so that encoding never holds up the session's callbacks
        bus.subscribe_raw(list(services), on_feature_bytes, batch_wait_s=BATCH_WAIT_S)
    for service in services.values():
        bus.queryable(bus.keys.plan(service.id), service.on_plan)
        bus.announce(ident=service.id)
    bus.log.info("policy %s (%s) ready on cameras %s", args.policy, planner.name, ids)
    stop.wait()
    bus.close()  # ends the feature thread's recv() too


def warm_up(encoder, agents, feature_shape):
    """First passes are slow (allocation, kernel choice): pay for them before joining."""
    zeros = np.zeros(feature_shape, np.float16)
    for _ in range(3):
        for agent, z in zip(agents, encoder(np.stack([zeros] * len(agents)))):
            agent.ingest(-1, zeros, 0, 0, first=True, z=z)
            agent.plan(agent.heard([]))


if __name__ == "__main__":
    run_service(main)
