"""REINFORCE for MAO-Pose camera agents, in the style of CleanRL: one file, the loop written out.

Collect a batch of episodes on the batched environment (agents act through Consensus, sampling
their von Mises actions), compute discounted returns (gamma 0.9) normalised per step, take an Adam
step on -log pi * return, anneal the concentrations, log, validate on held-out seeds, keep the best.
"""

import csv
import math
import sys
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from .. import dome as dome_mod
from ..errors import InputError
from ..evaluate import EvalSettings, make_world
from ..policy import checkpoint
from ..policy.agents import Agents
from ..policy.camera_agent import fused_state
from ..world import features
from ..world.detector import DetectorConfig
from ..world.drones import DroneConfig, virtual_dome
from .env import BatchedEnv, FlyingEnv
from .imitate import imitate

VARIANTS = {  # reward kind, Consensus on, movement penalty
    "maopose": ("visibility", True, False),
    "nocomm": ("visibility", False, False),
    "cons": ("visibility", True, True),
    "supervised": ("supervised", True, False),
    "cons-supervised": ("supervised", True, True),
}


def normalised_returns(rewards, gamma, rollouts_per_scene=1):
    """(T, B, N) rewards -> discounted returns normalised per step over envs and agents. With K > 1
    rollouts per scene (env b plays scene b // K), each return first loses its scene's mean at that
    step: what the scene gives whatever the agents do is no signal about their actions."""
    returns = np.zeros_like(rewards, dtype=np.float32)
    running = np.zeros(rewards.shape[1:], np.float32)
    for t in reversed(range(len(rewards))):
        running = rewards[t] + gamma * running
        returns[t] = running
    if rollouts_per_scene > 1:
        T, B, N = returns.shape
        per_scene = returns.reshape(T, B // rollouts_per_scene, rollouts_per_scene, N)
        returns = (per_scene - per_scene.mean(2, keepdims=True)).reshape(T, B, N)
    return (returns - returns.mean((1, 2), keepdims=True)) / (returns.std((1, 2), keepdims=True) + 1e-6)


def kappa_at(args, iteration):
    return (min(args.kappa_az + args.kappa_az_rate * iteration, args.kappa_max),
            min(args.kappa_el + args.kappa_el_rate * iteration, args.kappa_max))


def training_dome(args):
    """The viewpoints the agents train on: the studio's dome, or the drones' virtual dome."""
    if args.world == "drones":
        return virtual_dome(DroneConfig.from_overrides(args.drones))
    if args.world != "dome":
        raise InputError(f"--world {args.world!r}: expected dome or drones")
    return dome_mod.from_spec(args.dome)


def make_env(args, seeds, dome, episode_steps, reward="visibility", movement=False, rollouts_per_scene=1,
             credit="team"):
    scenes = args.scene.split(",")
    people = args.people or None
    if len(set(scenes)) > 1 and people is None:
        raise InputError(f"--scene {args.scene}: a list of scenes needs --people N (one count for all)")
    detector = DetectorConfig.from_overrides(args.detector)
    # the drones' virtual dome is centred on the target's true position a tick before, so that what
    # every viewpoint sees can be computed beforehand (an evaluation centres it on the estimate)
    worlds = [make_world(EvalSettings(scene=scenes[k % len(scenes)], frames=args.frames, fps=args.fps,
                                      people=people, detector=detector, world=args.world, cameras=(args.cameras,),
                                      drones=DroneConfig.from_overrides(args.drones)),
                         seed=s, dome=dome, shift_cm=args.shift_cm, centre_from="truth")
              for k, s in enumerate(seeds)]
    kind = FlyingEnv if args.world == "drones" else BatchedEnv
    return kind(worlds, args.cameras, seed=[args.seed, seeds[0]], reward=reward, movement=movement,
                episode_steps=episode_steps, rollouts_per_scene=rollouts_per_scene, credit=credit,
                fused=fused_state(vars(args)))


def policy_meta(args, dome, variant, shared, prophet, command):
    """What a checkpoint records about its agents and their training."""
    return {"variant": variant, "cameras": args.cameras,
            "feature_shape": list(features.feature_shape(tuple(dome.resolution[0])).as_tuple()),
            "grid_hw": [dome.grid_h, dome.grid_w], "elevation_span_rad": float(np.ptp(dome.elevation_range)),
            "dome": {"spec": args.dome if args.world == "dome" else "drones", "viewpoints": dome.size},
            "world": args.world, "shared": shared, "hidden": args.hidden,
            "encoder_activation": args.encoder_activation, "prophet": prophet, "fps": args.fps, "state": args.state,
            "detector": DetectorConfig.from_overrides(args.detector).as_dict(),  # the one make_env's worlds see
            "training": {"args": asdict(args), "command": command, "commit": checkpoint.git_commit()}}


@torch.no_grad()
def validate(agents, env, args, kappa, communicate):
    """Mean MPJPE and CamDist of the mode actions over whole validation scenes."""
    obs = env.reset(viewpoints=env.validation_start(), start=0)
    mpjpe, dist, done = [], [], False
    while not done:
        targets, _, _ = agents.act(obs, env.viewpoints, env.dome, env.local_bin, kappa, sample=False,
                                   communicate=communicate)
        obs, _, done, info = env.step(targets)
        mpjpe.append(info["mpjpe_mm"].mean())
        dist.append(info["distance_cm"].mean())
    return float(np.mean(mpjpe)), float(np.mean(dist))


def train(args, command=None):
    if args.variant not in VARIANTS:
        raise InputError(f"--variant {args.variant!r}: expected one of {', '.join(VARIANTS)}, actor")
    torch.manual_seed(args.seed)
    torch.set_num_threads(1)  # small networks: one thread is fastest, and leaves cores to others
    reward, communicate, movement = VARIANTS[args.variant]
    fused = fused_state(vars(args))  # a state this version has, or one line
    dome = training_dome(args)
    dome.check_cameras(args.cameras)
    out = Path(args.out)
    log_path = Path(args.log) if args.log else out.with_suffix(".csv")
    last_path = out.with_suffix(out.suffix + ".last")
    if args.resume and not last_path.exists():
        raise InputError(f"--resume: {last_path} not found, so there is nothing to continue; leave --resume out "
                         "to start afresh")

    initial = None
    if args.init:  # its concentrations too, so that fine-tuning starts from its behaviour
        shape = features.feature_shape(tuple(dome.resolution[0])).as_tuple()
        # One shared network plans for any number of cameras, so it may start from another count's.
        initial, doc = checkpoint.load(args.init, shape, None if args.shared else args.cameras)
        args.kappa_az, args.kappa_el = doc["meta"]["kappa"]
    meta = policy_meta(args, dome, args.variant, args.shared, args.prophet, command)
    agents = Agents(args.cameras, meta["feature_shape"], meta["grid_hw"], meta["elevation_span_rad"],
                    shared=args.shared, hidden=args.hidden, prophet=args.prophet,
                    activation=args.encoder_activation, fused=fused)
    if initial is not None:
        try:
            agents.load_state_dict(with_c3_rows(initial.state_dict(), agents.state_dict()))
        except RuntimeError:
            m = doc["meta"]
            raise InputError(f"--init {args.init}: its networks (shared={m['shared']}, hidden={m['hidden']}, "
                             f"prophet={m.get('prophet', False)}) differ from this run's; give the same --shared, "
                             f"--hidden and --prophet") from None
    t_build = time.perf_counter()
    if args.rollouts_per_scene < 1:
        raise InputError(f"--rollouts-per-scene {args.rollouts_per_scene}: expected at least 1")
    if args.imitate_rounds < 0:
        raise InputError(f"--imitate-rounds {args.imitate_rounds}: expected 0 or more")
    if args.imitate_rounds and fused:
        raise InputError("--imitate-rounds with --state fused: the imitation's batches hold the paper's state "
                         "only; start from a checkpoint with --init instead")
    if args.imitate_rounds and args.world == "drones":
        raise InputError("--imitate-rounds with --world drones: the Greedy oracle it imitates reads every "
                         "viewpoint's view, which the drones' flying environment does not compute")
    env = make_env(args, list(range(1000, 1000 + args.train_scenes)), dome, args.episode_steps, reward, movement,
                   args.rollouts_per_scene, args.credit)
    val_env = make_env(args, list(range(2000, 2000 + args.val_scenes)), dome, None, reward, movement)
    print(f"scenes built in {time.perf_counter() - t_build:.0f} s", file=sys.stderr)

    optimizer = torch.optim.Adam(agents.parameters(), lr=args.learning_rate)
    start, best, elapsed_before = 0, math.inf, 0.0
    if args.resume:
        loaded, doc = checkpoint.load(last_path)
        agents.load_state_dict(loaded.state_dict())
        optimizer.load_state_dict(doc["optimizer"])
        start = doc["iteration"]
        best = doc["meta"].get("best_val_mpjpe_mm", math.inf)
        elapsed_before = doc["meta"].get("train_seconds", 0.0)
        # The card shows every run that made it with its commit: both fields keep one entry a run.
        earlier = doc["meta"]["training"]
        for field in ("command", "commit"):
            runs = (earlier.get(field), meta["training"][field])
            meta["training"][field] = None if runs == (None, None) else "; ".join(map(str, runs))
        print(f"resumed from {last_path} at update {start}", file=sys.stderr)
    elif args.imitate_rounds:
        meta["kappa"] = list(kappa_at(args, 0))
        best, elapsed_before = imitate(
            agents, env, lambda a: validate(a, val_env, args, kappa_at(args, 0), communicate), args.imitate_rounds,
            communicate, lambda b, seconds: save(out, agents, meta, None, 0, seconds, b), seed=args.seed)
    log_path.parent.mkdir(parents=True, exist_ok=True)
    log_file = open(log_path, "a" if start else "w", newline="")
    log = csv.writer(log_file)
    if not start:
        log.writerow(["update", "env_steps", "loss", "mean_reward"] + [f"reward_agent{i}" for i in range(args.cameras)]
                     + ["q", "mpjpe_mm", "camdist_cm", "kappa_az", "kappa_el", "steps_per_second",
                        "val_mpjpe_mm", "val_camdist_cm"])

    t0 = time.perf_counter()
    env_steps = 0
    bar = tqdm(range(start, args.iterations), initial=start, total=args.iterations, desc=args.variant, file=sys.stderr)
    for update in bar:
        kappa = kappa_at(args, update)
        meta["kappa"] = list(kappa)
        # 1. Collect one episode in every training scene.
        obs = env.reset()
        logps, rewards, infos, all_states = [], [], [], []
        done = False
        t_collect = time.perf_counter()
        while not done:
            targets, logp, states = agents.act(obs, env.viewpoints, dome, env.local_bin, kappa, sample=True,
                                          communicate=communicate)
            obs, reward, done, info = env.step(targets)
            logps.append(logp)
            all_states.append(states)
            rewards.append(reward)
            infos.append(info)
        steps = len(rewards)
        env_steps += steps * env.B
        sps = steps * env.B / (time.perf_counter() - t_collect)

        # 2. Discounted returns, compared within each scene's rollouts, normalised per step.
        returns = normalised_returns(np.stack(rewards), args.gamma, env.K)

        # 3. Policy gradient step (with Prophet: its value is the baseline, and it learns the next
        #    reward and the next state).
        advantage = torch.from_numpy(returns)
        prophet_loss = torch.zeros(())
        if args.prophet:
            S = torch.stack(all_states)                                                   # (T, B, N, S)
            heads = [agents.net(i).prophet for i in range(args.cameras)]
            value = torch.stack([heads[i].value(S[:, :, i])[..., 0] for i in range(args.cameras)], -1)
            outcome = torch.stack([heads[i].outcome(S[:, :, i])[..., 0] for i in range(args.cameras)], -1)
            nxt = torch.stack([heads[i].next_state(S[:-1, :, i]) for i in range(args.cameras)], 2)
            prophet_loss = (((value - advantage) ** 2).mean() + ((outcome - torch.from_numpy(np.stack(rewards))) ** 2).mean()
                            + ((nxt - S[1:].detach()) ** 2).mean())
            advantage = advantage - value.detach()
        loss = -(torch.stack(logps) * advantage).mean() + 0.5 * prophet_loss
        if not torch.isfinite(loss):  # stop before the step: the saved checkpoints stay good
            raise InputError(f"training produced a non-finite loss at update {update}; "
                             f"the last good checkpoints are {out} and {last_path}")
        optimizer.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(agents.parameters(), 1.0)
        optimizer.step()

        # 4. Log every loss and the steps per second; validate and keep the best.
        r = np.stack(rewards)
        val = ("", "")
        if (update + 1) % args.validate_every == 0 or update + 1 == args.iterations:
            val = validate(agents, val_env, args, kappa, communicate)
            if val[0] < best:
                best = val[0]
                save(out, agents, meta, None, update + 1, elapsed_before + time.perf_counter() - t0, best)
            save(last_path, agents, meta, optimizer, update + 1, elapsed_before + time.perf_counter() - t0, best)
        log.writerow([update, env_steps, float(loss.detach()), float(r.mean())] + [float(x) for x in r.mean((0, 1))]
                     + [float(np.mean([i["q"].mean() for i in infos])), float(np.mean([i["mpjpe_mm"].mean() for i in infos])),
                        float(np.mean([i["distance_cm"].mean() for i in infos])), kappa[0], kappa[1], sps, *val])
        log_file.flush()
        bar.set_postfix(reward=f"{r.mean():.3f}", mpjpe=f"{np.mean([i['mpjpe_mm'].mean() for i in infos]):.1f}",
                        best_val=f"{best:.1f}", sps=f"{sps:.0f}")
        if args.max_minutes and (time.perf_counter() - t0) / 60 > args.max_minutes:
            save(last_path, agents, meta, optimizer, update + 1, elapsed_before + time.perf_counter() - t0, best)
            print(f"stopping after {args.max_minutes} minutes at update {update + 1}", file=sys.stderr)
            break
    log_file.close()
    return best


def with_c3_rows(initial, fresh):
    """A paper's-state state dict made to fit fused agents (`fresh`'s shapes): the first layer's
    weights for C3 start at zero, so that training starts from the paper's policy. Unchanged where
    the shapes already fit (or differ otherwise: load_state_dict then says how)."""
    out = dict(initial)
    for name, w in initial.items():
        target = fresh.get(name)
        if (name.endswith("head.0.weight") and target is not None and w.shape[0] == target.shape[0]
                and w.shape[1] < target.shape[1]):
            out[name] = torch.cat([w, torch.zeros(w.shape[0], target.shape[1] - w.shape[1])], 1)
    return out


def save(path, agents, meta, optimizer, iteration, seconds, best):
    meta = dict(meta, train_seconds=seconds, best_val_mpjpe_mm=best, iterations=iteration)
    checkpoint.save(path, agents, meta, optimizer, iteration)
