"""Benchmarks (`maopose bench ...`): fusion against OpenCV, the training environment, the policy and
Consensus in process, the bare zenoh round trips under a Consensus round, and the whole distributed
pipeline on loopback zenoh. Each benchmark imports what it runs inside its function: PyTorch,
MuJoCo or the stack are loaded only by the benchmarks that use them."""

import os
import platform
import time
import warnings

import cv2
import numpy as np

from . import dome as dome_mod
from .errors import InputError
from .evaluate import EvalSettings, make_world
from .bench_pixels import bench_backbone, bench_render
from .faults import bench_faults
from .soak import bench_soak
from .fusion.reconstruct import FusionConfig, Reconstructor
from .fusion.triangulation import Cameras
from .timing import percentiles_ms


def opencv_pairwise_median(cams, points):
    """The paper's pairwise-then-median with OpenCV: undistort each view, cv2.triangulatePoints for
    every pair of views, the median over pairs that both see a joint."""
    V, N = points.shape[:2]
    ok = np.isfinite(points[..., :2]).all(-1) & (np.nan_to_num(points[..., 2]) > 0)
    norm = [cv2.undistortPoints(np.nan_to_num(points[v, :, :2])[:, None], cams.K[v], cams.dist[v])[:, 0]
            for v in range(V)]
    Rt = [np.hstack([cams.R[v], cams.t[v][:, None]]) for v in range(V)]
    estimates = []
    for a in range(V):
        for b in range(a + 1, V):
            X = cv2.triangulatePoints(Rt[a], Rt[b], norm[a].T, norm[b].T)
            X = (X[:3] / X[3]).T
            X[~(ok[a] & ok[b])] = np.nan
            estimates.append(X)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # joints no pair sees
        return np.nanmedian(np.stack(estimates), axis=0)


def bench_fusion(args):
    dome = dome_mod.from_spec("hd")
    cases = []
    for views, people in ((5, 7), (8, 10)):
        settings = EvalSettings(scene="mafia", frames=60, people=people)
        world = make_world(settings, seed=0, dome=dome)
        rng = np.random.default_rng(0)
        ticks = []
        for t in range(world.frames):  # a new random set of views every tick, as Random would
            vps = rng.choice(dome.size, views, replace=False)
            ticks.append((Cameras.from_dome(dome, vps), world.observe(t, vps).detections))
        recon = Reconstructor(FusionConfig(), rate_hz=10.0)
        geometric = Reconstructor(FusionConfig(known_ids=False), rate_hz=10.0)
        ours, ours_geo, ref = [], [], []
        for k in range(args.repeats):
            cams, dets = ticks[k % len(ticks)]
            t0 = time.perf_counter()
            recon.update(cams, dets)
            t1 = time.perf_counter()
            opencv_pairwise_median(cams, dets.reshape(views, -1, 3))
            t2 = time.perf_counter()
            geometric.update(cams, [d[np.isfinite(d[..., 0]).any(-1)] for d in dets])
            t3 = time.perf_counter()
            ours.append(t1 - t0), ref.append(t2 - t1), ours_geo.append(t3 - t2)
        o, r = percentiles_ms(ours), percentiles_ms(ref)
        cases.append({"views": views, "people": people, "ours_ms": o, "opencv_ms": r,
                      "ratio_p50": o["p50"] / r["p50"], "ours_geometric_association_ms": percentiles_ms(ours_geo)})
    return {"cases": cases, "repeats": args.repeats,
            "note": "ours: known-id grouping + robust DLT + One Euro + gap filling; opencv: undistortPoints + "
                    "triangulatePoints per pair + median; geometric: ids unknown, epipolar association + tracking"}


