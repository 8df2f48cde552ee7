"""MAO-Pose rewards: r_i = Q + P_i.

Q is shared by all agents: self-supervised, the visibility reward (metrics.visibility_reward: min over
people of the fraction of joints seen in >= 2 views), or supervised, 1 - e/E with e the frame's MPJPE
and E = 200 mm. P_i = -0.2 when agent i shares its viewpoint with another, plus, for the `cons`
variants, w_dis * tau_dis(distance moved), scaled to the dome's spacing.

Credit says which Q an agent is paid: `team`, the shared Q (the paper); `difference`, Q less the Q
had its camera alone stayed where it was (its own part, 0 for staying); `both`, the sum of the two.
"""

import numpy as np

from ..errors import InputError

COLLISION_PENALTY = -0.2
SUPERVISED_E_MM = 200.0
# Movement penalty: free below LAMBDA1_CM, then a sigmoid centred at LAMBDA2_SPACINGS times the
# dome's viewpoint spacing, of width MU_SPACINGS times it. The paper's 100 cm and 10 cm were for a
# dome where a camera moves any distance; on one whose neighbouring viewpoints are 125 cm apart they
# made every move cost the whole penalty, so `cons` could not move by construction. Scaled, a move to
# a neighbour costs little, one across two or more costs most of it.
LAMBDA1_CM, LAMBDA2_SPACINGS, MU_SPACINGS, W_DIS = 5.0, 2.0, 0.25, -0.2


CREDITS = ("team", "difference", "both")


def check_credit(credit, kind):
    if credit not in CREDITS or (credit != "team" and kind != "visibility"):
        raise InputError(f"--credit {credit} with the {kind} reward: expected team, or difference or both "
                         f"with the self-supervised (visibility) reward")


def shared_reward(kind, q, mpjpe_mm):
    if kind == "visibility":
        return q
    if kind == "supervised":
        return 1.0 - mpjpe_mm / SUPERVISED_E_MM
    raise ValueError(f"reward {kind!r}: expected visibility or supervised")


def tau_dis(distance_cm, spacing_cm):
    """0 for a camera that (nearly) stays, rising smoothly to 1 for moves well past LAMBDA2_SPACINGS
    viewpoint spacings."""
    d = np.asarray(distance_cm, dtype=float)
    centre, width = LAMBDA2_SPACINGS * spacing_cm, MU_SPACINGS * spacing_cm
    return np.where(d <= LAMBDA1_CM, 0.0, 1.0 / (1.0 + np.exp(-(d - centre) / width)))


def movement_penalty(distance_cm, spacing_cm):
    return W_DIS * tau_dis(distance_cm, spacing_cm)
