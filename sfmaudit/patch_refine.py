"""A cascade that reads patches: the patch RefineNet over a patch attack's blend.

`patches zD+G` (and `+K`) blend decoded patches over the cascade's image by a fixed rule. The
patch RefineNet (`models/patch_refine.onnx`, trained by `sfmaudit.train.patch_refine`) sees
the cascade image, the patches' mean and coverage, whether colour and true shapes are there,
and the colourless cascade's image (a subset attack's, so that reading colour too need never
lose to it), and predicts the photo as a residual over that blend. It runs at its training
resolution (short side `size`); its correction is upsampled onto the full-size blend, so the
patches' detail at the report's size is kept.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from .errors import InputError
from .models import default_models_dir, file_and_sha, manifest_object, verified_session
from .patches import PRIOR, Pasted, PatchAttack, blend, cascade_names

PATCH_REFINE_KEY = "patch_refine"
CHANNELS = 12  # base RGB, patch mean RGB, coverage, colour shipped, shapes true, subset RGB


@dataclass(frozen=True)
class PatchRefineEntry:
    """The manifest's "patch_refine" object."""

    path: Path
    sha256: str
    size: int  # short side it was trained at and runs at
    size_multiple: int
    meta: dict = field(default_factory=dict, compare=False, hash=False)

    def describe(self) -> dict:
        """Facts for the report."""
        keys = ("training", "validation", "parity_max_abs_diff")
        facts = {"file": self.path.name, "sha256": self.sha256, "size": self.size}
        return facts | {k: self.meta[k] for k in keys if k in self.meta}


def load_patch_refine_entry(models_dir: Path | None = None) -> PatchRefineEntry | None:
    """The validated "patch_refine" entry; None when the net is not installed."""
    manifest, raw, _ = manifest_object(models_dir, PATCH_REFINE_KEY)
    if raw is None:
        return None
    path, sha = file_and_sha(raw, PATCH_REFINE_KEY, manifest)
    size, multiple = raw.get("size"), raw.get("size_multiple")
    if not isinstance(size, int) or not isinstance(multiple, int) or size < 16 or multiple < 1:
        raise InputError(manifest, '"patch_refine" needs integer "size" and "size_multiple"')
    return PatchRefineEntry(path, sha, size, multiple, dict(raw))


class PatchRefiner:
    """The patch RefineNet in one onnxruntime session, checked against its sha256."""

    def __init__(self, entry: PatchRefineEntry, threads: int = 1):
        self.entry = entry
        self.session = verified_session(entry.path, entry.sha256, threads, "patch refine model")
        inputs, outputs = self.session.get_inputs(), self.session.get_outputs()
        shapes = [i.shape for i in inputs] + [o.shape for o in outputs]
        if (
            [i.name for i in inputs] != ["x"]
            or len(outputs) != 1
            or any(len(s) != 4 for s in shapes)
            or shapes[0][1] != CHANNELS
            or shapes[1][1] != 3
        ):
            raise InputError(
                entry.path, f"shapes {shapes}: want input x 1x{CHANNELS}xHxW, output 1x3xHxW"
            )

    def __call__(
        self,
        base: np.ndarray,
        pasted: Pasted,
        colour: bool,
        true: bool,
        subset: np.ndarray | None = None,
    ) -> np.ndarray:
        """(H, W, 3) image in [0, 1]: the blend of `pasted` over `base`, corrected by the net,
        which also reads `subset` (the colourless cascade's image; `base` where there is none)."""
        mean, cover = mean_and_cover(pasted)
        h, w = cover.shape
        scale = min(1.0, self.entry.size / min(h, w))
        small = (max(1, round(w * scale)), max(1, round(h * scale)))
        shrink = lambda a: cv2.resize(a.astype(np.float32), small, interpolation=cv2.INTER_AREA)  # noqa: E731
        subset = base if subset is None else subset
        x = net_input(shrink(base), shrink(mean), shrink(cover), colour, true, shrink(subset))
        sh, sw = x.shape[1:]
        m = self.entry.size_multiple
        x = np.pad(x[None], ((0, 0), (0, 0), (0, -sh % m), (0, -sw % m)), mode="edge")
        out = self.session.run(None, {"x": x})[0]
        net = (out[0, :, :sh, :sw].transpose(1, 2, 0) + 1) / 2
        if scale == 1.0:
            return np.clip(net, 0, 1).astype(np.float32)
        start = ((x[0, 6] * x[0, 3:6] + (1 - x[0, 6]) * x[0, :3]).transpose(1, 2, 0) + 1) / 2
        delta = cv2.resize((net - start[:sh, :sw]).astype(np.float32), (w, h))
        return np.clip(blend(base, pasted) + delta, 0, 1).astype(np.float32)


