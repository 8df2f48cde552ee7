"""N camera agents: one policy network each (theta_i) or one shared, acting through Consensus."""

import torch
from torch import nn

from .camera_agent import policy_weights
from .consensus import consensus_round
from .networks import PolicyNet, action_distributions


class Agents(nn.Module):
    def __init__(self, n_agents, feature_shape, grid_hw, elevation_span_rad, shared=False, hidden=256,
                 prophet=False, activation="relu", fused=False):
        super().__init__()
        self.n_agents, self.shared = n_agents, shared
        make = lambda: PolicyNet(feature_shape, grid_hw, elevation_span_rad, hidden, prophet, activation, fused)  # noqa: E731
        self.nets = nn.ModuleList([make()] if shared else [make() for _ in range(n_agents)])

    def net(self, i):
        return self.nets[0 if self.shared else i]

    def weights(self, i):
        """Agent i's network in numpy, as a CameraAgent runs it."""
        net = self.net(i)
        meta = {"shared": self.shared, "prophet": net.prophet is not None, "encoder_activation": net.activation,
                "elevation_span_rad": net.elevation_span, "state": "fused" if net.fused else "paper"}
        return policy_weights({k: v.detach().numpy() for k, v in self.state_dict().items()}, meta, i)

    def encode(self, feature):
        """(B, N, C, H, W) -> list of N embeddings (B, Z): the heavy part, done before Consensus."""
        if self.shared:
            B, N = feature.shape[:2]
            z = self.nets[0].encode(feature.flatten(0, 1)).view(B, N, -1)
            return [z[:, i] for i in range(N)]
        return [self.nets[i].encode(feature[:, i]) for i in range(self.n_agents)]

    def act(self, obs, current, dome, local_bin, kappa, sample=True, communicate=True):
        """One Consensus round. Returns target viewpoints (B, N), the log-probs (B, N) of the sampled
        offsets (the mode when sample is False) and the agents' states (B, N, S) after Consensus."""
        feature = torch.from_numpy(obs.feature)
        z = self.encode(feature)
        c2, n1, n2 = (torch.from_numpy(a) for a in (obs.c2, obs.n1, obs.n2))
        c3 = None if obs.c3 is None else torch.from_numpy(obs.c3)

        def plan(i, c1_i):
            loc_az, loc_el, state = self.net(i).plan(z[i], torch.from_numpy(c1_i), c2[:, i], n1[:, i], n2[:, i],
                                                     None if c3 is None else c3[:, i])
            d_az, d_el = action_distributions(loc_az, loc_el, *kappa)
            if sample:
                a_az, a_el = d_az.sample(), d_el.sample()
            else:
                a_az, a_el = loc_az.detach(), loc_el.detach()
            logp = d_az.log_prob(a_az) + d_el.log_prob(a_el)
            az, el = dome.to_global(a_az.detach().numpy(), a_el.detach().numpy(), current[:, i])
            return dome.snap(az, el), logp, state

        targets, outs = consensus_round(plan, obs.c1, current, local_bin, communicate)
        return targets, torch.stack([o[1] for o in outs], 1), torch.stack([o[2] for o in outs], 1)
