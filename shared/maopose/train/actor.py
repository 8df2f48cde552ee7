"""ACTOR (Pirinen et al., NeurIPS 2019) as a learned baseline: one agent picks the N views of a frame
one after another, in frozen time, looking through each view it takes before it picks the next.

The same policy network as MAO-Pose (a single one); C1 counts the views taken so far in this frame.
Each frame is an episode of N - 1 choices: -0.2 for taking a view twice, and Q (the visibility
reward of the N views) after the last. Trained with REINFORCE, returns normalised per step.
"""

import csv
import math
import sys
import time
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from ..errors import InputError
from ..metrics import visibility_reward
from ..policy.actor import choose_views
from ..policy.agents import Agents
from .reinforce import kappa_at, make_env, policy_meta, save, training_dome


def train(args, command=None):
    """Train ACTOR for `args.cameras` views on `args.scene` (train/args.py's Args; variant 'actor')."""
    if args.init:
        raise InputError(f"--init {args.init}: ACTOR trains from scratch; --init is for the camera-agent variants")
    if args.resume:
        raise InputError("--resume: ACTOR's training keeps no state to continue from (no <out>.last); train it "
                         "without --resume")
    if args.imitate_rounds:
        raise InputError(f"--imitate-rounds {args.imitate_rounds}: ACTOR trains from scratch; imitation of Greedy "
                         "is for the camera-agent variants")
    if args.credit != "team":
        raise InputError(f"--credit {args.credit}: ACTOR is one agent, rewarded with Q; --credit is for the "
                         "camera-agent variants")
    torch.manual_seed(args.seed)
    torch.set_num_threads(1)
    rng = np.random.default_rng(args.seed)
    dome = training_dome(args)
    dome.check_cameras(args.cameras)
    out = Path(args.out)
    log_path = Path(args.log) if args.log else out.with_suffix(".csv")
    log_path.parent.mkdir(parents=True, exist_ok=True)
    scenes = make_env(args, list(range(1000, 1000 + args.train_scenes)), dome, None).caches
    val = make_env(args, list(range(2000, 2000 + args.val_scenes)), dome, None).caches
    meta = policy_meta(args, dome, "actor", True, False, command)
    agents = Agents(1, meta["feature_shape"], meta["grid_hw"], meta["elevation_span_rad"], shared=True,
                    hidden=args.hidden, activation=args.encoder_activation)
    optimizer = torch.optim.Adam(agents.parameters(), lr=args.learning_rate)
    batch = 64  # frames per update

    def looker(caches, scene, frame):
        return lambda vps: (np.stack([caches[s].detections[t, v] for s, t, v in zip(scene, frame, vps)]),
                            np.stack([caches[s].feature[t, v] for s, t, v in zip(scene, frame, vps)]).astype(np.float32))

    def validate(kappa):
        q = []
        for s in range(len(val)):
            frames = np.arange(0, val[s].feature.shape[0], 5)
            scene = np.full(len(frames), s)
            start = np.random.default_rng(s).integers(0, dome.size, len(frames))
            _, _, r, _ = choose_views(agents, dome, looker(val, scene, frames), start, args.cameras, kappa, False)
            q.append(r.sum(1).mean())
        return float(np.mean(q))

    log_file = open(log_path, "w", newline="")
    log = csv.writer(log_file)
    log.writerow(["update", "loss", "mean_return", "q", "kappa_az", "kappa_el", "val_return"])
    best, t0 = -math.inf, time.perf_counter()
    for update in tqdm(range(args.iterations), desc="actor", file=sys.stderr):
        kappa = kappa_at(args, update)
        meta["kappa"] = list(kappa)
        scene = rng.integers(0, len(scenes), batch)
        frame = rng.integers(0, args.frames, batch)
        start = rng.integers(0, dome.size, batch)
        _, logp, rewards, seen = choose_views(agents, dome, looker(scenes, scene, frame), start,
                                              args.cameras, kappa, True)
        returns = np.zeros_like(rewards)
        running = np.zeros(batch, np.float32)
        for k in reversed(range(rewards.shape[1])):
            running = rewards[:, k] + args.gamma * running
            returns[:, k] = running
        returns = (returns - returns.mean(0)) / (returns.std(0) + 1e-6)
        loss = -(logp * torch.from_numpy(returns)).mean()
        optimizer.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(agents.parameters(), 1.0)
        optimizer.step()
        v = ""
        if (update + 1) % args.validate_every == 0 or update + 1 == args.iterations:
            v = validate(kappa)
            if v > best:
                best = v
                save(out, agents, meta, None, update + 1, time.perf_counter() - t0, -best)
        log.writerow([update, float(loss.detach()), float(rewards.sum(1).mean()),
                      float(visibility_reward(seen).mean()), *kappa, v])
        log_file.flush()
        if args.max_minutes and (time.perf_counter() - t0) / 60 > args.max_minutes:
            break
    log_file.close()
    return best