def bench_env(args):
    from .train.env import BatchedEnv

    dome = dome_mod.from_spec("hd")
    n_envs, agents = 32, 5
    t0 = time.perf_counter()
    worlds = [make_world(EvalSettings(scene="mafia", frames=100), seed=s, dome=dome) for s in range(n_envs)]
    env = BatchedEnv(worlds, agents, seed=0)
    build_s = time.perf_counter() - t0

    def batch_steps_per_second(env):
        rng = np.random.default_rng(0)
        env.reset()
        steps, t0 = 0, time.perf_counter()
        while time.perf_counter() - t0 < (args.seconds or 5.0):
            vps = np.argsort(rng.random((n_envs, dome.size)), axis=1)[:, :agents]
            _, _, done, _ = env.step(vps)
            steps += 1
            if done:
                env.reset()
        return steps / (time.perf_counter() - t0)

    paper = batch_steps_per_second(env)
    env.fused = True  # the same scenes, observations with C3 (maopose train --state fused)
    fused = batch_steps_per_second(env)
    return {"steps_per_second": paper * n_envs, "fused_steps_per_second": fused * n_envs, "agents": agents,
            "people": worlds[0].people.count, "batch": n_envs, "batch_steps_per_second": paper,
            "scene_build_seconds": build_s,
            "note": "a step moves all agents of one scene; scene_build_seconds is the one-off cost of "
                    "computing what every viewpoint sees in every frame of the 32 scenes; fused: the "
                    "observations also carry C3 (--state fused)"}


def bench_reward(args):
    """How well each self-supervised Q ranks view sets as their MPJPE does: on frames of the training
    seeds of three scenes, 64 random 5-view sets and Greedy's, each set's single-frame MPJPE (no
    memory; 500 mm where nothing is triangulated) against its Q, as the Spearman correlation within
    a frame (a planner compares sets of one frame); and how often Q puts Greedy's set above the
    median random one."""
    from scipy.stats import spearmanr

    from .baselines import greedy_views, set_errors
    from .fusion.triangulation import _weights, normal_matrices, undistort
    from .metrics import visibility_per_person, visibility_reward

    dome = dome_mod.from_spec("hd")
    cams = Cameras.from_dome(dome, np.arange(dome.size))
    fusion = FusionConfig()
    rng = np.random.default_rng(0)
    rho = {"q_min": [], "q_mean": []}
    greedy_above = {"q_min": [], "q_mean": []}
    for scene in ("mafia", "ultimatum", "haggling"):
        for seed in (1000, 1001):
            world = make_world(EvalSettings(scene=scene, frames=args.frames or 60), seed, dome)
            for t in range(0, world.frames, 10):
                detections = world.observe(t).detections
                truth, valid = world.truth(t)
                points = detections.reshape(dome.size, -1, 3)
                w, _ = _weights(points, fusion.min_confidence)
                xy = undistort(points[..., :2], cams.K, cams.dist)
                sets = np.argsort(rng.random((64, dome.size)), 1)[:, :5]
                best = greedy_views(cams, xy[None], w[None], truth, valid, None, 5, fusion.outlier_px, rng)
                sets = np.vstack([sets, best])
                error = set_errors(cams, xy[None], w[None], [normal_matrices(cams.P, xy, w)], truth, valid,
                                   np.full(truth.shape, np.nan), sets, fusion.outlier_px)
                fraction, detected = visibility_per_person(detections[sets])
                q = {"q_min": visibility_reward(detections[sets]),
                     "q_mean": np.where(detected, fraction, 0).sum(-1) / np.maximum(detected.sum(-1), 1)}
                for k, v in q.items():
                    rho[k].append(spearmanr(v, -error).statistic)
                    greedy_above[k].append(v[-1] > np.median(v[:-1]))
    return {"spearman_with_minus_mpjpe": {k: float(np.nanmean(v)) for k, v in rho.items()},
            "greedy_above_median_random": {k: float(np.mean(v)) for k, v in greedy_above.items()},
            "frames": len(rho["q_min"]), "sets_per_frame": 65,
            "note": "q_min: the shared reward Q (min over people of the share of joints seen in >= 2 views); "
                    "q_mean: the same share, the mean over detected people; within-frame Spearman against "
                    "-MPJPE, averaged over frames; the supervised reward is -MPJPE itself (1 by construction)"}


