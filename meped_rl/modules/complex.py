"""Complex-valued dense layers in real arithmetic (SPEC §2, the complex MLP of Fig. 3.7/3.8).

A complex feature vector is stored as ``(..., F, 2)`` real, the last dim (real, imag), the same layout
as the oscillator state, so the harmonics z_k feed the first layer as they are. Inside the MLP the
features travel in the flat layout ``(..., 2F)`` = [Re, Im] (:meth:`ComplexMLP.forward_flat`): each
layer is one real matmul with the block weight and the activations run on contiguous memory (the
interleaved pairs cost a strided, 2-wide loop per element in compiled kernels). No complex dtype is
used anywhere: ONNX and most embedded runtimes have none, and TorchScript / ``torch.export`` handle
the real form directly.

**[choose] activation: split tanh**, ``tanh(Re h) + i tanh(Im h)`` (``"split_tanh"``, default).
A hidden unit sees a rotating mix of harmonics plus a constant offset from the encoders' embeddings;
a smooth saturating activation turns that offset into a gain on the rotating part, which is how the
motion embedding modulates amplitude and shape, and it is bounded and smooth for DDPG's gradients.
modReLU (``ReLU(|h| + b) h / |h|``) keeps the phase but has a kink at ``|h| = -b``, a singular
direction at h = 0 and dead units; split ReLU is exportable and cheap but piecewise linear, so
modulation by the embedding is coarse. Both are kept (``"modrelu"``, ``"split_relu"``) and compared
by ``benchmarks/pretrain_speed.py``: on Experiment 9 all three reach a held-out normalised trajectory
MSE of 1–3e-4 (split_tanh 3.2e-4, split_relu 1.9e-4, modReLU 1.3e-4) with omega_0 within 0.2 %, so
the choice rests on smoothness, boundedness and cost (modReLU was the slowest to train, ~5–10x).
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

ACTIVATIONS: tuple[str, ...] = ("split_tanh", "split_relu", "modrelu")


class ComplexLinear(nn.Module):
    """y = W x + b with complex W = W_r + i W_i, b = b_r + i b_i, on ``(..., in, 2)`` -> ``(..., out, 2)``.

    Re y = W_r x_r - W_i x_i + b_r,  Im y = W_i x_r + W_r x_i + b_i, computed as one real matmul
    with the block matrix [[W_r, -W_i], [W_i, W_r]]. Weights start uniform in +-1/sqrt(2 in) (real
    and imaginary parts each), so Var(Re y) is about 1/3 of Var(x), as ``nn.Linear``'s default.
    """

    def __init__(self, in_features: int, out_features: int, bias: bool = True):
        super().__init__()
        if in_features < 1 or out_features < 1:
            raise ValueError(f"in_features and out_features must be >= 1, got {in_features}, {out_features}")
        self.in_features = in_features
        self.out_features = out_features
        bound = 1.0 / math.sqrt(2 * in_features)
        self.weight_real = nn.Parameter(torch.empty(out_features, in_features).uniform_(-bound, bound))
        self.weight_imag = nn.Parameter(torch.empty(out_features, in_features).uniform_(-bound, bound))
        if bias:
            self.bias_real = nn.Parameter(torch.empty(out_features).uniform_(-bound, bound))
            self.bias_imag = nn.Parameter(torch.empty(out_features).uniform_(-bound, bound))
        else:
            self.register_parameter("bias_real", None)
            self.register_parameter("bias_imag", None)

    def extra_repr(self) -> str:
        return f"in_features={self.in_features}, out_features={self.out_features}, bias={self.bias_real is not None}"

    def forward_flat(self, flat: Tensor) -> Tensor:
        """The layer on the flat layout ``(..., 2 in)`` = [Re x, Im x] -> ``(..., 2 out)`` = [Re y, Im y]."""
        wr, wi = self.weight_real, self.weight_imag
        block = torch.cat((torch.cat((wr, -wi), 1), torch.cat((wi, wr), 1)), 0)
        bias = None
        if self.bias_real is not None and self.bias_imag is not None:
            bias = torch.cat((self.bias_real, self.bias_imag))
        return nn.functional.linear(flat, block, bias)

    def forward(self, x: Tensor) -> Tensor:
        y = self.forward_flat(torch.cat((x[..., 0], x[..., 1]), dim=-1))
        return torch.stack((y[..., : self.out_features], y[..., self.out_features :]), dim=-1)


class ComplexActivation(nn.Module):
    """Complex activation on ``(..., F, 2)``: ``"split_tanh"``, ``"split_relu"`` or ``"modrelu"``.

    modReLU carries one learnable bias per feature (started at 0) and uses
    ``h / sqrt(|h|^2 + eps)`` for the phase, finite at h = 0.
    """

    def __init__(self, kind: str, features: int, eps: float = 1e-6):
        super().__init__()
        if kind not in ACTIVATIONS:
            raise ValueError(f"activation must be one of {ACTIVATIONS}, got {kind!r}")
        self.kind = kind
        self.eps = eps
        self.modrelu_bias = nn.Parameter(torch.zeros(features)) if kind == "modrelu" else None

    def extra_repr(self) -> str:
        return self.kind

    def forward(self, h: Tensor) -> Tensor:
        if self.kind == "split_tanh":
            return torch.tanh(h)
        if self.kind == "split_relu":
            return torch.relu(h)
        bias = self.modrelu_bias
        assert bias is not None
        norm = torch.sqrt((h * h).sum(-1, keepdim=True) + self.eps)
        return torch.relu(norm + bias.unsqueeze(-1)) * h / norm

    def forward_flat(self, flat: Tensor) -> Tensor:
        """The activation on the flat layout ``(..., 2 F)`` = [Re h, Im h]."""
        if self.kind != "modrelu":
            return self.forward(flat)  # split activations act on every real number alike
        bias = self.modrelu_bias
        assert bias is not None
        re, im = flat.chunk(2, dim=-1)
        norm = torch.sqrt(re * re + im * im + self.eps)
        gain = torch.relu(norm + bias) / norm
        return flat * torch.cat((gain, gain), dim=-1)


class ComplexMLP(nn.Module):
    """Complex dense layers ``in -> hidden... -> out`` with an activation after every hidden layer.

    Input and output are ``(..., F, 2)``; the last layer is linear (its real part is the joint
    activation, SPEC §2).
    """

    def __init__(self, in_features: int, hidden: list[int], out_features: int, activation: str = "split_tanh"):
        super().__init__()
        sizes = [in_features, *hidden, out_features]
        layers: list[nn.Module] = []
        for i, (a, b) in enumerate(zip(sizes[:-1], sizes[1:], strict=True)):
            layers.append(ComplexLinear(a, b))
            if i < len(sizes) - 2:
                layers.append(ComplexActivation(activation, b))
        self.layers = nn.Sequential(*layers)
        self.in_features = in_features
        self.out_features = out_features

    def forward_flat(self, flat: Tensor) -> Tensor:
        """The MLP on the flat layout ``(..., 2 in)`` = [Re x, Im x] -> ``(..., 2 out)`` = [Re y, Im y]: one
        real matmul a layer and the activations on contiguous halves, no reshuffling between layers."""
        for layer in self.layers:
            flat = layer.forward_flat(flat)
        return flat

    def forward(self, x: Tensor) -> Tensor:
        y = self.forward_flat(torch.cat((x[..., 0], x[..., 1]), dim=-1))
        return torch.stack((y[..., : self.out_features], y[..., self.out_features :]), dim=-1)

    def real(self, x: Tensor) -> Tensor:
        """Re of :meth:`forward` ``(..., out)``, without building the imaginary half's layout."""
        return self.forward_flat(torch.cat((x[..., 0], x[..., 1]), dim=-1))[..., : self.out_features]
