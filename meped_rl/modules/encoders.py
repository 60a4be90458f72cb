"""The DNN-CPG's encoders (SPEC §2, report sec. 3.2.3, Fig. 3.8).

- :class:`MotionEncoder`: motion state (the command [v_forward, yaw_rate]) -> (omega_0, mu) for the CPG and
  an embedding for the complex MLP (the "pedunculopontine nucleus").
- :class:`RobotStateEncoder`: proprioception (joint angles, their change since the last step,
  orientation, angular velocity, linear acceleration) -> embedding (the "proprioceptive pathway").
- :class:`VisionEncoder`: a small CNN on the onboard camera -> embedding (the "visual pathway").

All take any leading batch shape. Inputs are divided by a fixed per-feature ``input_scale`` (a
buffer saved with the weights) so that, e.g., a desired velocity of 0.05 m/s reaches the first layer
as 0.5.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import Tensor, nn


def mlp(in_features: int, hidden: Sequence[int], out_features: int) -> nn.Sequential:
    """Dense ELU network ``in -> hidden... -> out`` (linear output)."""
    sizes = [in_features, *hidden]
    layers: list[nn.Module] = []
    for a, b in zip(sizes[:-1], sizes[1:], strict=True):
        layers += [nn.Linear(a, b), nn.ELU()]
    layers.append(nn.Linear(sizes[-1], out_features))
    return nn.Sequential(*layers)


def _scale_buffer(scale: Sequence[float] | None, features: int, name: str) -> Tensor:
    if scale is None:
        return torch.ones(features)
    t = torch.as_tensor(list(scale), dtype=torch.float32)
    if t.shape != (features,) or not bool(torch.isfinite(t).all()) or not bool((t > 0).all()):
        raise ValueError(f"{name} must be {features} finite positive numbers, got {list(scale)}")
    return t


class MotionEncoder(nn.Module):
    """Motion state ``(..., in)`` -> ``omega0 (..., 1)``, ``mu (..., 1)``, ``embedding (..., E)``.

    omega_0 and mu come out of sigmoids mapped onto ``omega_range`` and ``mu_range``, so both are > 0
    and bounded whatever the input (the CPG never sees a non-physical parameter).
    """

    def __init__(
        self,
        in_features: int = 4,
        hidden: Sequence[int] = (64, 64),
        embedding: int = 16,
        omega_range: Sequence[float] = (1.0, 20.0),
        mu_range: Sequence[float] = (0.1, 5.0),
        input_scale: Sequence[float] | None = None,
    ):
        super().__init__()
        for name, rng in (("omega_range", omega_range), ("mu_range", mu_range)):
            if len(rng) != 2 or not 0 < rng[0] < rng[1] < float("inf"):
                raise ValueError(f"{name} must be (low, high) with 0 < low < high, got {tuple(rng)}")
        self.embedding_size = int(embedding)
        sizes = [in_features, *hidden]
        layers: list[nn.Module] = []
        for a, b in zip(sizes[:-1], sizes[1:], strict=True):
            layers += [nn.Linear(a, b), nn.ELU()]
        self.trunk = nn.Sequential(*layers)
        self.head = nn.Linear(sizes[-1], 2 + self.embedding_size)
        self.register_buffer("input_scale", _scale_buffer(input_scale, in_features, "motion input_scale"))
        self.register_buffer("low", torch.tensor([omega_range[0], mu_range[0]], dtype=torch.float32))
        self.register_buffer("span", torch.tensor([omega_range[1] - omega_range[0], mu_range[1] - mu_range[0]]))

    def forward(self, motion_state: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        out = self.head(self.trunk(motion_state / self.input_scale))
        params = self.low + self.span * torch.sigmoid(out[..., :2])
        return params[..., 0:1], params[..., 1:2], out[..., 2:]


class RobotStateEncoder(nn.Module):
    """Robot state ``(..., in)`` -> embedding ``(..., E)``.

    **[choose]** the output layer starts at zero: a freshly built or supervised-pre-trained DNN-CPG
    ignores proprioception until RL teaches it to use it (pre-training feeds states that carry no
    information about the target, see ``meped_rl.training.pretrain``).
    """

    def __init__(
        self,
        in_features: int = 26,
        hidden: Sequence[int] = (64,),
        embedding: int = 16,
        input_scale: Sequence[float] | None = None,
    ):
        super().__init__()
        self.net = mlp(in_features, hidden, embedding)
        last = self.net[-1]
        assert isinstance(last, nn.Linear)
        nn.init.zeros_(last.weight)
        nn.init.zeros_(last.bias)
        self.register_buffer("input_scale", _scale_buffer(input_scale, in_features, "robot input_scale"))

    def forward(self, robot_state: Tensor) -> Tensor:
        return self.net(robot_state / self.input_scale)


class SpatialSoftmax(nn.Module):
    """Feature maps ``(N, C, H, W)`` -> ``(N, 3 C)``: per channel the expected image position ``(x, y)`` under
    the softmax of the map over its pixels (Levine et al. 2016, "End-to-end training of deep visuomotor
    policies") and the log of the mean of exp(map) over the pixels (how strongly the channel fires anywhere).

    ``x`` runs from -1 (the left edge) to +1 (the right edge), ``y`` from -1 (top) to +1
    (bottom), at the pixel centres ``(2 j + 1) / W - 1``: a map with all its mass on pixel ``(i, j)`` gives
    exactly that pixel's centre, so the position of what a channel detects survives the pooling.
    """

    def forward(self, maps: Tensor) -> Tensor:
        n, c, h, w = maps.shape
        flat = maps.reshape(n, c, h * w)
        weights = torch.softmax(flat, dim=-1).reshape(n, c, h, w)
        xs = (2.0 * torch.arange(w, dtype=maps.dtype, device=maps.device) + 1.0) / w - 1.0
        ys = (2.0 * torch.arange(h, dtype=maps.dtype, device=maps.device) + 1.0) / h - 1.0
        x = (weights.sum(dim=2) * xs).sum(dim=-1)
        y = (weights.sum(dim=3) * ys).sum(dim=-1)
        strength = torch.logsumexp(flat, dim=-1) - math.log(h * w)
        return torch.cat((x, y, strength), dim=-1)


POOLINGS = ("average", "spatial_softmax")


class VisionEncoder(nn.Module):
    """Camera image ``(..., C, H, W)`` (float, 0..1, TorchRL's ``ToTensorImage`` layout) -> ``(..., E)``.

    Three stride-2 convolutions (16, 32, 32 channels, ELU), a pooling and a linear layer: small enough for
    the 64x64-ish images of the onboard camera at the control rate.

    ``pooling``: ``"average"`` (the default, global average pooling: what the DNN-CPG's checkpoints hold) or
    ``"spatial_softmax"`` (:class:`SpatialSoftmax`: the expected position and strength of each channel,
    for the object search, which needs *where* the object is -- an average over the image keeps only
    whether). **[choose]** spatial softmax over CoordConv: it hands the linear layer each channel's image
    position directly (96 numbers for 32 channels), where coordinate channels would still have to be
    decoded from an average.
    """

    def __init__(self, in_channels: int = 3, embedding: int = 16, pooling: str = "average"):
        super().__init__()
        if pooling not in POOLINGS:
            raise ValueError(f"VisionEncoder pooling must be one of {POOLINGS}, got {pooling!r}")
        self.in_channels = int(in_channels)
        self.pooling = pooling
        head: list[nn.Module] = ([nn.AdaptiveAvgPool2d(1), nn.Flatten(), nn.Linear(32, embedding)]
                                 if pooling == "average" else [SpatialSoftmax(), nn.Linear(3 * 32, embedding)])
        self.net = nn.Sequential(
            nn.Conv2d(in_channels, 16, 5, stride=2, padding=2),
            nn.ELU(),
            nn.Conv2d(16, 32, 3, stride=2, padding=1),
            nn.ELU(),
            nn.Conv2d(32, 32, 3, stride=2, padding=1),
            nn.ELU(),
            *head,
        )

    def forward(self, pixels: Tensor) -> Tensor:
        lead = pixels.shape[:-3]
        flat = pixels.reshape([-1] + list(pixels.shape[-3:]))
        out = self.net(flat)
        return out.reshape(list(lead) + [out.shape[-1]])
