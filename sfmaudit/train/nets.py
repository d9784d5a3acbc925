"""VisibNet, CoarseNet, RefineNet and the conditional discriminator (Pittaluga et al. supp.).

U-Net: encoder CE256-256-256-512-512-512 (4×4 conv, stride 2, BN, ReLU), decoder
CD512-512-512-256-256-256 (nearest ×2 + 3×3 conv, BN, ReLU) with skip connections, then
C128-C64-C32-C3. Every net takes the raw `FeatureMap.channels()` layout and normalises it itself
(depth / mean valid depth, as SfM scale is arbitrary), so the exported graph does too.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from ..cascade import variant_key  # noqa: F401 (one rule for scanning and training)

ENCODER = (256, 256, 256, 512, 512, 512)
DECODER = (512, 512, 512, 256, 256, 256)
HEAD = (128, 64, 32)
SIZE_MULTIPLE = 2 ** len(ENCODER)
FILL_LEVELS = len(ENCODER)  # pull-push pyramid depth: 1/64 scale, as coarse as the encoder
FILL_CHANNELS = 4  # dense depth + dense colour
VISIB_KERNELS = (3, 7, 15)  # neighbourhoods of VisibNet's nearest-depth cues; 3: VisibSparse's
VISIB_TOLERANCE = 0.05  # VisibSparse's, where VisibNet's residual starts
VISIB_SHARPNESS = 10.0  # its logit slope: at 50 the residual never overturned a decision
ATTR_CHANNELS = {"z": 1, "D": 128, "C": 3}
VARIANTS = {"z": ("z",), "zC": ("z", "C"), "zD": ("z", "D"), "zDC": ("z", "D", "C")}
FULL = ("z", "D", "C")


def in_channels(attrs: tuple[str, ...]) -> int:
    """Channels of `FeatureMap.channels(attrs)`."""
    return sum(ATTR_CHANNELS[a] for a in attrs)


def scaled(channels: int, width: float) -> int:
    """Channels after the width multiplier (at least 4)."""
    return max(4, int(round(channels * width)))


def _act(leaky: bool) -> nn.Module:
    return nn.LeakyReLU(0.2) if leaky else nn.ReLU()


def down(cin: int, cout: int, leaky: bool, norm: bool = True) -> nn.Sequential:
    """CE: 4×4 conv, stride 2, BN, (leaky) ReLU."""
    bn = [nn.BatchNorm2d(cout)] if norm else []
    return nn.Sequential(nn.Conv2d(cin, cout, 4, 2, 1, bias=not norm), *bn, _act(leaky))


def conv(cin: int, cout: int, leaky: bool) -> nn.Sequential:
    """C: 3×3 conv, BN, (leaky) ReLU."""
    return nn.Sequential(
        nn.Conv2d(cin, cout, 3, 1, 1, bias=False), nn.BatchNorm2d(cout), _act(leaky)
    )


def normalise_depth(x: torch.Tensor) -> torch.Tensor:
    """Divide channel 0 (camera z, 0 = empty) by its per-sample mean over non-empty pixels."""
    z = x[:, :1]
    valid = (z > 0).to(z.dtype)
    mean = (z * valid).sum((2, 3), keepdim=True) / valid.sum((2, 3), keepdim=True).clamp_min(1)
    return torch.cat([z / mean.clamp_min(1e-6), x[:, 1:]], 1)


def pull_push(values: torch.Tensor, weight: torch.Tensor, levels: int) -> torch.Tensor:
    """Dense fill of sparse `values` (B, C, H, W) known where `weight` (B, 1, H, W) is 1.

    Gortler et al.'s pull-push: pool weighted sums to coarser levels (weights capped at 1), then
    blend each level's mean with the upsampled coarser fill by its weight. Every pixel gets the
    nearby points' average, a cheap in-graph stand-in for the interpolation baseline.
    """
    sums, weights = [values * weight], [weight]
    for _ in range(levels):
        w = F.avg_pool2d(weights[-1], 2) * 4
        sums.append(F.avg_pool2d(sums[-1], 2) * 4 / w.clamp_min(1.0))
        weights.append(w.clamp(max=1.0))
    fill = sums[-1] / weights[-1].clamp_min(1e-6)
    for total, w in zip(sums[-2::-1], weights[-2::-1], strict=True):
        up = F.interpolate(fill, scale_factor=2.0, mode="bilinear", align_corners=False)
        fill = total + (1 - w) * up  # `total` already holds w * mean
    return fill


def dense_inputs(depth: torch.Tensor, colour: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """(B, 4, H, W) pull-push fills of normalised depth and colour in [-1, 1] (0 if absent)."""
    colour = (colour + 1) / 2 * valid  # [0, 1] at points; absent colour (0) fills to grey
    filled = pull_push(torch.cat([depth, colour], 1), valid, FILL_LEVELS)
    return torch.cat([filled[:, :1], filled[:, 1:] * 2 - 1], 1)


def depth_ratios(depth: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """(B, len(VISIB_KERNELS), H, W) log(depth / nearest depth in each k×k window); 0 if empty.

    VisibSparse's cue (the kernel-3 ratio against its tolerance), at several scales.
    """
    far = torch.where(valid > 0, -depth, torch.full_like(depth, -1e4))  # empty: never nearest
    near = [-F.max_pool2d(far, k, 1, k // 2) for k in VISIB_KERNELS]
    safe = torch.where(valid > 0, depth, torch.ones_like(depth))
    return torch.cat([torch.log(safe / n.clamp_min(1e-6)) for n in near], 1) * valid


class UNet(nn.Module):
    """The paper's U-Net at a width multiplier; `out` is "tanh" (images) or "logit"."""

    def __init__(
        self, cin: int, cout: int, width: float = 1.0, leaky: bool = False, out: str = "tanh"
    ):
        super().__init__()
        enc = [scaled(c, width) for c in ENCODER]
        dec = [scaled(c, width) for c in DECODER]
        head = [scaled(c, width) for c in HEAD]
        pairs = zip([cin, *enc[:-1]], enc, strict=True)
        self.encoder = nn.ModuleList(down(a, b, leaky) for a, b in pairs)
        skips = [*enc[-2::-1], cin]  # the encoder output at each decoder resolution
        ups = [enc[-1]] + [d + s for d, s in zip(dec[:-1], skips[:-1], strict=True)]
        self.decoder = nn.ModuleList(conv(a, b, leaky) for a, b in zip(ups, dec, strict=True))
        self.head = nn.Sequential(
            *(conv(a, b, leaky) for a, b in zip([dec[-1] + cin, *head[:-1]], head, strict=True)),
            nn.Conv2d(head[-1], cout, 3, 1, 1),
        )
        self.out = out

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        feats = [x]
        for layer in self.encoder:
            feats.append(layer(feats[-1]))
        y = feats.pop()
        for layer in self.decoder:
            y = torch.cat(
                [layer(F.interpolate(y, scale_factor=2.0, mode="nearest")), feats.pop()], 1
            )
        y = self.head(y)
        return torch.tanh(y) if self.out == "tanh" else y


