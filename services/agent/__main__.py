"""MAO-Pose agents, one per camera, in one process or several: a process encodes its cameras'
feature maps as soon as they arrive (a tick's together), each agent says it is ready, and answers
the coordinator's plan query (Consensus) with only the work that depends on the earlier agents'
plans. With --backbone the process runs its cameras' 2D backbone itself and encodes what it makes.
A query that comes before this tick's feature is answered when the feature is in (the asker's
timeout is its deadline). As soon as agent i has answered, agent i+1 plans for the plans so far
plus i's, while the answer travels: in the same process directly, across processes told by a
`planned` message from i. The coordinator's next query then finds the plan made (it is used only
if that query carries exactly those plans) (policy/answer.py)."""

import os

from maopose.backbones import backend_options, make_backend
from maopose.backbones.worker import BATCH_WAIT_S, BackboneWorker
from maopose.errors import InputError
from maopose.plumbing.bus import Bus, run_service, stop_event
from maopose.plumbing.node import dome_of, parser
from maopose.plumbing.settings import env, id_list
from maopose.policy.answer import AgentProcess
from maopose.policy.camera_agent import CameraAgent
from maopose.policy.planner import load_planner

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
    agents = {i: CameraAgent(planner.weights(i), i, dome, planner.kappa, planner.communicate) for i in ids}
    backend = make_backend(args.backbone, threads=args.backend_threads, tta=args.tta, **backend_options(args)) \
        if args.backbone else None
    # each tick: a `ready` per agent served (and with the backbone on board, a pose2d and a feature)
    burst = len(ids) * (3 if backend else 1)
    bus = Bus("agent", ",".join(map(str, ids)), args, tx_queue=min(burst + 1, 16) if burst > 1 else None)
    stop = stop_event()
    process = AgentProcess(bus, agents, tuple(planner.meta["feature_shape"]), dome, args.cameras)
    if backend:
        BackboneWorker(bus, backend, ids, on_features=lambda items: process.on_features(
            [(bus.keys.feature(cam), m) for cam, m in items]))
    else:  # on a thread of our own, so that encoding never holds up the session's callbacks
        bus.subscribe_raw(list(process.services), lambda batch: process.on_features(
            [(key, m) for key, m in ((key, bus.decode(key, "feature", payload)) for key, payload, _ in batch)
             if m is not None]), batch_wait_s=BATCH_WAIT_S)
    process.serve(bus)
    bus.log.info("policy %s (%s) ready on cameras %s", args.policy, planner.name, ids)
    stop.wait()
    bus.close()  # ends the feature thread's recv() too


if __name__ == "__main__":
    run_service(main)
