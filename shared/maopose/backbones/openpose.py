"""Lightweight OpenPose (Osokin 2018, arXiv 1811.12004): a MobileNet-v1 trunk at stride 8, a CPM
of 128 channels, an initial stage and refinement stages of 19 heat maps (18 COCO keypoints and the
background) and 38 part affinity fields (19 limbs, x and y).

Width, refinement stages and input size are parameters; at width 1 with one refinement stage the
module's state dict has the keys and shapes of the published checkpoint (`checkpoint_iter_370000.pth`,
saved as {"state_dict": ...}), which `load_published` reads unchanged. Module names follow that
checkpoint (`model`, `cpm`, `initial_stage`, `refinement_stages`): they are its interface.
"""

from dataclasses import asdict, dataclass

import torch
from torch import nn

from .keypoints import network_input

HEATMAPS, PAFS = 19, 38
# the trunk's depthwise-separable blocks: (output channels at width 1, stride, dilation)
TRUNK = ((64, 1, 1), (128, 2, 1), (128, 1, 1), (256, 2, 1), (256, 1, 1), (512, 1, 1), (512, 1, 2),
         (512, 1, 1), (512, 1, 1), (512, 1, 1), (512, 1, 1))
REFINEMENT_BLOCKS = 5


@dataclass(frozen=True)
class NetConfig:
    width: float = 1.0             # multiplies every trunk width and the heads' 512
    channels: int = 128            # CPM and stage channels
    refinement_stages: int = 1
    input_size_px: tuple = (456, 256)  # (w, h) images are resized to

    def as_dict(self):
        return asdict(self)


PUBLISHED = NetConfig()