class InversionNet(nn.Module):
    """One of the three nets for a variant, or (`shared`) for all variants via presence flags.

    The shared net always sees the full 132-channel layout plus two flag planes (D, C present);
    an absent attribute's channels are zero, which no present value maps to at an empty pixel.
    """

    def __init__(
        self,
        net: str,
        attrs: tuple[str, ...],
        width: float = 1.0,
        shared: bool = False,
        fill: bool = False,
        embed: int = 0,
    ):
        super().__init__()
        self.net, self.attrs, self.width, self.shared = net, tuple(attrs), width, shared
        self.fill = fill  # add pull-push fills as input
        cin = in_channels(FULL) + 2 if shared else in_channels(self.attrs)
        cin += (3 if net == "refine" else 0) + (FILL_CHANNELS if fill else 0)
        if fill and net == "visib":
            cin += len(VISIB_KERNELS)
            # VisibSparse as a logit, sharp * (log(1 + tolerance) - kernel-3 ratio), learnable
            self.sharp = nn.Parameter(torch.tensor(VISIB_SHARPNESS))
            self.offset = nn.Parameter(torch.tensor(math.log1p(VISIB_TOLERANCE)))
        # A learned per-point code of the descriptor, pull-push filled like the colour, so
        # every pixel sees its neighbours' appearance, not 95 % zeros.
        self.embed = None
        if fill and embed and (shared or "D" in self.attrs):
            self.embed = nn.Sequential(nn.Conv2d(128, embed, 1), nn.ReLU())
            cin += embed
        # With fills, each net refines its baseline: VisibNet VisibSparse, CoarseNet the colour
        # fill, RefineNet the coarse image.
        self.residual = fill
        self.unet = UNet(
            cin,
            1 if net == "visib" else 3,
            width,
            leaky=net == "refine",
            out="logit" if net == "visib" or self.residual else "tanh",
        )
        if self.residual:  # zero last conv: training starts exactly at the baseline
            nn.init.zeros_(self.unet.head[-1].weight)
            nn.init.zeros_(self.unet.head[-1].bias)

    def forward(
        self,
        features: torch.Tensor,
        coarse: torch.Tensor | None = None,
        present: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """`features`: raw channels of `self.attrs` (shared: full layout + `present` (B, 2))."""
        x = normalise_depth(features)
        if self.shared:
            flags = present.to(x.dtype)[:, :, None, None]
            mask = torch.cat(
                [
                    torch.ones_like(flags[:, :1]),
                    flags[:, :1].expand(-1, 128, -1, -1),
                    flags[:, 1:].expand(-1, 3, -1, -1),
                ],
                1,
            )
            x = torch.cat([x * mask, flags.expand(-1, -1, *x.shape[2:])], 1)
        dense = None
        if self.fill:
            if self.shared or "C" in self.attrs:
                colour = x[:, 129:132] if self.shared else x[:, -3:]
            else:
                colour = torch.zeros_like(x[:, :1]).expand(-1, 3, -1, -1)
            valid = (x[:, :1] > 0).to(x.dtype)
            dense = dense_inputs(x[:, :1], colour, valid)
            if self.embed is not None:
                coded = valid * flags[:, :1] if self.shared else valid  # no descriptors: no code
                code = self.embed(x[:, 1:129]) * coded
                dense = torch.cat([dense, pull_push(code, coded, FILL_LEVELS)], 1)
            x = torch.cat([x, dense], 1)
        if self.net == "refine":
            x = torch.cat([x, coarse], 1)
        if self.fill and self.net == "visib":
            ratios = depth_ratios(x[:, :1], valid)
            y = self.unet(torch.cat([x, ratios], 1))
            return y + self.sharp * (self.offset - ratios[:, :1]) * valid
        y = self.unet(x)
        if self.residual:  # start from the colour fill (grey without colour) or coarse image
            base = (coarse if self.net == "refine" else dense[:, 1:4]).clamp(-0.99, 0.99)
            return torch.tanh(y + 0.5 * torch.log((1 + base) / (1 - base)))  # ONNX 17: no atanh
        return y


def expand_variant(
    features: torch.Tensor, attrs: tuple[str, ...]
) -> tuple[torch.Tensor, torch.Tensor]:
    """A variant's channels laid into the full layout (absent: zeros) and its presence flags."""
    b, _, h, w = features.shape
    parts, start = [], 0
    for a in FULL:
        n = ATTR_CHANNELS[a]
        if a in attrs:
            parts.append(features[:, start : start + n])
            start += n
        else:
            parts.append(features.new_zeros(b, n, h, w))
    flags = features.new_tensor([[float("D" in attrs), float("C" in attrs)]]).expand(b, 2)
    return torch.cat(parts, 1), flags


class Discriminator(nn.Module):
    """Conditional discriminator: (feature map, image) -> one real/fake logit per sample."""

    def __init__(self, cin: int, width: float = 1.0):
        super().__init__()
        chans = [scaled(c, width) for c in ENCODER]
        layers = [
            down(a, b, leaky=True, norm=i > 0)
            for i, (a, b) in enumerate(zip([cin + 3, *chans[:-1]], chans, strict=True))
        ]
        self.body = nn.Sequential(*layers, nn.Conv2d(chans[-1], 1, 1))

    def forward(self, features: torch.Tensor, image: torch.Tensor) -> torch.Tensor:
        x = normalise_depth(features)
        return self.body(torch.cat([x, image], 1)).mean((1, 2, 3))
