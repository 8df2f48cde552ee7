"""`maopose export-backbone --onnx FILE`: a CNN backbone's network as an ONNX graph, run by
onnxruntime with `--backend onnx=FILE` (images in, the last stage's heat maps and PAFs out)."""

import warnings

import torch

from .cnn import TorchNet


class _LastStage(torch.nn.Module):
    def __init__(self, net):
        super().__init__()
        self.net = net

    def forward(self, images):
        _, stages = self.net(images)
        return stages[-1]


def export_onnx(checkpoint, path):
    """Write the checkpoint's network to `path`; returns its input size (w, h). The graph takes
    (B, 3, h, w) float32 normalised as openpose.normalise does; the batch size is free, and so are h
    and w (the network is convolutional: `--tta rotate` feeds it the image turned, h and w swapped)."""
    import onnx

    net = TorchNet(checkpoint)
    w, h = net.config.input_size_px
    example = torch.zeros(1, 3, h, w)
    with warnings.catch_warnings():
        # the TorchScript exporter, deprecated: the torch.export one needs onnxscript, one more dependency
        # for a graph of plain convolutions that this one writes exactly (tests/test_pixels.py)
        warnings.simplefilter("ignore", DeprecationWarning)
        torch.onnx.export(_LastStage(net.net), example, path, input_names=["images"], output_names=["heatmaps", "pafs"],
                          dynamic_axes={name: {0: "batch", 2: "height", 3: "width"} for name in ("images", "heatmaps", "pafs")},
                          opset_version=17, dynamo=False)
    model = onnx.load(path)
    for key, value in {"input_size_px": f"{w},{h}", "source": str(checkpoint or "models/backbone-small.pt")}.items():
        entry = model.metadata_props.add()
        entry.key, entry.value = key, value
    onnx.save(model, path)
    return w, h
