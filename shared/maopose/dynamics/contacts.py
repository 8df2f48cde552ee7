"""Contact of the four end effectors (END_EFFECTORS: feet, then hands) with the floor, from a 3D pose
sequence: a rule on height and speed (the baseline), and a small classifier over the same cues in a
short window of frames, trained on the simulator's true contacts (the default)."""

from pathlib import Path

import numpy as np
import torch
from torch import nn

from ..skeleton import INDEX
from ..world.gait import ANKLE_CM
from ..world.people import END_EFFECTORS

EFFECTORS = np.array([INDEX[n] for n in END_EFFECTORS])
SOLE_CM = np.array([ANKLE_CM, ANKLE_CM, 0.0, 0.0])     # a contact puts this joint this high
WINDOW = 6                                              # frames either side the classifier reads (0.6 s)
RULE_HEIGHT_CM, RULE_SPEED_CM_S = 6.0, 30.0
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


def windowed(c):
    """(T, 4, 3) cues -> (T, 4, 3 (2 WINDOW + 1) + 4) inputs: the window round each frame (edges
    repeated), scaled, and which effector it is."""
    T = len(c)
    index = np.clip(np.arange(T)[:, None] + np.arange(-WINDOW, WINDOW + 1), 0, T - 1)
    w = c[index] / np.array([10.0, 100.0, 100.0])                   # (T, 2W+1, 4, 3)
    w = np.tanh(np.moveaxis(w, 1, 2).reshape(T, 4, -1))
    which = np.broadcast_to(np.eye(4), (T, 4, 4))
    return np.concatenate([w, which], -1).astype(np.float32)


N_INPUTS = 3 * (2 * WINDOW + 1) + 4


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
    x = torch.from_numpy(np.concatenate([windowed(cues(j, fps)) for j, fps, _ in examples]).reshape(-1, N_INPUTS))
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
    net = ContactNet()
    net.load_state_dict(state["state_dict"])
    return net.eval()


def learned_contacts(joints_cm, fps, net):
    with torch.no_grad():
        return net(torch.from_numpy(windowed(cues(joints_cm, fps)))).numpy() > 0.0


def scores(predicted, truth):
    """Precision, recall and F1 of bool contact arrays."""
    tp = float((predicted & truth).sum())
    precision = tp / max(float(predicted.sum()), 1.0)
    recall = tp / max(float(truth.sum()), 1.0)
    f1 = 2 * precision * recall / max(precision + recall, 1e-9)
    return {"precision": precision, "recall": recall, "f1": f1}
