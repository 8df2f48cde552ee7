"""PPO for one window's tracking policy π(a | s), in the CleanRL style (ppo_continuous_action.py):
a batch of characters, GAE, clipped surrogate, a value head; start states drawn uniformly in the
window's time, early termination on a fall. The mean starts at zero (a = 0 is plain PD tracking of
q̂), so a window begins from what the servos do alone and learns the corrections."""

from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from . import scene
from .tracking import Tracker


@dataclass
class PPOArgs:
    steps: int = 40_000          # control steps of experience per window
    envs: int = 8
    rollout: int = 64            # steps per character per update
    epochs: int = 4
    minibatches: int = 4
    lr: float = 3e-4
    gamma: float = 0.95
    gae_lambda: float = 0.95
    clip: float = 0.2
    vf_coef: float = 0.5
    max_grad_norm: float = 0.5
    init_log_std: float = -1.5
    seed: int = 0


def layer(n_in, n_out, std=np.sqrt(2)):
    lin = nn.Linear(n_in, n_out)
    nn.init.orthogonal_(lin.weight, std)
    nn.init.zeros_(lin.bias)
    return lin


class Agent(nn.Module):
    def __init__(self, n_obs, n_act, init_log_std=-1.5):
        super().__init__()
        self.critic = nn.Sequential(layer(n_obs, 128), nn.Tanh(), layer(128, 128), nn.Tanh(), layer(128, 1, 1.0))
        self.actor_mean = nn.Sequential(layer(n_obs, 128), nn.Tanh(), layer(128, 128), nn.Tanh(),
                                        layer(128, n_act, 0.01))
        self.actor_log_std = nn.Parameter(torch.full((n_act,), init_log_std))

    def value(self, x):
        return self.critic(x).squeeze(-1)

    def act(self, x, action=None):
        mean = self.actor_mean(x)
        dist = torch.distributions.Normal(mean, self.actor_log_std.exp().expand_as(mean))
        if action is None:
            action = dist.sample()
        return action, dist.log_prob(action).sum(-1), self.value(x)


@dataclass
class WindowResult:
    agent: Agent
    steps: int
    episodes: int
    falls: int


def train_window(character, reference, start, end, args=PPOArgs(), agent=None, progress=None, seat=None):
    """A policy for the window [start, end) of reference's control steps, from `agent` (the last
    window's, carried over) or a fresh one. With `seat` (the first estimate of the scene object),
    each episode sits on a seat drawn around it, so that the policy knows what to do on any of the
    seats scene fitting plays it on."""
    rng = np.random.default_rng(args.seed)
    torch.manual_seed(args.seed)
    torch.set_num_threads(1)      # small networks: threads cost more than they give, and the physics is serial
    env = Tracker(character, reference, start, end, args.envs, seat)
    n_obs, n_act = env.obs_size, character.nu
    agent = agent or Agent(n_obs, n_act, args.init_log_std)
    opt = torch.optim.Adam(agent.parameters(), lr=args.lr, eps=1e-5)
    last = max(start, end - 2)

    def restart(i):
        if seat is not None:
            env.use_seat(i, scene.training_seat(seat, rng))
        return env.reset(i, int(rng.integers(start, last + 1)))
    obs = np.stack([restart(i) for i in range(args.envs)])
    B = args.rollout * args.envs
    episodes, falls = 0, 0
    updates = max(1, args.steps // B)
    for _ in range(updates):
        buf_obs = np.zeros((args.rollout, args.envs, n_obs), np.float32)
        buf_act = np.zeros((args.rollout, args.envs, n_act), np.float32)
        buf_logp, buf_val, buf_rew, buf_done = (np.zeros((args.rollout, args.envs), np.float32) for _ in range(4))
        for k in range(args.rollout):
            with torch.no_grad():
                action, logp, value = agent.act(torch.from_numpy(obs))
            buf_obs[k], buf_act[k], buf_logp[k], buf_val[k] = obs, action.numpy(), logp.numpy(), value.numpy()
            for i in range(args.envs):
                o, r, done, fell, _ = env.step(i, buf_act[k, i])
                buf_rew[k, i], buf_done[k, i] = r, done
                if done:
                    episodes, falls = episodes + 1, falls + int(fell)
                    o = restart(i)
                obs[i] = o
        with torch.no_grad():
            next_value = agent.value(torch.from_numpy(obs)).numpy()
        advantages = np.zeros_like(buf_rew)
        gae = np.zeros(args.envs, np.float32)
        for k in reversed(range(args.rollout)):
            following = next_value if k == args.rollout - 1 else buf_val[k + 1]
            nonterminal = 1.0 - buf_done[k]
            delta = buf_rew[k] + args.gamma * following * nonterminal - buf_val[k]
            gae = delta + args.gamma * args.gae_lambda * nonterminal * gae
            advantages[k] = gae
        targets = advantages + buf_val
        b_obs, b_act = torch.from_numpy(buf_obs.reshape(B, n_obs)), torch.from_numpy(buf_act.reshape(B, n_act))
        b_logp, b_adv = torch.from_numpy(buf_logp.reshape(B)), torch.from_numpy(advantages.reshape(B))
        b_ret = torch.from_numpy(targets.reshape(B))
        size = B // args.minibatches
        for _ in range(args.epochs):
            order = torch.from_numpy(rng.permutation(B))
            for s in range(0, B, size):
                mb = order[s:s + size]
                _, logp, value = agent.act(b_obs[mb], b_act[mb])
                ratio = (logp - b_logp[mb]).exp()
                adv = (b_adv[mb] - b_adv[mb].mean()) / (b_adv[mb].std() + 1e-8)
                policy_loss = torch.max(-adv * ratio, -adv * ratio.clamp(1 - args.clip, 1 + args.clip)).mean()
                value_loss = 0.5 * ((value - b_ret[mb]) ** 2).mean()
                loss = policy_loss + args.vf_coef * value_loss
                opt.zero_grad()
                loss.backward()
                nn.utils.clip_grad_norm_(agent.parameters(), args.max_grad_norm)
                opt.step()
        if progress:
            progress(B)
    return WindowResult(agent, updates * B, episodes, falls)


def run_policy(env, agent, i, steps):
    """Character i of `env` driven by the policy's mean for `steps` control steps (or until it
    falls): the joints (n, J, 3) it passed through, its contacts (n, 4), its root assist (n, 6),
    the rewards, and whether it fell."""
    joints, contacts, assist, rewards = [], [], [], []
    obs = env.observe(i)
    fell = False
    for _ in range(steps):
        with torch.no_grad():
            action = agent.actor_mean(torch.from_numpy(obs)).numpy() if agent is not None else np.zeros(env.c.nu)
        obs, r, done, fell, _ = env.step(i, action)
        joints.append(env.c.joints_m(env.data[i]))
        contacts.append(env.contacts(i))
        assist.append(env.assist_n[i].copy())
        rewards.append(r)
        if fell:
            break
    return np.array(joints), np.array(contacts), np.array(assist), np.array(rewards), fell