def bench_consensus(args):
    """One agent's forward pass (encode + plan, one scene) and one whole in-process Consensus round."""
    import torch

    from .policy import checkpoint
    from .policy.agents import Agents
    from .policy.camera_agent import CameraAgent
    from .policy.planner import camera_round
    from .policy.observation import observe
    from .world import features

    torch.set_num_threads(1)
    dome = dome_mod.from_spec("hd")
    agents_n = 5
    shipped = dome_mod.DATA_DIR.parent / "models" / "maopose-5cam.pt"
    if shipped.exists():
        agents, _ = checkpoint.load(shipped)
    else:  # the timing does not depend on the weights
        agents = Agents(agents_n, features.feature_shape().as_tuple(), (dome.grid_h, dome.grid_w),
                        float(np.ptp(dome.elevation_range)))
    world = make_world(EvalSettings(scene="mafia", frames=20), seed=0, dome=dome)
    vps = np.arange(agents_n) * 6
    obs = world.observe(0, vps)
    o = observe(dome, vps[None], obs.detections[None], features.render(obs.detections, obs.depth_cm)[None], False)
    local_bins = dome.local_bins()[0]
    kappa = (10.0, 10.0)
    feature = torch.from_numpy(o.feature[:, 0])
    c1, c2, n1, n2 = (torch.from_numpy(a[:, 0]) for a in (o.c1, o.c2, o.n1, o.n2))
    # the services' and `maopose eval`'s path: one CameraAgent per camera, numpy, float16 features
    camera_agents = [CameraAgent(agents.weights(i), i, dome, kappa) for i in range(agents_n)]
    wire = o.feature[0].astype(features.WIRE_DTYPE)
    n_people = features.people_detected(obs.detections)

    forward, rounds, agent_forward, agent_rounds = [], [], [], []
    with torch.no_grad():
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            agents.net(0).plan(agents.net(0).encode(feature), c1, c2, n1, n2)
            t1 = time.perf_counter()
            agents.act(o, vps[None], dome, lambda a, b: local_bins[a, b], kappa, sample=False)
            t2 = time.perf_counter()
            camera_agents[0].ingest(1, wire[0], n_people[0], vps[0], first=False)
            camera_agents[0].plan(camera_agents[0].heard([]))
            t3 = time.perf_counter()
            camera_round(camera_agents, 1, wire, n_people, vps, communicate=True)
            t4 = time.perf_counter()
            forward.append(t1 - t0), rounds.append(t2 - t1)
            agent_forward.append(t3 - t2), agent_rounds.append(t4 - t3)
    return {"policy_forward_ms": percentiles_ms(forward), "round_ms": percentiles_ms(rounds), "agents": agents_n,
            "camera_agent": {"forward_ms": percentiles_ms(agent_forward), "round_ms": percentiles_ms(agent_rounds)},
            "weights": str(shipped) if shipped.exists() else "untrained",
            "note": "in process, one torch thread; the round includes every agent's forward, von Mises "
                    "mode, snapping and the Consensus updates of C1. camera_agent: the same with the "
                    "numpy CameraAgent the agent services and `maopose eval` run"}


def bench_pipeline(args):
    """The whole stack (`maopose up`) for --seconds at --rate: the run's summary plus consensus_ms."""
    from .stack import rt_priority, run

    options = args.stack_options
    options.seconds = args.seconds or 30.0
    summary, _ = run(options)
    for bulky in ("paths", "mpjpe_mm_per_tick", "metrics", "logs"):
        summary.pop(bulky)
    summary.update(cameras=options.cameras, people=options.people, requested_rate_hz=options.rate,
                   seconds=options.seconds, cpus=os.cpu_count(), low_latency=options.low_latency,
                   rt_priority=rt_priority(options), round_start=options.round_start,
                   cameras_per_backbone=options.cameras_per_backbone, agents_per_process=options.agents_per_process,
                   onboard_backbone=options.onboard_backbone)
    return summary


def _echo_agent(key, ready, stop):
    """A process that answers plan-sized queries on `key` at once: an agent with no work."""
    import zenoh

    from .plumbing.bus import zenoh_config

    session = zenoh.open(zenoh_config())
    reply = b"x" * 120  # a plan reply's size

    def on_query(query):
        query.reply(query.key_expr, reply, express=True)
        query.drop()

    queryable = session.declare_queryable(key, on_query)
    ready.set()
    stop.wait()
    queryable.undeclare()
    session.close()


