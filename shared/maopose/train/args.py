"""The trainer's settings: one dataclass whose fields are `maopose train`'s flags (CleanRL's Args).

Apart from the trainer so that building the command line does not import torch: every `maopose`
command, `--help` and a refused flag included, would otherwise wait seconds for it.
"""

import shlex
import sys
from dataclasses import dataclass


@dataclass
class Args:
    variant: str = "maopose"
    """maopose | nocomm | cons | supervised | cons-supervised | actor"""
    cameras: int = 5
    """number of camera agents"""
    scene: str = "mafia"
    """scene to train on, or a comma-separated list (scene k of the list plays seeds k, k+L, ...)"""
    people: int = 0
    """people in every training scene (0: each scene's default; a list of scenes needs one count)"""
    dome: str = "hd"
    """hd | vga | WxH"""
    world: str = "dome"
    """dome (the studio) | drones (open space: the virtual dome over a target, scene street)"""
    drones: str = ""
    """the drones' world's settings, KEY=VALUE,... as `maopose eval --drones` (default: DroneConfig's)"""
    shift_cm: float = 0.0
    """move each training and validation scene's people together by a seeded floor offset up to this
    far (cm), so that no one rig fits every scene (0: scenes as generated)"""
    detector: str = ""
    """change the simulated detector of the training and validation scenes, KEY=VALUE,... as `maopose eval
    --detector` (e.g. error_hold_px=80; default: the fitted one); the checkpoint records the detector it was trained on"""
    train_scenes: int = 12
    """training scenes (seeds 1000, 1001, ...)"""
    credit: str = "team"
    """team: every agent is rewarded with the shared Q; difference: agent i with Q less the Q had its
    camera alone stayed where it was (its own part); both: the sum (the last two: self-supervised
    reward only)"""
    rollouts_per_scene: int = 1
    """episodes per training scene and update, from the same start; with 2 or more, a return is
    compared with the other rollouts of its scene (a per-scene baseline) before normalising"""
    val_scenes: int = 4
    """validation scenes for early stopping (seeds 2000, ...)"""
    frames: int = 200
    """frames per scene, at 10 fps"""
    episode_steps: int = 40
    """steps per training episode, from a random start frame"""
    iterations: int = 600
    """policy updates; each collects one episode from every training scene"""
    learning_rate: float = 1e-3
    """Adam learning rate"""
    gamma: float = 0.9
    """discount"""
    kappa_az: float = 2.0
    """initial von Mises concentration, azimuth"""
    kappa_el: float = 2.0
    """initial von Mises concentration, elevation"""
    kappa_az_rate: float = 3e-2
    """linear increase of the azimuth concentration per update"""
    kappa_el_rate: float = 5e-2
    """linear increase of the elevation concentration per update"""
    kappa_max: float = 15.0
    """concentrations stop increasing here (at 40, actions that snap to the viewpoint a camera is at,
    a fixed point, are nearly all late training tries)"""
    shared: bool = False
    """one network for all agents instead of one each"""
    prophet: bool = False
    """add Prophet (value, outcome and transition modules) before the actor"""
    fps: float = 10.0
    """control rate the training scenes are sampled at"""
    hidden: int = 256
    """width of the first fully connected layer"""
    state: str = "paper"
    """paper: an agent's state is its own view (S_i = B_i, U_i) | fused: also C3, what the last fused 3D
    people say the viewpoints of each bin would see (beyond the paper; policy/fused_view.py)"""
    encoder_activation: str = "relu"
    """relu (the paper's) | elu | leaky_relu: the activation of the convolutional encoder"""
    seed: int = 0
    """seed of the torch and numpy generators"""
    validate_every: int = 25
    """updates between validations"""
    max_minutes: float = 0.0
    """stop after this many minutes (0: no limit)"""
    out: str = "models/maopose-5cam.pt"
    """checkpoint path (the best on validation); the last state goes to <out>.last"""
    log: str = ""
    """CSV log path (default: <out stem>.csv beside the checkpoint)"""
    resume: bool = False
    """continue from <out>.last"""
    init: str = ""
    """start from this checkpoint's networks and concentrations (same features and network shape, and
    same cameras unless --shared), e.g. a `maopose` checkpoint fine-tuned as `cons`"""
    imitate_rounds: int = 0
    """rounds of DAgger imitation of the Greedy oracle on the training scenes before REINFORCE (a
    warm start; 0: none)"""


def field_help(cls):
    """The docstring under each dataclass field (CleanRL's convention), for --help."""
    import ast
    import inspect

    body = ast.parse(inspect.getsource(cls)).body[0].body
    return {a.target.id: b.value.value for a, b in zip(body, body[1:])
            if isinstance(a, ast.AnnAssign) and isinstance(b, ast.Expr) and isinstance(b.value, ast.Constant)}


def command_line():
    return " ".join(shlex.quote(a) for a in ["maopose"] + sys.argv[1:])


@dataclass
class BackboneArgs:
    name: str = "small"
    """the variant's name: the checkpoint is models/backbone-<name>.pt"""
    width: float = 0.25
    """trunk width, as a multiple of the published Lightweight OpenPose's"""
    channels: int = 32
    """CPM and stage channels (the published: 128)"""
    refinement_stages: int = 0
    """refinement stages after the initial one (the published: 1)"""
    input_width: int = 304
    """network input width in px (images are resized to it); the published runs at 456"""
    input_height: int = 176
    """network input height in px"""
    scenes: str = "mafia,ultimatum,haggling,walk"
    """procedural scenes photographed for training"""
    train_seeds: int = 40
    """training scenes per scene kind (seeds 3000, 3001, ...; never the evaluation seeds)"""
    val_views: int = 48
    """validation photographs (seeds 3900, ...), scored every validate_every steps"""
    high_view_share: float = 0.1
    """share of training views from high above (35-75 degrees); the rest near eye level"""
    batch: int = 8
    """images per step"""
    steps: int = 20000
    """optimiser steps"""
    learning_rate: float = 1e-3
    """Adam learning rate"""
    final_learning_rate: float = 0.0
    """if set, the rate falls along a cosine to this by the end of the steps or of max_minutes, whichever
    comes first (0: constant)"""
    threads: int = 0
    """torch threads (0: torch's default)"""
    seed: int = 0
    """seed of the torch and numpy generators"""
    validate_every: int = 250
    """steps between validations (the best checkpoint is kept)"""
    max_minutes: float = 0.0
    """stop after this many minutes (0: no limit)"""
    out: str = ""
    """checkpoint path (default: models/backbone-<name>.pt); the last state goes to <out>.last"""
    resume: bool = False
    """continue from <out>.last"""
    init: str = ""
    """start from this train-backbone checkpoint's weights (fine-tuning; a fresh optimiser, the step count
    and commands carried on)"""