def mean_and_cover(pasted: Pasted) -> tuple[np.ndarray, np.ndarray]:
    """The pasted patches' mean colour (in [0, 1]) and their weight against the base in
    `patches.blend`, w / (w + PRIOR): what the net reads of them."""
    acc, weight = pasted
    mean = acc / np.maximum(weight, 1e-6)[..., None]
    return mean.clip(0, 1), weight / (weight + PRIOR)


def net_input(
    base: np.ndarray,
    mean: np.ndarray,
    cover: np.ndarray,
    colour: bool,
    true: bool,
    subset: np.ndarray,
) -> np.ndarray:
    """(12, H, W) float32 input of the net: base and patch mean (H, W, 3 in [0, 1]) to [-1, 1],
    coverage (H, W), the colour-shipped and true-shapes flags as planes, and the subset
    cascade's image (H, W, 3 in [0, 1]) to [-1, 1]."""
    h, w = cover.shape
    flags = np.broadcast_to(np.float32([colour, true]), (h, w, 2))
    planes = [base * 2 - 1, mean * 2 - 1, cover[..., None], flags, subset * 2 - 1]
    return np.concatenate(planes, -1, dtype=np.float32).transpose(2, 0, 1).copy()


_OPEN: dict[tuple, PatchRefiner] = {}  # one session per process


def open_patch_refine(models_dir: Path | None, threads: int) -> PatchRefiner | None:
    """The installed patch RefineNet, or None."""
    entry = load_patch_refine_entry(models_dir or default_models_dir())
    if entry is None:
        return None
    key = (entry.path, entry.sha256, threads)
    if key not in _OPEN:
        _OPEN[key] = PatchRefiner(entry, threads)
    return _OPEN[key]


@dataclass(frozen=True)
class PatchRefineAttack:
    """The patch RefineNet over `source`'s blend (its patches, its cascade base); `subset`
    names the colourless cascade it also reads (None: none ran, or no colour is read)."""

    source: PatchAttack
    net: PatchRefiner = field(compare=False, hash=False)
    subset: str | None = None
    kind: str = "attack"
    stage: str = "patch_refine_s"

    @property
    def name(self) -> str:
        """e.g. 'cascade zD+G' (the cascade that reads the inferred-shape patches)."""
        return "cascade " + self.source.name.split(" ", 1)[1]

    @property
    def attrs(self) -> tuple[str, ...]:
        """The map attributes it reads: its patches'."""
        return self.source.attrs

    @property
    def family(self) -> str:
        """Its patches' family: release patches or the paper setting's inferred ones."""
        return self.source.family

    @property
    def setting(self) -> str:
        """Its patches' setting."""
        return self.source.setting

    @property
    def key(self) -> tuple:
        """What decides its output: its patches' attack and the net."""
        return ("patch_refine", self.source.key, self.subset, self.net.entry.sha256)

    def models(self) -> list[dict]:
        """Its patches' models and the net."""
        return [*self.source.models(), self.net.entry.describe()]

    def model_files(self) -> list[Path]:
        """Their ONNX files."""
        return [*self.source.model_files(), self.net.entry.path]

    def reconstruct(self, ctx) -> np.ndarray | None:
        """The corrected blend, or None where the patch attack has no patches here."""
        pasted = self.source.pasted(ctx)
        if pasted is None:
            return None
        base = self.source.base_image(ctx)
        subset = None if self.subset is None else ctx.image_of(self.subset)
        colour, true = "C" in self.source.attrs, self.source.setting == "release"
        return self.net(base, pasted, colour, true, subset)


def patch_refine_attacks(ctx) -> list:
    """The net over each planned patch attack that pastes on a cascade, when installed."""
    sources = [a for a in ctx.planned if isinstance(a, PatchAttack) and a.base is not None]
    net = open_patch_refine(ctx.models_dir, max(1, ctx.threads)) if sources else None
    if net is None:
        return []
    cascades = cascade_names((ctx.main, *ctx.subsets))
    colourless = lambda s: cascades.get(tuple(x for x in s.attrs if x != "C"))  # noqa: E731
    return [PatchRefineAttack(s, net, colourless(s) if "C" in s.attrs else None) for s in sources]