def bench_bus(args):
    """The floor under a Consensus round on this machine: five processes that answer at once, asked
    in turn by zenoh queries as the coordinator asks its agents, once per tick at --rate (idle in
    between, as in the pipeline) and back to back."""
    import multiprocessing

    import zenoh

    from .plumbing.bus import zenoh_config
    from .plumbing.realtime import cpus_awake

    agents_n = 5
    ctx = multiprocessing.get_context("spawn")
    stop = ctx.Event()
    keys = [f"maopose-bench-{os.getpid()}/agent/{i}/plan" for i in range(agents_n)]
    readies = [ctx.Event() for _ in keys]
    procs = [ctx.Process(target=_echo_agent, args=(k, r, stop), daemon=True) for k, r in zip(keys, readies)]
    for proc in procs:
        proc.start()
    session = zenoh.open(zenoh_config())
    with cpus_awake(args.low_latency):
        try:
            if not all(r.wait(60) for r in readies):
                raise RuntimeError("an echo agent did not start within 60 s")
            time.sleep(2.0)  # let the peers find each other
            result = {"agents": agents_n, "rounds": args.repeats, "rate_hz": args.rate,
                      "low_latency": args.low_latency}
            for name, gap_s in (("at_rate", 1.0 / args.rate if args.rate > 0 else 0.0), ("back_to_back", 0.0)):
                result[name] = _ask_in_turn(session, keys, args.repeats, gap_s)
            return result
        finally:
            stop.set()
            session.close()
            for proc in procs:
                proc.join(5)


def _ask_in_turn(session, keys, rounds, gap_s):
    """`rounds` rounds of one query to each key in turn, `gap_s` apart: their times."""
    from .plumbing.bus import first_reply

    request = b"y" * 60  # a plan request's size
    gets, whole = [], []
    for _ in range(rounds):
        t0 = time.perf_counter()
        for key in keys:
            t1 = time.perf_counter()
            reply = first_reply(session, key, request, 1.0)
            if reply is None or reply.ok is None:
                raise RuntimeError(f"no reply from {key}")
            gets.append(time.perf_counter() - t1)
        whole.append(time.perf_counter() - t0)
        time.sleep(gap_s)
    return {"round_ms": percentiles_ms(whole), "get_ms": percentiles_ms(gets)}


def _steal_s():
    """Time the hypervisor ran something else on this machine's CPUs (/proc/stat), in seconds."""
    fields = open("/proc/stat").readline().split()
    return int(fields[8]) / os.sysconf("SC_CLK_TCK") if len(fields) > 8 else 0.0


def bench_host(args):
    """The floor this machine sets under any tick: a thread that asks to wake every millisecond
    (cyclictest's measurement) reports how late it woke, and /proc/stat how long the hypervisor
    kept the CPUs. With --low-latency it runs as the tick's services then do (PM QoS, SCHED_FIFO)."""
    from .plumbing.realtime import cpus_awake, realtime_thread
    from .stack import RT_PRIORITY

    seconds = args.seconds or 30.0
    period_s = 0.001
    late = []
    with cpus_awake(args.low_latency), realtime_thread(RT_PRIORITY if args.low_latency else 0):
        steal_before, end = _steal_s(), time.monotonic() + seconds
        while time.monotonic() < end:  # a loop of sleeps is the measurement itself
            asked = time.monotonic()
            time.sleep(period_s)
            late.append(time.monotonic() - asked - period_s)
        steal_s = _steal_s() - steal_before
    late_ms = np.asarray(late) * 1e3
    return {"seconds": seconds, "wakeups": len(late), "low_latency": args.low_latency, "cpus": os.cpu_count(),
            "late_ms": {"p50": float(np.percentile(late_ms, 50)), "p99": float(np.percentile(late_ms, 99)),
                        "p999": float(np.percentile(late_ms, 99.9)), "max": float(late_ms.max())},
            "stalls_over_5ms": int((late_ms > 5).sum()), "stalls_over_20ms": int((late_ms > 20).sum()),
            "steal_s": steal_s}


def bench_fuzz(args):
    """--n bad messages of every kind through the services' decoder (fuzz.py)."""
    from .fuzz import fuzz

    if args.n < 1:
        raise InputError(f"--n {args.n}: expected at least 1")
    return fuzz(args.n)


def machine():
    """The CPU a result was measured on: the same commit runs 1.5-3 times slower on one 2-core host
    than on another (docs/BENCHMARKS.md), so a figure without it cannot be compared."""
    try:
        with open("/proc/cpuinfo") as f:
            model = next((line.split(":", 1)[1].strip() for line in f if line.startswith("model name")), "")
    except OSError:
        model = ""
    return {"cpu": model or platform.processor() or platform.machine(), "cpus": os.cpu_count()}


def run(what, args):
    result = {"fusion": bench_fusion, "env": bench_env, "reward": bench_reward, "consensus": bench_consensus,
              "pipeline": bench_pipeline, "bus": bench_bus,
              "host": bench_host, "faults": bench_faults, "fuzz": bench_fuzz, "render": bench_render,
              "backbone": bench_backbone, "soak": bench_soak}[what](args)
    return dict(result, machine=machine())


