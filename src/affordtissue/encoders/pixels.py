"""`pixels`: a control with no learned features, the frames themselves area-downsampled."""

from __future__ import annotations

import torch.nn as nn
import torch.nn.functional as F

from affordtissue.constants import VISION_STRIDES
from affordtissue.encoders.common import KINETICS_MEAN, KINETICS_STD


class PixelStages(nn.Module):
    """Control: the normalised frames, frames stacked as channels, area-downsampled 8x (stage 0)
    and 16x (stage 1): the encoders' 14x14 and 7x7 grids at 112 px."""

    def __init__(self, stages):
        super().__init__()
        self.stages = list(stages)

    def forward(self, x):
        b, c, t, h, w = x.shape
        x = x.float().permute(0, 2, 1, 3, 4).reshape(b, t * c, h, w)      # (B, T*3, H, W)
        return [F.interpolate(x, size=(h // VISION_STRIDES["pixels"][s], w // VISION_STRIDES["pixels"][s]), mode="area")
                for s in self.stages]                                    # (B, T*3, H/s, W/s)



def build(name: str, weights: str, stages, seed: int):
    """(backbone, info, (mean, std), 0 parameters): the module interface of encoders.video."""
    info = {"weights": "none (no parameters)", "weights_sha256": "none", "state_sha256": "none"}
    return PixelStages(stages), info, (KINETICS_MEAN, KINETICS_STD), 0
