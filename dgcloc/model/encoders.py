"""PointResNet (spec §2.1): the position/colour encoders and the classifier trunk; the sum of
the encoder outputs and its per-point L2 normalisation (§2.2).

All convolutions are 1x1, i.e. per-point linear layers on packed (P, C) rows.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .segments import Segments, instance_norm


class ResBlock(nn.Module):
    """pre -> conv1 -> IN -> conv2 -> IN -> ReLU -> + block input (no activation in between)."""

    def __init__(self, width: int) -> None:
        super().__init__()
        self.pre = nn.Linear(width, width)
        self.conv1 = nn.Linear(width, width)
        self.conv2 = nn.Linear(width, width)

    def matmul_weights(self) -> tuple[Tensor, Tensor]:
        """The block's two effective (out, in) weights.

        pre and conv1 are consecutive linear maps and fuse exactly into one (formed in float32,
        so bf16 autocast rounds the fused weight once). Every bias here is constant per channel
        and feeds an InstanceNorm, which subtracts it again: they are exactly inert (in the
        reference too, where they get zero gradient), kept for checkpoint compatibility only.
        """
        with torch.autocast(self.pre.weight.device.type, enabled=False):
            return self.conv1.weight @ self.pre.weight, self.conv2.weight


class PointResNet(nn.Module):
    """Input linear layer (with bias, no norm) followed by residual blocks of fixed width."""

    def __init__(self, in_dim: int, width: int, blocks: int, eps: float) -> None:
        super().__init__()
        self.input = nn.Linear(in_dim, width)
        self.blocks = nn.ModuleList(ResBlock(width) for _ in range(blocks))
        self.eps = eps

    def forward(self, x: Tensor, segs: Segments) -> Tensor:
        return run_together([self], [x], segs)[0]


def run_together(
    nets: Sequence[PointResNet], inputs: Sequence[Tensor], segs: Segments
) -> list[Tensor]:
    """Run PointResNets of equal shape over the same point sets as one batched network.

    The position and colour encoders then cost one bmm and one instance norm per layer instead
    of two; each network's sets stay separate for the norm.
    """
    count = len(nets)
    x = torch.stack([net.input(inp).float() for net, inp in zip(nets, inputs, strict=True)])
    width = x.shape[2]
    sets = Segments(segs.lengths * count, x.device)
    eps = nets[0].eps

    def norm(y: Tensor) -> Tensor:
        return instance_norm(y.reshape(-1, width), sets, eps).view(x.shape)

    for blocks in zip(*(net.blocks for net in nets), strict=True):
        weights = [block.matmul_weights() for block in blocks]
        w1 = torch.stack([w for w, _ in weights]).transpose(1, 2)
        w2 = torch.stack([w for _, w in weights]).transpose(1, 2)
        y = norm(torch.bmm(norm(torch.bmm(x, w1)), w2))
        x = x + torch.relu(y)
    return list(x.unbind(0))


class EncoderSum(nn.Module):
    """f = F_b(b) + F_c(c): the local descriptor is the sum of the encoder outputs (one of them
    without colour). A module, so that forward hooks see the encoder outputs and their sum."""

    def forward(self, *encodings: Tensor) -> Tensor:
        total = encodings[0]
        for encoding in encodings[1:]:
            total = total + encoding
        return total


class L2Normalize(nn.Module):
    """Per-point L2 normalisation, x / max(‖x‖₂, eps) (spec §2.2)."""

    def __init__(self, eps: float) -> None:
        super().__init__()
        self.eps = eps

    def forward(self, x: Tensor) -> Tensor:
        return F.normalize(x, dim=1, eps=self.eps)
