"""Building blocks shared by the network's modules: autocast off for geometry, per-point MLPs
and a channels-first linear layer."""

from __future__ import annotations

import torch
from torch import nn

__all__ = ['ChannelsFirstLinear', 'full_precision', 'mlp']


def full_precision(like: torch.Tensor) -> torch.autocast:
    """Context that turns autocast off: geometry (transforms, SVD, distances) stays in fp32."""
    return torch.autocast(like.device.type, enabled=False)


def mlp(channels: tuple[int, ...], in_channels: int, last_relu: bool) -> nn.Sequential:
    """Per-point MLP (a 1x1 Conv1d is a Linear in channels-last layout), no normalisation.

    Layers followed by a ReLU get He (Kaiming) initialisation. With torch's default
    initialisation each unnormalised ReLU layer shrinks the activations' variance about six-fold,
    so after the encoder's five layers the max-pooled global features hardly vary between clouds:
    the decoders then see a constant, the CG module learns nothing and its last layer's units die.
    """
    layers: list[nn.Module] = []
    for i, out_channels in enumerate(channels):
        linear = nn.Linear(in_channels, out_channels)
        layers.append(linear)
        if last_relu or i < len(channels) - 1:
            nn.init.kaiming_normal_(linear.weight, nonlinearity='relu')
            nn.init.zeros_(linear.bias)
            layers.append(nn.ReLU(inplace=True))
        in_channels = out_channels
    return nn.Sequential(*layers)


class ChannelsFirstLinear(nn.Linear):
    """A ``nn.Linear`` applied to channels-first input ``(B, C_in, L) -> (B, C_out, L)``."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        weight = self.weight.expand(x.shape[0], -1, -1)
        if self.bias is None:
            return torch.bmm(weight, x)
        return torch.baddbmm(self.bias[None, :, None], weight, x)
