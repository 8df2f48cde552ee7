"""Contact of the four end effectors (END_EFFECTORS: feet, then hands) with the floor, from a 3D pose
sequence: a rule on height and speed (the baseline), and a small classifier over the same cues, the
partner effector's and the pelvis's in a window of frames, trained on the simulator's true contacts
(the default)."""

from pathlib import Path

import numpy as np
import torch
from torch import nn

from ..skeleton import INDEX
from ..world.gait import ANKLE_CM
from ..world.people import END_EFFECTORS

EFFECTORS = np.array([INDEX[n] for n in END_EFFECTORS])
SOLE_CM = np.array([ANKLE_CM, ANKLE_CM, 0.0, 0.0])     # a contact puts this joint this high
WINDOW = 10                                             # frames either side the classifier reads (1 s)
PARTNER = [1, 0, 3, 2]                                  # the other foot, the other hand
CUE_SCALE = np.array([10.0, 100.0, 100.0])              # cm, cm/s, cm/s
RULE_HEIGHT_CM, RULE_SPEED_CM_S = 6.0, 30.0
LOW_PERCENTILE = 10         # an effector's "floor" in a sequence: its height this low a percentile
DEFAULT_MODEL = Path(__file__).resolve().parents[3] / "models" / "contacts.pt"


def cues(joints_cm, fps):
    """(T, 4, 3): each end effector's height above where a contact puts it (cm), its floor speed and
    its vertical speed (cm/s), from filled (T, J, 3) Panoptic joints (y down)."""
    x = joints_cm[:, EFFECTORS]
    height = -x[..., 1] - SOLE_CM
    v = np.gradient(x, 1.0 / fps, axis=0) if len(x) > 1 else np.zeros_like(x)
    return np.stack([height, np.linalg.norm(v[..., [0, 2]], axis=-1), -v[..., 1]], -1)


def rule_contacts(joints_cm, fps, height_cm=RULE_HEIGHT_CM, speed_cm_s=RULE_SPEED_CM_S):
    """(T, 4) bool: low and slow is in contact."""
    c = cues(joints_cm, fps)
    return (c[..., 0] < height_cm) & (c[..., 1] < speed_cm_s)


def windowed(joints_cm, fps):
    """(T, J, 3) filled joints -> (T, 4, N_INPUTS) inputs, for each end effector the window round
    each frame (edges repeated, scaled) of: its own cues, its partner's (the other foot, the other
    hand), its height above the partner's, and the pelvis's floor speed and height; and which
    effector it is; and its height above its own low in the whole sequence (its LOW_PERCENTILE-th
    percentile). A walker's feet take turns: the planted one is the lower and slower of the two,
    which the pair shows better than either foot's noisy height alone (held-out F1 0.907 -> 0.93).
    An estimate's feet may sit a few cm off the floor throughout: the height above the sequence's
    own low reads past that (the F1 of six 4-s held-out clips 0.897 -> 0.912)."""
    c = cues(joints_cm, fps)
    T = len(c)
    index = np.clip(np.arange(T)[:, None] + np.arange(-WINDOW, WINDOW + 1), 0, T - 1)     # (T, 2W+1)
    own = np.tanh(np.moveaxis(c[index] / CUE_SCALE, 1, 2).reshape(T, 4, -1))
    above_partner = np.tanh((c[..., 0] - c[:, PARTNER, 0])[index] / CUE_SCALE[0]).transpose(0, 2, 1)
    above_low = c[..., 0] - np.percentile(c[..., 0], LOW_PERCENTILE, axis=0)
    above_low = np.tanh(above_low[index] / CUE_SCALE[0]).transpose(0, 2, 1)
    pelvis = joints_cm[:, INDEX["body_center"]]
    v = np.gradient(pelvis, 1.0 / fps, axis=0) if T > 1 else np.zeros_like(pelvis)
    body = np.stack([np.linalg.norm(v[:, [0, 2]], axis=-1), -pelvis[:, 1]], -1) / 100.0       # m/s, m
    body = np.broadcast_to(np.tanh(body[index]).reshape(T, 1, -1), (T, 4, 2 * (2 * WINDOW + 1)))
    which = np.broadcast_to(np.eye(4), (T, 4, 4))
    return np.concatenate([own, own[:, PARTNER], above_partner, body, which, above_low], -1).astype(np.float32)


N_INPUTS = (3 + 3 + 1 + 2 + 1) * (2 * WINDOW + 1) + 4


class ContactNet(nn.Module):
    def __init__(self, hidden=64):
        super().__init__()
        self.net = nn.Sequential(nn.Linear(N_INPUTS, hidden), nn.Tanh(),
                                 nn.Linear(hidden, hidden), nn.Tanh(), nn.Linear(hidden, 1))

    def forward(self, x):
        return self.net(x).squeeze(-1)


def train_classifier(examples, epochs=30, batch=4096, seed=0):
    """A ContactNet from [(joints_cm (T, J, 3) filled, fps, true contacts (T, 4))]: Adam on the
    cross-entropy over shuffled minibatches."""
    torch.manual_seed(seed)
    x = torch.from_numpy(np.concatenate([windowed(j, fps) for j, fps, _ in examples]).reshape(-1, N_INPUTS))
    y = torch.from_numpy(np.concatenate([c for _, _, c in examples]).reshape(-1).astype(np.float32))
    net = ContactNet()
    opt = torch.optim.Adam(net.parameters(), lr=3e-3)
    for _ in range(epochs):
        for rows in torch.randperm(len(x)).split(batch):
            opt.zero_grad()
            loss = nn.functional.binary_cross_entropy_with_logits(net(x[rows]), y[rows])
            loss.backward()
            opt.step()
    return net.eval()


def save_classifier(net, path, about):
    torch.save({"state_dict": net.state_dict(), "window": WINDOW, "about": about}, path)


def load_classifier(path=DEFAULT_MODEL):
    state = torch.load(path, map_location="cpu", weights_only=True)
    if state.get("window") != WINDOW or state["state_dict"]["net.0.weight"].shape[1] != N_INPUTS:
        raise ValueError(f"{path}: a classifier of other inputs (a window of ±{state.get('window')} frames); "
                         f"expected ±{WINDOW} and {N_INPUTS} inputs: run maopose train-contacts")
    net = ContactNet()
    net.load_state_dict(state["state_dict"])
    return net.eval()


def learned_contacts(joints_cm, fps, net):
    with torch.no_grad():
        return net(torch.from_numpy(windowed(joints_cm, fps))).numpy() > 0.0


def scores(predicted, truth):
    """Precision, recall and F1 of bool contact arrays."""
    tp = float((predicted & truth).sum())
    precision = tp / max(float(predicted.sum()), 1.0)
    recall = tp / max(float(truth.sum()), 1.0)
    f1 = 2 * precision * recall / max(precision + recall, 1e-9)
    return {"precision": precision, "recall": recall, "f1": f1}
