"""A small stereo network and its ONNX export, in the layout ``OnnxStereoDepth`` expects.

``CostVolumeStereo``: fixed random 5x5 convolution features of each image, a sum-of-absolute-
differences cost volume over ``min_disp .. max_disp - 1`` pixel shifts (left pixel x against
right pixel x - d), a 5x5 box filter over each cost slice, and a soft-argmin over the shifts:
``(1, 1, H, W)`` disparity in pixels. Untrained, it is block matching on random features, which
is enough to find the shift on textured surfaces. Inputs ``left``/``right`` ``(1, 3, H, W)``
float32 RGB 0..255; H and W are dynamic in the export.
"""

from __future__ import annotations

from pathlib import Path

import torch
import torch.nn.functional as F


class CostVolumeStereo(torch.nn.Module):
    def __init__(self, min_disp: int, max_disp: int, channels: int = 8, temperature: float = 100.0, seed: int = 0):
        super().__init__()
        g = torch.Generator().manual_seed(seed)
        self.conv = torch.nn.Conv2d(3, channels, 5, padding=2)
        with torch.no_grad():
            self.conv.weight.copy_(torch.randn(self.conv.weight.shape, generator=g) / 5.0)
            self.conv.bias.zero_()
        self.disps = list(range(int(min_disp), int(max_disp)))
        self.register_buffer("d", torch.tensor(self.disps, dtype=torch.float32).view(1, -1, 1, 1))
        self.temperature = float(temperature)

    def forward(self, left: torch.Tensor, right: torch.Tensor) -> torch.Tensor:
        fl = torch.tanh(self.conv(left / 127.5 - 1.0))
        fr = torch.tanh(self.conv(right / 127.5 - 1.0))
        W = fl.shape[-1]
        costs = []
        for d in self.disps:
            shifted = F.pad(fr, (d, 0))[..., :W]  # shifted[x] = right feature at x - d
            costs.append((fl - shifted).abs().mean(1, keepdim=True))
        cost = F.avg_pool2d(torch.cat(costs, 1), 5, stride=1, padding=2)
        p = torch.softmax(-self.temperature * cost, dim=1)
        return (p * self.d).sum(1, keepdim=True)


def export_onnx(net: torch.nn.Module, path: Path, hw: tuple[int, int] = (64, 96)) -> Path:
    """``net`` -> ONNX with inputs ``left``, ``right`` and output ``disparity``, H and W dynamic.

    The two example inputs must be different tensors: torch.export treats one tensor passed twice
    as one input, and the exported graph would then read the left image for both."""
    net = net.eval()
    left = torch.rand(1, 3, *hw) * 255
    right = torch.rand(1, 3, *hw) * 255
    h = torch.export.Dim("height", min=16, max=4096)
    w = torch.export.Dim("width", min=16, max=4096)
    torch.onnx.export(net, (left, right), str(path), dynamo=True, input_names=["left", "right"],
                      output_names=["disparity"], dynamic_shapes=({2: h, 3: w}, {2: h, 3: w}),
                      external_data=False, verbose=False)
    return Path(path)