def describe(what, result):
    if what == "fusion":
        return "\n".join(f"{c['views']} views x {c['people']} people: ours p50 {c['ours_ms']['p50']:.3f} ms "
                         f"p99 {c['ours_ms']['p99']:.3f} ms; OpenCV pairwise p50 {c['opencv_ms']['p50']:.3f} ms; "
                         f"ratio {c['ratio_p50']:.2f}" for c in result["cases"])
    if what == "consensus":
        return (f"policy forward p50 {result['policy_forward_ms']['p50']:.3f} ms, p99 "
                f"{result['policy_forward_ms']['p99']:.3f} ms; Consensus round of {result['agents']} agents p50 "
                f"{result['round_ms']['p50']:.3f} ms, p99 {result['round_ms']['p99']:.3f} ms")
    if what == "bus":
        return "\n".join(f"{name}: round of {result['agents']} queries p50 {result[name]['round_ms']['p50']:.2f} ms "
                         f"p99 {result[name]['round_ms']['p99']:.2f} ms; one query p50 "
                         f"{result[name]['get_ms']['p50']:.2f} ms" for name in ("at_rate", "back_to_back"))
    if what == "host":
        late = result["late_ms"]
        return (f"{result['wakeups']} wake-ups in {result['seconds']:.0f} s: late p50 {late['p50']:.3f} ms, p99 "
                f"{late['p99']:.2f}, p99.9 {late['p999']:.2f}, max {late['max']:.1f} ms; {result['stalls_over_5ms']} "
                f"stalls over 5 ms, {result['stalls_over_20ms']} over 20 ms; stolen by the hypervisor "
                f"{result['steal_s']:.2f} s")
    if what == "fuzz":
        return "\n".join(f"{kind}: {r['sent']} sent, {r['crashes']} crashes, {r['counted']} counted as bad, "
                         f"{r['accepted']} valid by chance" for kind, r in result.items() if kind != "machine")
    if what == "render":
        return (f"{result['views_per_s']:.0f} views/s on one core (render and JPEG, {result['size_px'][0]}x"
                f"{result['size_px'][1]}, {result['people']} people); agreement with sight "
                f"{100 * result['sight_agreement']:.1f}% of {result['joints_compared']} joints")
    if what == "backbone":
        return (f"{result['backend']}: visible joints {result['visible_joint_error_px']} px, hidden "
                f"{result['hidden_joint_error_px']} px, people found {result['people_found']}; 5 views p50 "
                f"{result['batch5_ms']['p50']:.1f} ms (published size {result['full_size_batch5_ms']['p50']:.1f} ms)")
    if what == "faults":
        return "\n".join(f"{name} killed: producing again after {r['recovery_s']} s (restarted after "
                         f"{r['restart_s']} s); ticks lost by the rest {r['ticks_lost']}, by itself "
                         f"{r['own_ticks_lost']}; deadline misses {r['misses']}"
                         for name, r in result.items() if isinstance(r, dict) and "recovery_s" in r)
    if what == "soak":
        return (f"{result['minutes']:g} minutes, {result['ticks']} ticks: RSS {100 * result['rss_growth']:+.1f} % and "
                f"{result['fd_growth']:+d} open files from minute {result['since_minute']} to the end; deadline misses "
                f"{result['misses']}; fallbacks {result['fallbacks']}")
    if what == "reward":
        rho = result["spearman_with_minus_mpjpe"]
        return f"Spearman with -MPJPE within a frame: Q {rho['q_min']:.2f}, Q as the mean over people {rho['q_mean']:.2f}"
    if what == "pipeline":
        lat = result["latency_ms"]["capture_to_commit"]
        return (f"{result['ticks']} ticks at {result['rate_hz']:.2f} Hz; capture->commit p50 {lat['p50']:.2f} ms "
                f"p99 {lat['p99']:.2f} ms; Consensus p50 {result['consensus_ms']['p50']:.2f} ms; deadline misses "
                f"{result['deadline_misses']}; fallbacks {result['fallbacks']}")
    return (f"{result['steps_per_second']:.0f} steps/s ({result['agents']} agents, {result['people']} people, "
            f"batch {result['batch']})")
