"""A shared InversionNet fixed to one variant, with the work its absent inputs cost removed.

A shared net sees the full 132-channel layout plus presence flags; fixed to a variant, the
absent attributes' channels are zero and the flags constant. `Lean` computes the same function
as `export.Exported` without building that layout:

* the two convolutions that read the net's input (the first encoder layer and, through the
  skip, the head) run block by block over the channels that are present, a flag's constant
  plane becomes a one-channel convolution of ones (exact, borders included), and zero blocks
  are skipped;
* descriptors come as the points' rows (N, 128) and their pixels, not as 128 dense planes that
  are -1 on the ~92 % of pixels without a point: their share of those two convolutions is the
  constant -1's (folded into the plane of ones) plus a product over the points alone,
  scattered to the outputs each point reaches (`SparseConv`); the per-point code is one;
* each decoder layer (×2 nearest upsampling, then a 3×3 conv) runs as four 2×2 convs at the
  coarser resolution, one per output phase, interleaved (`Subpixel`): 16 multiply-adds where
  the upsampled conv spends 36, on the same sums.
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

CHANNEL_BLOCK = 16  # onnxruntime's NCHWc block on AVX-512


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
    """`conv` of a channel concatenation of `blocks`, as one conv over the blocks that vary.

    Constant planes fold into one plane of ones (Σ_k c_k conv(1, w_k), exact at the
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
        parts, start, planes = [], 0, None
        w = conv.weight.detach()
        for block in blocks:
            part = w[:, start : start + block.width]
            start += block.width
            if block.constant is None:
                parts.append(part)
            elif not block.zero:
                c = torch.tensor(block.constant, dtype=w.dtype)[None, :, None, None]
                one = (part * c).sum(1, keepdim=True)
                planes = one if planes is None else planes + one
        self.ones = planes is not None
        weight = torch.cat(parts + [planes] * self.ones, 1)
        # onnxruntime's blocked (NCHWc) convs take fewer than 16 input channels or a multiple
        # of 16; other counts fall back to a kernel 2-4x slower: pad with zero planes.
        cin, concatenated = weight.shape[1], len(parts) + self.ones > 1
        self.zeros = -cin % CHANNEL_BLOCK if concatenated and cin > CHANNEL_BLOCK else 0
        self.weight = nn.Parameter(F.pad(weight, (0, 0, 0, 0, 0, self.zeros)))

    def forward(self, inputs: list[torch.Tensor]) -> torch.Tensor:
        """`inputs`: the tensors of the non-constant blocks, in order."""
        like = inputs[0][:, :1]
        extra = [torch.ones_like(like)] * self.ones
        extra += [torch.zeros_like(like).expand(-1, self.zeros, -1, -1)] * (self.zeros > 0)
        x = torch.cat([*inputs, *extra], 1) if len(inputs) + len(extra) > 1 else inputs[0]
        return F.conv2d(x, self.weight, self.bias, self.stride, self.padding)


class ScatterAdd(torch.autograd.Function):
    """`data` with `updates` (M, C) added at rows `index` (M, 1), repeats summed (ScatterND)."""

    @staticmethod
    def forward(ctx, data: torch.Tensor, index: torch.Tensor, updates: torch.Tensor):
        return data.index_put((index[:, 0],), updates, accumulate=True)

    @staticmethod
    def symbolic(g, data, index, updates):
        return g.op("ScatterND", data, index, updates, reduction_s="add")


def scatter_rows(pairs: list[tuple[torch.Tensor, torch.Tensor]], size: int) -> torch.Tensor:
    """(1, C, size) sums of the (targets (M,), rows (M, C)) `pairs`; target `size` is dropped."""
    dense = pairs[0][1].new_zeros(size + 1, pairs[0][1].shape[1])
    for targets, rows in pairs:  # one scatter each: concatenating the rows costs more
        dense = ScatterAdd.apply(dense, targets[:, None], rows)
    return dense[:size].t()[None]


class SparseConv(nn.Module):
    """conv2d (no bias) of an input that is zero but at the pixels of a few points.

    A point at (y, x) reaches output (oy, ox) through tap (y + pad - stride·oy, ...), so its
    row times the taps' weights, added there, is its whole share; with stride 2 a point's row
    and column parity pick the 4 of the 16 taps that reach any output.
    """

    def __init__(self, weight: torch.Tensor, stride: int, padding: int):
        super().__init__()
        self.cout, _, self.k, _ = weight.shape
        self.stride, self.pad = stride, padding
        self.classes = []  # (row parity, column parity, (T,) row shifts, (T,) column shifts)
        weights = []
        for py in range(stride):
            for px in range(stride):
                taps = [
                    (ky, kx)
                    for ky in range(self.k)
                    for kx in range(self.k)
                    if (py + padding - ky) % stride == 0 and (px + padding - kx) % stride == 0
                ]
                shift = torch.tensor([[padding - ky, padding - kx] for ky, kx in taps])
                self.classes.append((py, px, shift[:, 0], shift[:, 1]))
                weights.append(torch.cat([weight[:, :, ky, kx] for ky, kx in taps]).t())
        self.weights = nn.ParameterList(nn.Parameter(w.contiguous()) for w in weights)

    def forward(self, values: torch.Tensor, pixels: torch.Tensor, h, w) -> torch.Tensor:
        """(1, cout, H', W') from `values` (N, C) at flat `pixels` (N,) of an h×w input."""
        s, p, k = self.stride, self.pad, self.k
        ho, wo = (h + 2 * p - k) // s + 1, (w + 2 * p - k) // s + 1
        rows, cols = pixels // w, pixels % w
        pairs = []
        for (py, px, dy, dx), weight in zip(self.classes, self.weights, strict=True):
            r, c, v = rows, cols, values
            if s > 1:  # every shift below is then a multiple of the stride
                pick = torch.nonzero((rows % s == py) & (cols % s == px)).reshape(-1)
                r, c, v = rows[pick], cols[pick], values[pick]
            oy, ox = (r[:, None] + dy) // s, (c[:, None] + dx) // s  # (n, T)
            inside = (oy >= 0) & (oy < ho) & (ox >= 0) & (ox < wo)
            targets = torch.where(inside, oy * wo + ox, ho * wo).reshape(-1)
            pairs.append((targets, (v @ weight).reshape(-1, self.cout)))  # both point-major
        return scatter_rows(pairs, ho * wo).reshape(1, self.cout, ho, wo)


class PaddedConv(torch.autograd.Function):
    """conv2d of `x` zero-padded by (top, left, bottom, right): one ONNX Conv, its pads."""

    @staticmethod
    def forward(ctx, x, weight, bias, pads: tuple[int, int, int, int]):
        top, left, bottom, right = pads
        return F.conv2d(F.pad(x, (left, right, top, bottom)), weight, bias)

    @staticmethod
    def symbolic(g, x, weight, bias, pads):
        k = weight.type().sizes()[2:]
        return g.op("Conv", x, weight, bias, pads_i=list(pads), kernel_shape_i=k)


class DepthToSpace(torch.autograd.Function):
    """(N, 4C, H, W) -> (N, C, 2H, 2W), channel group 2a + b to pixel (2i + a, 2j + b)."""

    @staticmethod
    def forward(ctx, x: torch.Tensor) -> torch.Tensor:
        n, c4, h, w = x.shape
        y = x.reshape(n, 2, 2, c4 // 4, h, w).permute(0, 3, 4, 1, 5, 2)
        return y.reshape(n, c4 // 4, 2 * h, 2 * w)

    @staticmethod
    def symbolic(g, x):
        return g.op("DepthToSpace", x, blocksize_i=2, mode_s="DCR")


def _phases(w: torch.Tensor, axis: int) -> tuple[torch.Tensor, torch.Tensor]:
    """A 3-tap axis of a conv after ×2 nearest upsampling, as two 2-tap kernels on the input.

    Output 2i reads upsampled rows 2i-1, 2i, 2i+1, i.e. input rows i-1, i, i; output 2i+1
    reads input rows i, i, i+1. Taps on the same input row add up.
    """
    w0, w1, w2 = (w.narrow(axis, i, 1) for i in range(3))
    return torch.cat([w0, w1 + w2], axis), torch.cat([w0 + w1, w2], axis)


class Subpixel(nn.Module):
    """A decoder layer (3×3 conv, BN, activation) of x upsampled ×2 (nearest), at x's size."""

    def __init__(self, layer: nn.Sequential):
        super().__init__()
        conv, bn, self.act = layer
        scale = bn.weight.detach() / torch.sqrt(bn.running_var + bn.eps)
        self.weight = nn.Parameter(conv.weight.detach() * scale[:, None, None, None])
        self.bias = nn.Parameter(bn.bias.detach() - bn.running_mean * scale)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        outs = []
        for a, rows in enumerate(_phases(self.weight, 2)):
            for b, kernel in enumerate(_phases(rows, 3)):
                # phase (a, b) reads input rows i-1+a, i+a and columns j-1+b, j+b
                pads = (1 - a, 1 - b, a, b)
                outs.append(self.act(PaddedConv.apply(x, kernel, self.bias, pads)))
        return DepthToSpace.apply(torch.cat(outs, 1))


class Lean(nn.Module):
    """(features[, descriptors, pixels][, coarse]) -> out of a shared net fixed to `attrs`.

    The same function as `Exported`'s on the dense layout. With descriptors, `features` holds
    the variant's other channels (z[, C]), `descriptors` (N, 128) the points' rows in the
    dense layout's scaling and `pixels` (N,) their row-major index in features' frame.
    `read`: the input's layout, default `attrs`; ("z",) reads channel 0 of any input (FromDepth).
    """

    def __init__(self, model: InversionNet, attrs: tuple[str, ...], read: tuple[str, ...] = ()):
        super().__init__()
        if not model.shared or not model.fill:
            raise ValueError("Lean takes a shared net with fills")
        self.model, self.attrs = model, tuple(attrs)
        self.has_d, self.has_c = "D" in self.attrs, "C" in self.attrs
        self.any_channels = tuple(read) == ("z",)  # FromDepth's contract: channel 0 of any
        self.read = tuple(a for a in (tuple(read) or self.attrs) if a != "D")
        blocks = self._blocks()
        unet = model.unet
        first, head = unet.encoder[0][0], unet.head[0][0]
        dec = unet.decoder[-1][0].out_channels
        self.first = BlockConv(first, blocks)
        self.head = BlockConv(head, [Block(dec), *blocks])
        if self.has_d:  # the descriptors' planes are channels 1-128 of the net's input
            self.first_d = SparseConv(first.weight.detach()[:, 1:129], 2, 1)
            self.head_d = SparseConv(head.weight.detach()[:, dec + 1 : dec + 129], 1, 1)
        self.decoder = nn.ModuleList(Subpixel(layer) for layer in unet.decoder)

    @property
    def input_names(self) -> list[str]:
        """The graph's inputs, in `forward`'s order."""
        return [
            "features",
            *("descriptors", "pixels") * self.has_d,
            *("coarse",) * (self.model.net == "refine"),
        ]

    def _blocks(self) -> list[Block]:
        """The shared net's input channels for this variant, in its order."""
        m, absent = self.model, (0.0,)
        blocks = [
            Block(1),  # normalised depth
            # A point's descriptor is its row + 1 over a plane of -1 (empty): SparseConv
            # adds the rows, the plane is constant.
            Block(128, (-1.0 if self.has_d else 0.0,) * 128),
            Block(3) if self.has_c else Block(3, absent * 3),
            Block(2, (float(self.has_d), float(self.has_c))),  # presence flags
            Block(FILL_CHANNELS),
        ]
        if m.embed is not None:
            width = m.embed[0].out_channels
            blocks.append(Block(width) if self.has_d else Block(width, absent * width))
        blocks += [Block(3)] * (m.net in ("refine", "visib"))  # coarse image / depth ratios
        return blocks

    def _code(self, descriptors: torch.Tensor, pixels: torch.Tensor, like: torch.Tensor):
        """The per-point code (embed) of the descriptors, as planes the size of `like`."""
        conv = self.model.embed[0]
        code = self.model.embed[1:](descriptors @ conv.weight[:, :, 0, 0].t() + conv.bias)
        _, _, h, w = like.shape
        return scatter_rows([(pixels, code)], h * w).reshape(1, -1, h, w)

    def _inputs(self, features, descriptors, pixels, coarse) -> list[torch.Tensor]:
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
        out = [depth, *([at["C"]] if self.has_c else [])]
        out.append(dense_inputs(depth, colour, valid))
        if m.embed is not None and self.has_d:
            code = self._code(descriptors, pixels, depth) * valid
            out.append(pull_push(code, valid, FILL_LEVELS))
        if m.net == "refine":
            out.append(coarse)
        if m.net == "visib":
            out.append(depth_ratios(depth, valid))
        return out

    def forward(self, features: torch.Tensor, *rest: torch.Tensor) -> torch.Tensor:
        """Inputs as `input_names` lists them."""
        m, unet = self.model, self.model.unet
        descriptors, pixels = rest[:2] if self.has_d else (None, None)
        coarse = rest[-1] if m.net == "refine" else None
        inputs = self._inputs(features, descriptors, pixels, coarse)
        first = self.first(inputs)
        if self.has_d:
            _, _, h, w = features.shape
            first = first + self.first_d(descriptors + 1, pixels, h, w)
        feats = [unet.encoder[0][1:](first)]
        for layer in unet.encoder[1:]:
            feats.append(layer(feats[-1]))
        y = feats.pop()
        for layer in self.decoder[:-1]:
            y = torch.cat([layer(y), feats.pop()], 1)
        head = self.head([self.decoder[-1](y), *inputs])
        if self.has_d:
            head = head + self.head_d(descriptors + 1, pixels, h, w)
        y = unet.head[1:](unet.head[0][1:](head))
        depth = inputs[0]
        if m.net == "visib":
            valid = (depth > 0).to(depth.dtype)
            return y + m.sharp * (m.offset - inputs[-1][:, :1]) * valid
        dense = inputs[1 + self.has_c]
        base = (coarse if m.net == "refine" else dense[:, 1:4]).clamp(-0.99, 0.99)
        return torch.tanh(y + 0.5 * torch.log((1 + base) / (1 - base)))
