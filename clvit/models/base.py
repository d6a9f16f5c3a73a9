"""Any input size for networks that need multiples of their output stride.

    >>> import torch
    >>> from clvit.models.base import AnySizeModel
    >>> class Halve(AnySizeModel):
    ...     output_stride = 2  # average-pools 2x and upsamples back: needs even sides
    ...     def forward_padded(self, x):
    ...         return torch.nn.functional.interpolate(torch.nn.functional.avg_pool2d(x, 2), scale_factor=2.0)
    >>> Halve()(torch.zeros(1, 3, 5, 7)).shape
    torch.Size([1, 3, 5, 7])

A model pads its input at the bottom and right to a multiple of `output_stride` px, runs
`forward_padded`, and crops the result back to the input's size: the visible pixels never
depend on where the padding starts.
"""

from __future__ import annotations

from typing import Literal

import torch
import torch.nn as nn
import torch.nn.functional as F


class AnySizeModel(nn.Module):
    """Base class: subclasses set `output_stride` and `pad_mode` and write `forward_padded`.

    `pad_mode` "zeros" always pads (a zero-sized pad included), so a traced or exported graph
    holds the pad for every size; "reflect" keeps the border content natural, and falls back
    to replicating the edge where the pad is as large as the image itself (PAN needs multiples
    of 128 px).
    """

    output_stride: int = 1
    pad_mode: Literal["zeros", "reflect"] = "zeros"

    def forward_padded(self, x: torch.Tensor) -> torch.Tensor:
        """The network on x (B,C,H,W) whose sides are multiples of `output_stride`."""
        raise NotImplementedError

    def pad(self, x: torch.Tensor) -> torch.Tensor:
        height, width = x.shape[-2:]
        pad_bottom, pad_right = -height % self.output_stride, -width % self.output_stride
        if self.pad_mode == "zeros":
            return F.pad(x, (0, pad_right, 0, pad_bottom))
        if not (pad_bottom or pad_right):
            return x
        mode = "reflect" if pad_bottom < height and pad_right < width else "replicate"
        return F.pad(x, (0, pad_right, 0, pad_bottom), mode=mode)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        height, width = x.shape[-2:]
        return self.forward_padded(self.pad(x))[..., :height, :width].contiguous()
