"""A shared InversionNet fixed to one variant, with the work its absent inputs cost removed.

A shared net sees the full 132-channel layout plus presence flags; fixed to a variant, the
absent attributes' channels are zero and the flags constant. `Lean` computes the same function
as `export.Exported` without building that layout: the two convolutions that read the net's
input (the first encoder layer and, through the skip, the head) run block by block over the
channels that are present, a flag's constant plane becomes a one-channel convolution of ones
(exact, borders included), and zero blocks are skipped. At 192x256 this removes 131 of the z
variant's 154 input channels and, for every variant, the copies that laid out the full input.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from .nets import (
    ATTR_CHANNELS,
    FILL_CHANNELS,
    FILL_LEVELS,
    FULL,
    InversionNet,
    dense_inputs,
    depth_ratios,
    pull_push,
)


@dataclass(frozen=True)
class Block:
    """`width` input channels of a conv: the input's (`constant` None), constant planes, zeros."""

    width: int
    constant: tuple[float, ...] | None = None

    @property
    def zero(self) -> bool:
        """Whether the block contributes nothing."""
        return self.constant is not None and not any(self.constant)


class BlockConv(nn.Module):
    """`conv` of a channel concatenation of `blocks`, summed block by block.

    Constant planes fold into one conv of a plane of ones (Σ_k c_k conv(1, w_k), exact at the
    zero-padded borders too); zero blocks are skipped. Weights are sliced once, here.
    """

    def __init__(self, conv: nn.Conv2d, blocks: list[Block]):
        super().__init__()
        if sum(b.width for b in blocks) != conv.in_channels:
            raise ValueError(
                f"blocks hold {sum(b.width for b in blocks)} channels, the conv "
                f"reads {conv.in_channels}"
            )
        self.stride, self.padding = conv.stride, conv.padding
        self.bias = None if conv.bias is None else nn.Parameter(conv.bias.detach().clone())
        self.kinds: list[str] = []
        weights, start, planes = [], 0, None
        w = conv.weight.detach()
        for block in blocks:
            part = w[:, start : start + block.width]
            start += block.width
            if block.constant is None:
                weights.append(part.clone())
                self.kinds.append("input")
            elif not block.zero:
                c = torch.tensor(block.constant, dtype=w.dtype)[None, :, None, None]
                one = (part * c).sum(1, keepdim=True)
                planes = one if planes is None else planes + one
        if planes is not None:
            weights.append(planes)
            self.kinds.append("ones")
        self.weights = nn.ParameterList(nn.Parameter(x) for x in weights)

    def forward(self, inputs: list[torch.Tensor]) -> torch.Tensor:
        """`inputs`: the tensors of the non-constant blocks, in order."""
        tensors = iter(inputs)
        ones = torch.ones_like(inputs[0][:, :1])
        out = None
        for kind, w in zip(self.kinds, self.weights, strict=True):
            x = next(tensors) if kind == "input" else ones
            y = F.conv2d(x, w, None, self.stride, self.padding)
            out = y if out is None else out + y
        return out if self.bias is None else out + self.bias[None, :, None, None]


def upsample(y: torch.Tensor) -> torch.Tensor:
    """The U-Net decoder's ×2 nearest upsampling."""
    return F.interpolate(y, scale_factor=2.0, mode="nearest")


class Lean(nn.Module):
    """(features[, coarse]) -> out of a shared net fixed to `attrs`; equals `Exported`'s.

    `read`: the input's layout, default `attrs`; ("z",) reads channel 0 of any input (FromDepth).
    """

    def __init__(self, model: InversionNet, attrs: tuple[str, ...], read: tuple[str, ...] = ()):
        super().__init__()
        if not model.shared or not model.fill:
            raise ValueError("Lean takes a shared net with fills")
        self.model, self.attrs = model, tuple(attrs)
        self.read = tuple(read) or self.attrs
        self.has_d, self.has_c = "D" in self.attrs, "C" in self.attrs
        blocks = self._blocks()
        unet = model.unet
        self.first = BlockConv(unet.encoder[0][0], blocks)
        dec = unet.decoder[-1][0].out_channels
        self.head = BlockConv(unet.head[0][0], [Block(dec), *blocks])

    def _blocks(self) -> list[Block]:
        """The shared net's input channels for this variant, in its order."""
        m, absent = self.model, (0.0,)
        blocks = [
            Block(1),  # normalised depth
            Block(128) if self.has_d else Block(128, absent * 128),
            Block(3) if self.has_c else Block(3, absent * 3),
            Block(2, (float(self.has_d), float(self.has_c))),  # presence flags
            Block(FILL_CHANNELS),
        ]
        if m.embed is not None:
            width = m.embed[0].out_channels
            blocks.append(Block(width) if self.has_d else Block(width, absent * width))
        blocks += [Block(3)] * (m.net in ("refine", "visib"))  # coarse image / depth ratios
        return blocks

    def _inputs(self, features: torch.Tensor, coarse: torch.Tensor | None) -> list[torch.Tensor]:
        """The tensors of the non-constant input blocks, in order."""
        m, at, start = self.model, {}, 0
        for a in FULL:
            if a in self.read:
                at[a] = features[:, start : start + ATTR_CHANNELS[a]]
                start += ATTR_CHANNELS[a]
        z = at["z"]
        valid = (z > 0).to(z.dtype)
        mean = (z * valid).sum((2, 3), keepdim=True) / valid.sum((2, 3), keepdim=True).clamp_min(1)
        depth = z / mean.clamp_min(1e-6)
        colour = at["C"] if self.has_c else torch.zeros_like(depth).expand(-1, 3, -1, -1)
        out = [depth, *([at["D"]] if self.has_d else []), *([at["C"]] if self.has_c else [])]
        out.append(dense_inputs(depth, colour, valid))
        if m.embed is not None and self.has_d:
            out.append(pull_push(m.embed(at["D"]) * valid, valid, FILL_LEVELS))
        if m.net == "refine":
            out.append(coarse)
        if m.net == "visib":
            out.append(depth_ratios(depth, valid))
        return out

    def forward(self, features: torch.Tensor, coarse: torch.Tensor | None = None):
        m, unet = self.model, self.model.unet
        inputs = self._inputs(features, coarse)
        feats = [unet.encoder[0][1:](self.first(inputs))]
        for layer in unet.encoder[1:]:
            feats.append(layer(feats[-1]))
        y = feats.pop()
        for layer in unet.decoder[:-1]:
            y = torch.cat([layer(upsample(y)), feats.pop()], 1)
        y = unet.decoder[-1](upsample(y))
        y = unet.head[1:](unet.head[0][1:](self.head([y, *inputs])))
        depth = inputs[0]
        if m.net == "visib":
            valid = (depth > 0).to(depth.dtype)
            return y + m.sharp * (m.offset - inputs[-1][:, :1]) * valid
        dense = inputs[1 + self.has_d + self.has_c]
        base = (coarse if m.net == "refine" else dense[:, 1:4]).clamp(-0.99, 0.99)
        return torch.tanh(y + 0.5 * torch.log((1 + base) / (1 - base)))
