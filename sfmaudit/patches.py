"""The release-setting attack: decode every keypoint's descriptor and paste it where it was.

Pittaluga et al. attack one descriptor per 3D point with no keypoint geometry. A COLMAP release
ships more: `database.db` holds each keypoint's affine shape (scale, orientation) beside its
descriptor, for every keypoint of every registered image. At a registered camera an attacker
can therefore invert that image's own SIFT features (the paper's Table 1, single-image
setting): the decoder (`models/decoder.onnx`, trained by `sfmaudit.train.decoder`) turns each
descriptor into the colour patch it describes, in its own frame, and the patches are pasted
through their frames onto a base image: the cascade's reconstruction from the same map when
there is one, else colour interpolation, else grey. Where patches overlap they are averaged
with SIFT's Gaussian window; where none reaches, the base stays.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .errors import InputError
from .keypoints import PATCH, SUPPORT, CameraKeypoints, paste_pyramid, to_window
from .leak import GREY  # the base where no cascade or colour is there to paste on
from .models import file_and_sha, manifest_object, verified_session
from .render import Crop

DECODER_KEY = "decoder"
BATCH = 8192
PRIOR = 0.5  # weight of the base image, in units of one patch centre's weight (bench/decoder.py)


@dataclass(frozen=True)
class DecoderEntry:
    """The manifest's "decoder" object."""

    path: Path
    sha256: str
    support: float
    patch: int
    meta: dict = field(default_factory=dict, compare=False, hash=False)

    def describe(self) -> dict:
        """Facts for the report."""
        keys = ("training", "validation", "parity_max_abs_diff", "weights")
        facts = {"file": self.path.name, "sha256": self.sha256, "support": self.support}
        return facts | {k: self.meta[k] for k in keys if k in self.meta}


def load_decoder_entry(models_dir: Path | None = None) -> DecoderEntry | None:
    """The validated "decoder" entry of the manifest; None when no decoder is installed."""
    manifest, raw, _ = manifest_object(models_dir, DECODER_KEY)
    if raw is None:
        return None
    path, sha = file_and_sha(raw, DECODER_KEY, manifest)
    if raw.get("support") != SUPPORT or raw.get("patch") != PATCH:
        raise InputError(
            manifest, f'"decoder" must decode {PATCH}x{PATCH} patches over {SUPPORT:g} scales'
        )
    return DecoderEntry(path, sha, SUPPORT, PATCH, dict(raw))


class PatchDecoder:
    """The descriptor decoder in one onnxruntime session, checked against its sha256."""

    def __init__(self, entry: DecoderEntry, threads: int = 1):
        self.entry = entry
        self.session = verified_session(entry.path, entry.sha256, threads, "decoder model")
        self.input = self.session.get_inputs()[0].name
        shape = self.session.get_outputs()[0].shape
        if len(shape) != 4 or list(shape[1:]) != [PATCH, PATCH, 3]:
            raise InputError(entry.path, f"output shape {shape}, want Nx{PATCH}x{PATCH}x3")

    def __call__(self, descriptors: np.ndarray) -> np.ndarray:
        """(N, PATCH, PATCH, 3) float32 RGB in [0, 1] from (N, 128) uint8 descriptors."""
        out = [
            self.session.run(None, {self.input: descriptors[i : i + BATCH].astype(np.float32)})[0]
            for i in range(0, len(descriptors), BATCH)
        ]
        if not out:
            return np.zeros((0, PATCH, PATCH, 3), np.float32)
        return np.concatenate(out).astype(np.float32)


Pasted = tuple[np.ndarray, np.ndarray]  # weighted sum (H, W, 3) and weights (H, W) of patches


def paste(
    shape: tuple[int, int], crop: Crop, keypoints: CameraKeypoints, patches: np.ndarray
) -> Pasted:
    """The decoded patches pasted through their frames into the window of `crop`."""
    pos, frames = to_window(keypoints.xy, keypoints.frames, crop)
    return paste_pyramid(shape, pos, frames, patches, weights=keypoints.weights)


