"""One camera's agent, as the agent service and the in-process planner both run it: the heavy
encoding when the camera's feature arrives, then, when Consensus reaches it, a plan from what the
earlier agents planned (only the small heads depend on them)."""

from dataclasses import dataclass

import numpy as np
import torch

from .consensus import heard_c1
from .networks import action_distributions


@dataclass
class Plan:
    viewpoint: int
    azimuth: float      # global direction the agent chose, rad
    elevation: float
    logp: float         # log-probability of the chosen offsets (the mode at evaluation)


class CameraAgent:
    def __init__(self, agents, index, dome, kappa, communicate=True):
        self.net, self.index, self.dome = agents.net(index), index, dome
        self.kappa, self.communicate = tuple(kappa), communicate
        self.local_bins, self.local_c2 = dome.local_bins()
        self.tick = None

    @torch.no_grad()
    def ingest(self, tick, feature, n_people, viewpoint, first):
        """Encode this tick's feature (C, H, W) seen from `viewpoint`."""
        self.z = self.net.encode(torch.from_numpy(np.asarray(feature, np.float32)[None]))
        self.viewpoint = int(viewpoint)
        self.c1_own = np.zeros((1, self.dome.grid_h, self.dome.grid_w), np.float32)
        self.c1_own.reshape(1, -1)[0, self.local_bins[viewpoint, viewpoint]] = 1.0
        self.u = (torch.from_numpy(self.local_c2[viewpoint][None]),
                  torch.tensor([float(n_people)]), torch.tensor([float(first)]))
        self.tick = tick

    def heard(self, earlier):
        """C1 (1, h, w) after the earlier agents' planned viewpoints."""
        return heard_c1(self.c1_own, np.array([self.viewpoint]), np.asarray(earlier, int).reshape(1, -1),
                        self.local_bin, self.communicate)

    def local_bin(self, observer, viewpoint):
        return self.local_bins[observer, viewpoint]

    @torch.no_grad()
    def plan(self, c1):
        """The mode of the policy given C1 (1, h, w)."""
        loc_az, loc_el, _ = self.net.plan(self.z, torch.from_numpy(c1), *self.u)
        d_az, d_el = action_distributions(loc_az, loc_el, *self.kappa)
        logp = float(d_az.log_prob(loc_az) + d_el.log_prob(loc_el))
        az, el = self.dome.to_global(loc_az.numpy(), loc_el.numpy(), np.array([self.viewpoint]))
        return Plan(int(self.dome.snap(az, el)[0]), float(az[0]), float(el[0]), logp)
