"""Observation encoders: per-group modules run on each agent's observation before MAAC's networks.

An encoder maps a batch of flat observations ``[M, obs_dim]`` (the env's observation, flattened
by :class:`~torchrl_sparse_attn.transforms.FlattenAgentObservations`) to features
``[M, out_features]`` and has the attribute ``out_features``. The critic and the policies each
take their own, per group (``obs_encoders={group: module}``); ``train.py`` builds them from
``algo.obs_encoder``, the import path of a factory ``f(obs_shape) -> nn.Module`` called once per
group and network, with the group's observation shape before flattening.

Example:
    >>> import torch
    >>> enc = ConvEncoder((7, 7, 3))  # SISL pursuit's 7 x 7 grid of 3 channels
    >>> enc(torch.rand(10, 147)).shape
    torch.Size([10, 64])
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import nn
from torch.nn import functional as F

__all__ = ["ConvEncoder"]


class ConvEncoder(nn.Module):
    """A small convolutional encoder for image or grid observations.

    The flat observation is reshaped to ``obs_shape`` (``(H, W, C)`` with ``channels_last``,
    else ``(C, H, W)``), then ``Conv2d(3x3, padding 1) → LeakyReLU`` per entry of ``channels``,
    flattened, and ``Linear → LeakyReLU`` to ``out_features``.

    Args:
        obs_shape (sequence of int): each observation's shape before flattening, three dims.

    Keyword Args:
        channels (sequence of int): output channels of the convolutions. Defaults to
            ``(16, 16)``.
        out_features (int): the features it outputs. Defaults to ``64``.
        channels_last (bool): ``obs_shape`` is ``(H, W, C)`` (PettingZoo's images) rather than
            ``(C, H, W)``. Defaults to ``True``.
        negative_slope (float): of the LeakyReLUs. Defaults to ``0.01``.

    Raises:
        ValueError: ``obs_shape`` does not have three positive dimensions.

    Examples:
        >>> import torch
        >>> enc = ConvEncoder((3, 8, 8), channels=(4,), out_features=10, channels_last=False)
        >>> enc(torch.rand(2, 192)).shape, enc.out_features
        (torch.Size([2, 10]), 10)
    """

    def __init__(
        self,
        obs_shape: Sequence[int],
        *,
        channels: Sequence[int] = (16, 16),
        out_features: int = 64,
        channels_last: bool = True,
        negative_slope: float = 0.01,
    ) -> None:
        super().__init__()
        shape = tuple(int(d) for d in obs_shape)
        if len(shape) != 3 or min(shape) < 1:
            raise ValueError(
                f"ConvEncoder needs observations of three positive dims (H, W, C) or (C, H, W), "
                f"got obs_shape={shape}"
            )
        if out_features < 1 or not channels or min(channels) < 1:
            raise ValueError(
                f"ConvEncoder: out_features={out_features} and channels={tuple(channels)} must "
                "be positive"
            )
        self.obs_shape = shape
        self.channels_last = bool(channels_last)
        self.negative_slope = float(negative_slope)
        height, width, in_ch = shape if channels_last else (shape[1], shape[2], shape[0])
        self.image = (height, width, in_ch)
        convs = []
        for ch in channels:
            convs.append(nn.Conv2d(in_ch, int(ch), kernel_size=3, padding=1))
            in_ch = int(ch)
        self.convs = nn.ModuleList(convs)
        self.fc = nn.Linear(in_ch * height * width, int(out_features))
        self.out_features = int(out_features)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        height, width, ch = self.image
        if obs.shape[-1] != math.prod(self.obs_shape):
            raise ValueError(
                f"ConvEncoder: observations of {obs.shape[-1]} values, expected "
                f"{math.prod(self.obs_shape)} = prod{self.obs_shape}"
            )
        lead = obs.shape[:-1]
        x = obs.reshape(-1, *self.obs_shape)
        if self.channels_last:
            x = x.permute(0, 3, 1, 2)
        for conv in self.convs:
            x = F.leaky_relu(conv(x), self.negative_slope)
        x = F.leaky_relu(self.fc(x.flatten(1)), self.negative_slope)
        return x.reshape(*lead, self.out_features)