def blend(base: np.ndarray, pasted: Pasted) -> np.ndarray:
    """`base` (H, W, 3) in [0, 1] under the pasted patches, weighted PRIOR to one patch centre."""
    acc, weight = pasted
    out = (acc + PRIOR * base) / (weight + PRIOR)[..., None]
    return np.clip(out, 0, 1).astype(np.float32)


def paste_onto(base: np.ndarray, crop: Crop, keypoints: CameraKeypoints, patches: np.ndarray):
    """`base` (H, W, 3) in [0, 1] with the decoded patches pasted through their frames."""
    return blend(base, paste(base.shape[:2], crop, keypoints, patches))


@dataclass
class PatchAttack:
    """Decoded keypoint patches pasted over the base attack's reconstruction of one variant.

    `base` names the candidate pasted onto (e.g. "cascade zDC"), None for interpolation (with
    colour) or grey.
    """

    attrs: tuple[str, ...]
    decoder: PatchDecoder
    base: str | None
    family: str = "patches"
    kind: str = "attack"
    setting: str = "release"
    stage: str = "patches_s"

    @property
    def name(self) -> str:
        """How reports name it, e.g. 'patches zDC+K' (K: the keypoints' shapes)."""
        return f"patches {''.join(self.attrs)}+K"

    @property
    def key(self) -> tuple:
        """What decides its output at a view, given the keypoints."""
        return ("patches", self.attrs, self.base)

    def models(self) -> list[dict]:
        """The descriptor decoder."""
        return [self.decoder.entry.describe()]

    def model_files(self) -> list[Path]:
        """The decoder's ONNX file."""
        return [self.decoder.entry.path]

    def pasted(self, ctx) -> Pasted | None:
        """The camera's decoded patches pasted into the report's window (once per view)."""
        keypoints = ctx.keypoints()
        if keypoints is None:
            return None
        return ctx.shared(
            ("pasted", self.decoder.entry.sha256), lambda: self.paste_all(ctx, keypoints)
        )

    def paste_all(self, ctx, keypoints: CameraKeypoints) -> Pasted:
        """Every keypoint's decoded patch pasted through its frame into the report's window."""
        start = time.perf_counter()
        decoded = self.decoder(keypoints.descriptors)
        ctx.timings["decode_s"] = ctx.timings.get("decode_s", 0.0) + time.perf_counter() - start
        start = time.perf_counter()
        crop = ctx.report
        out = paste((crop.out_h, crop.out_w), crop, keypoints, decoded)
        ctx.timings["paste_s"] = ctx.timings.get("paste_s", 0.0) + time.perf_counter() - start
        return out

    def base_image(self, ctx) -> np.ndarray:
        """What the patches are pasted on: the named cascade's image, else interpolation or grey."""
        image = None if self.base is None else ctx.image_of(self.base)
        if image is not None:
            return image
        if "C" in self.attrs and ctx.main is not None and "C" in ctx.main.attrs:
            return ctx.floor_image()
        return np.full(ctx.shape, GREY, np.float32)

    def reconstruct(self, ctx) -> np.ndarray | None:
        """The release-setting reconstruction, or None where the camera ships no keypoints."""
        pasted = self.pasted(ctx)
        return None if pasted is None else blend(self.base_image(ctx), pasted)


def cascade_names(attacks) -> dict[tuple[str, ...], str]:
    """The name of each attribute set's cascade among `attacks` (a variant's own and its
    subsets'): what patch attacks paste on, and what the patch RefineNet also reads."""
    return {a.attrs: a.name for a in attacks if a.cascade is not None}


def patch_attacks(target, attack, subsets, decoder: PatchDecoder | None) -> tuple[PatchAttack, ...]:
    """The release-setting attacks a variant allows: with and without colour, when it has both."""
    if decoder is None or target.keypoints is None or "D" not in attack.attrs:
        return ()
    cascades = cascade_names((attack, *subsets))
    wanted = [a for a in (("z", "D", "C"), ("z", "D")) if set(a) <= set(attack.attrs)]
    return tuple(PatchAttack(a, decoder, cascades.get(a)) for a in wanted)
