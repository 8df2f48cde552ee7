"""Imitation of the Greedy oracle (DAgger), a warm start for REINFORCE.

REINFORCE on mafia settles on one static rig (ARCHITECTURE.md): its returns say little about when
to move. Greedy reads the truth and says, for every state, where each camera should be next. Here
the agents learn that by DAgger: play episodes where each step follows Greedy with probability beta
(halved every round) and the agents' own mode otherwise, label every visited state with Greedy's
views for the next frame (matched to the cameras by the Hungarian algorithm, as Greedy moves them),
add them to the data set, and fit the agents to all of it by maximum likelihood of the von Mises
heads. Consensus is teacher-forced: agent i hears Greedy's views of agents 0..i-1.
"""

import copy
import sys
import time

import numpy as np
import torch

from ..baselines import greedy_views, match_identities
from ..policy.consensus import heard_c1
from ..policy.networks import action_distributions

IMITATION_KAPPA = (10.0, 10.0)  # concentrations of the likelihood the teacher's offsets are fitted by


def teacher_targets(env, rng):
    """Greedy's viewpoints (B, N) for the frame after the current one, matched to the cameras."""
    t = env.t + 1
    out = np.empty_like(env.viewpoints)
    for b, cache in enumerate(env.caches):  # one Greedy search per scene: it is batched inside
        memory = None if env.recon.memory is None else env.recon.memory[b]
        chosen = greedy_views(env.cams, cache.xy[t][None], cache.w[t][None], cache.truth[t], cache.valid[t],
                              memory, env.n, env.fusion.outlier_px, rng)
        out[b] = match_identities(env.dome, env.viewpoints[b], chosen)
    return out


def imitation_loss(agents, dome, local_bin, batch, kappa, communicate):
    """Mean negative log-likelihood of the teacher's offsets under the agents' von Mises heads."""
    feature, c1, c2, n1, n2, current, target = batch
    z = agents.encode(torch.from_numpy(feature.astype(np.float32)))
    t_az, t_el = dome.to_local(dome.azimuth[target], dome.elevation[target], current)
    loss = torch.zeros(())
    for i in range(agents.n_agents):
        c1_i = heard_c1(c1[:, i], current[:, i], target[:, :i], local_bin, communicate)
        loc_az, loc_el, _ = agents.net(i).plan(z[i], torch.from_numpy(c1_i), torch.from_numpy(c2[:, i]),
                                               torch.from_numpy(n1[:, i]), torch.from_numpy(n2[:, i]))
        d_az, d_el = action_distributions(loc_az, loc_el, *kappa)
        loss = loss - (d_az.log_prob(torch.from_numpy(t_az[:, i]).float())
                       + d_el.log_prob(torch.from_numpy(t_el[:, i]).float())).mean()
    return loss / agents.n_agents


def collect(agents, env, beta, kappa, communicate, rng):
    """One episode in every training scene; returns the visited states with the teacher's labels."""
    obs = env.reset()
    rows, done = [], False
    while not done:
        target = teacher_targets(env, rng)
        with torch.no_grad():
            own, _, _ = agents.act(obs, env.viewpoints, env.dome, env.local_bin, kappa, sample=False,
                                   communicate=communicate)
        rows.append((obs.feature.astype(np.float16), obs.c1, obs.c2, obs.n1, obs.n2, env.viewpoints.copy(), target))
        follow = rng.random(env.B) < beta
        obs, _, done, _ = env.step(np.where(follow[:, None], target, own))
    return [np.concatenate(col) for col in zip(*rows)]


def imitate(agents, env, validate, rounds, communicate, save_best, seed=0, kappa=IMITATION_KAPPA, epochs=4,
            batch_size=64, learning_rate=1e-3):
    """DAgger for `rounds` rounds. validate(agents) -> (MPJPE, CamDist); save_best(best, seconds) is
    called when validation improves. Leaves the agents as they were at their best; returns that."""
    rng = np.random.default_rng(seed)
    optimizer = torch.optim.Adam(agents.parameters(), lr=learning_rate)
    data, best, best_state = None, np.inf, copy.deepcopy(agents.state_dict())
    t0 = time.perf_counter()
    for r in range(rounds):
        new = collect(agents, env, 0.5 ** r, kappa, communicate, rng)
        data = new if data is None else [np.concatenate([a, b]) for a, b in zip(data, new)]
        n, losses = len(data[0]), []
        for _ in range(epochs):
            for idx in np.array_split(rng.permutation(n), max(1, n // batch_size)):
                loss = imitation_loss(agents, env.dome, env.local_bin, [a[idx] for a in data], kappa, communicate)
                optimizer.zero_grad()
                loss.backward()
                torch.nn.utils.clip_grad_norm_(agents.parameters(), 1.0)
                optimizer.step()
                losses.append(float(loss.detach()))
        val_mpjpe, val_dist = validate(agents)
        if val_mpjpe < best:
            best, best_state = val_mpjpe, copy.deepcopy(agents.state_dict())
            save_best(best, time.perf_counter() - t0)
        print(f"imitation round {r}: {n} states, loss {np.mean(losses):.3f}, validation {val_mpjpe:.2f} mm "
              f"and {val_dist:.0f} cm a tick, {time.perf_counter() - t0:.0f} s", file=sys.stderr)
    agents.load_state_dict(best_state)
    return best, time.perf_counter() - t0
