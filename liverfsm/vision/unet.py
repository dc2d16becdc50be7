"""A small 2D U-Net for hepatic-vein masks, sized for a 2-core CPU.

The authors used the classic U-Net (64-1024 channels, 31M parameters) at 128 x 128. Vessels
in a 0.5 mm B-mode frame are a few millimetres to centimetres wide, so a network with a
few hundred thousand parameters at a downsampled input has the receptive field it needs and
runs in a few milliseconds per frame on one core.
"""

from __future__ import annotations

import torch
from pydantic import BaseModel, ConfigDict, Field
from torch import nn


class UNetConfig(BaseModel):
    """The architecture's shape; stored beside the weights so they load into the same network."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    in_channels: int = 1
    n_classes: int = 2
    base_channels: int = Field(12, ge=2)
    levels: int = Field(4, ge=2, le=6, description="encoder levels including the bottleneck")


class _DoubleConv(nn.Sequential):
    def __init__(self, c_in: int, c_out: int) -> None:
        super().__init__(
            nn.Conv2d(c_in, c_out, 3, padding=1, bias=False),
            nn.BatchNorm2d(c_out),
            nn.ReLU(inplace=True),
            nn.Conv2d(c_out, c_out, 3, padding=1, bias=False),
            nn.BatchNorm2d(c_out),
            nn.ReLU(inplace=True),
        )


class UNet(nn.Module):
    """Encoder-decoder with skip connections; input sides must be divisible by 2**(levels-1)."""

    def __init__(self, config: UNetConfig | None = None) -> None:
        super().__init__()
        self.config = config or UNetConfig()
        c = [self.config.base_channels * 2**i for i in range(self.config.levels)]
        self.down = nn.ModuleList([_DoubleConv(self.config.in_channels, c[0])])
        self.down.extend(_DoubleConv(c[i - 1], c[i]) for i in range(1, len(c)))
        self.pool = nn.MaxPool2d(2)
        self.up = nn.ModuleList(
            nn.ConvTranspose2d(c[i], c[i - 1], 2, stride=2) for i in range(len(c) - 1, 0, -1)
        )
        self.merge = nn.ModuleList(_DoubleConv(2 * c[i - 1], c[i - 1]) for i in range(len(c) - 1, 0, -1))
        self.head = nn.Conv2d(c[0], self.config.n_classes, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        skips: list[torch.Tensor] = []
        for i, block in enumerate(self.down):
            x = block(x if i == 0 else self.pool(x))
            skips.append(x)
        x = skips.pop()
        for up, merge in zip(self.up, self.merge):
            x = merge(torch.cat([skips.pop(), up(x)], dim=1))
        return self.head(x)


def count_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())