def _conv(cin, cout, kernel=3, stride=1, dilation=1, bn=True, relu=True, bias=True):
    """Conv2d[, BatchNorm][, ReLU] as one Sequential: indices 0, 1, 2 as the checkpoint has them."""
    layers = [nn.Conv2d(cin, cout, kernel, stride, dilation * (kernel // 2), dilation, bias=bias)]
    if bn:
        layers.append(nn.BatchNorm2d(cout))
    if relu:
        layers.append(nn.ReLU(inplace=True))
    return nn.Sequential(*layers)


def _separable(cin, cout, stride=1, dilation=1, bn=True):
    """Depthwise 3x3 then pointwise 1x1, each with BatchNorm and ReLU (the CPM's: no BN, ELU)."""
    act = (lambda: nn.ReLU(inplace=True)) if bn else (lambda: nn.ELU(inplace=True))
    norm = (lambda c: [nn.BatchNorm2d(c)]) if bn else (lambda c: [])
    return nn.Sequential(nn.Conv2d(cin, cin, 3, stride, dilation, dilation, groups=cin, bias=False), *norm(cin),
                         act(), nn.Conv2d(cin, cout, 1, bias=False), *norm(cout), act())


class Cpm(nn.Module):
    def __init__(self, cin, cout):
        super().__init__()
        self.align = _conv(cin, cout, kernel=1, bn=False)
        self.trunk = nn.Sequential(*(_separable(cout, cout, bn=False) for _ in range(3)))
        self.conv = _conv(cout, cout, bn=False)

    def forward(self, x):
        x = self.align(x)
        return self.conv(x + self.trunk(x))


def _heads(cin, hidden):
    def head(cout):
        return nn.Sequential(_conv(cin, hidden, kernel=1, bn=False),
                             _conv(hidden, cout, kernel=1, bn=False, relu=False))
    return head(HEATMAPS), head(PAFS)


class InitialStage(nn.Module):
    def __init__(self, channels, hidden):
        super().__init__()
        self.trunk = nn.Sequential(*(_conv(channels, channels, bn=False) for _ in range(3)))
        self.heatmaps, self.pafs = _heads(channels, hidden)

    def forward(self, x):
        x = self.trunk(x)
        return self.heatmaps(x), self.pafs(x)


class RefinementBlock(nn.Module):
    def __init__(self, cin, cout):
        super().__init__()
        self.initial = _conv(cin, cout, kernel=1, bn=False)
        self.trunk = nn.Sequential(_conv(cout, cout), _conv(cout, cout, dilation=2))

    def forward(self, x):
        x = self.initial(x)
        return x + self.trunk(x)


class RefinementStage(nn.Module):
    def __init__(self, cin, channels):
        super().__init__()
        self.trunk = nn.Sequential(RefinementBlock(cin, channels),
                                   *(RefinementBlock(channels, channels) for _ in range(REFINEMENT_BLOCKS - 1)))
        self.heatmaps, self.pafs = _heads(channels, channels)

    def forward(self, x):
        x = self.trunk(x)
        return self.heatmaps(x), self.pafs(x)


class LightweightOpenPose(nn.Module):
    def __init__(self, config=PUBLISHED):
        super().__init__()
        self.config = config
        w = lambda c: max(8, int(round(c * config.width)))  # noqa: E731 (a width, scaled)
        blocks, cin = [_conv(3, w(32), stride=2, bias=False)], w(32)
        for cout, stride, dilation in TRUNK:
            blocks.append(_separable(cin, w(cout), stride, dilation))
            cin = w(cout)
        self.model = nn.Sequential(*blocks)
        self.cpm = Cpm(cin, config.channels)
        self.initial_stage = InitialStage(config.channels, w(512))
        self.refinement_stages = nn.ModuleList(
            RefinementStage(config.channels + HEATMAPS + PAFS, config.channels)
            for _ in range(config.refinement_stages))

    def forward(self, images):
        """images (B, 3, H, W) float, normalised as `normalise` does -> (features (B, C, H/8, W/8),
        [(heat maps, PAFs) of every stage])."""
        features = self.cpm(self.model(images))
        stages = [self.initial_stage(features)]
        for stage in self.refinement_stages:
            stages.append(stage(torch.cat([features, *stages[-1]], 1)))
        return features, stages


def for_inference(net):
    """The network in eval mode, each BatchNorm folded into the convolution before it and the maps
    kept channels-last: a tick's five images at 304x176 took 44 -> 32-39 ms on one thread here, 54 ->
    19-24 ms on two, the same maps to 1e-5. Its state dict is no longer the checkpoint's."""
    from torch.nn.utils.fusion import fuse_conv_bn_eval

    net = net.eval()
    for seq in [m for m in net.modules() if isinstance(m, nn.Sequential)]:
        for i in range(len(seq) - 1):
            if isinstance(seq[i], nn.Conv2d) and isinstance(seq[i + 1], nn.BatchNorm2d):
                seq[i], seq[i + 1] = fuse_conv_bn_eval(seq[i], seq[i + 1]), nn.Identity()
    return net.to(memory_format=torch.channels_last)


def normalise(images_uint8):
    """(B, H, W, 3) RGB uint8 -> the network's input tensor (keypoints.network_input)."""
    return torch.from_numpy(network_input(images_uint8))


def load_published(path):
    """The published checkpoint (`checkpoint_iter_370000.pth`) in a LightweightOpenPose of its
    sizes, key by key; a file that is not one says which keys or shapes differ."""
    from ..errors import InputError

    try:
        saved = torch.load(path, map_location="cpu", weights_only=True)
    except FileNotFoundError:
        raise InputError(f"--backend cnn={path}: no such file") from None
    except Exception as exc:
        raise InputError(f"--backend cnn={path}: not a PyTorch checkpoint ({type(exc).__name__})") from None
    state = saved.get("state_dict", saved) if isinstance(saved, dict) else None
    if not isinstance(state, dict):
        raise InputError(f"--backend cnn={path}: expected a state dict or {{'state_dict': ...}}")
    net = LightweightOpenPose(PUBLISHED)
    check_state(net, state, path)
    net.load_state_dict(state)
    return net


def check_state(net, state, path):
    """Refuse, in one line, a state dict whose keys or shapes are not the network's."""
    from ..errors import InputError

    own = net.state_dict()
    missing = [k for k in own if k not in state]
    extra = [k for k in state if k not in own]
    wrong = [k for k in own if k in state and tuple(state[k].shape) != tuple(own[k].shape)]
    if missing or extra or wrong:
        parts = [f"{len(missing)} missing (e.g. {missing[0]})" if missing else "",
                 f"{len(extra)} unexpected (e.g. {extra[0]})" if extra else "",
                 f"{len(wrong)} of another shape (e.g. {wrong[0]}: {tuple(state[wrong[0]].shape)}, expected "
                 f"{tuple(own[wrong[0]].shape)})" if wrong else ""]
        raise InputError(f"--backend cnn={path}: the weights do not fit the network of "
                         f"{net.config}: keys {'; '.join(p for p in parts if p)}")
