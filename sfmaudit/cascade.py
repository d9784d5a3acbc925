"""The learned attack in onnxruntime: VisibNet -> drop occluded points -> CoarseNet -> RefineNet.

Models are found through `models/manifest.json` (see docs/ARCHITECTURE.md); the manifest, the
sha256 checks and the sessions (one per model file, reused for every camera and every what-if
variant of `compare`) are models.py's, re-exported here. No torch here: scanning must run on a
plain onnxruntime install.
"""

from __future__ import annotations

import hashlib
import time
from dataclasses import dataclass

import numpy as np

from .errors import InputError
from .models import (
    DEFAULT_MODELS,
    MANIFEST,
    MANIFEST_FORMAT,
    NETS,
    Manifest,
    ModelEntry,
    Network,
    SessionCache,
    _entry,
    _onnxruntime,
    default_models_dir,
    file_and_sha,
    load_manifest,
    manifest_object,
    num_channels,
    ort_session,
    sha256_file,
    verified_session,
)
from .render import FeatureMap

# The plumbing moved to models.py; `from .cascade import X` keeps working for each of these.
__all__ = [
    "ATTRIBUTE_ORDER",
    "DEFAULT_MODELS",
    "MANIFEST",
    "MANIFEST_FORMAT",
    "NETS",
    "TRAINING_SCALE",
    "Cascade",
    "Manifest",
    "ModelEntry",
    "Network",
    "SessionCache",
    "_entry",
    "_onnxruntime",
    "default_models_dir",
    "file_and_sha",
    "load_cascade",
    "load_manifest",
    "manifest_object",
    "num_channels",
    "ort_session",
    "parse_attrs",
    "sha256_file",
    "sigmoid",
    "split_descriptors",
    "to_image",
    "variant_key",
    "verified_session",
]

ATTRIBUTE_ORDER = ("z", "D", "C")
TRAINING_SCALE = 394 / 256  # middle of the training short-side scales (296, 394, 512) / 256


def variant_key(attrs: tuple[str, ...]) -> str:
    """'zDC'-style key of an attribute set."""
    return "".join(a for a in ATTRIBUTE_ORDER if a in attrs)


def parse_attrs(text: str, available: tuple[str, ...]) -> tuple[str, ...]:
    """`z,D,C` (or `zDC`) as an attribute tuple in channel order; must be a subset of available."""
    parts = [p.strip() for p in text.replace(",", " ").split()]
    if len(parts) == 1 and len(parts[0]) > 1:
        parts = list(parts[0])
    unknown = [p for p in parts if p not in ATTRIBUTE_ORDER]
    if unknown or not parts:
        raise ValueError(f"unknown attribute(s) {', '.join(unknown) or text!r}: use z, D and C")
    if "z" not in parts:
        raise ValueError("every variant needs z (the point depths)")
    missing = [p for p in parts if p not in available]
    if missing:
        raise ValueError(f"the map has no {', '.join(missing)} (it has {variant_key(available)})")
    return tuple(a for a in ATTRIBUTE_ORDER if a in parts)


def split_descriptors(features: np.ndarray, attrs: tuple[str, ...]) -> dict[str, np.ndarray]:
    """A dense (1, C, H, W) input of `attrs` as a graph that reads descriptors apart takes it.

    "features": the other channels; "descriptors": (N, 128) rows of the points (depth > 0);
    "pixels": (N,) their row-major index in the frame. Without D, the input as it is.
    """
    if "D" not in attrs:
        return {"features": features}
    pixels = np.flatnonzero(features[0, 0] > 0)
    rows = features[0, 1:129].reshape(128, -1)[:, pixels].T
    rest = np.delete(features, np.s_[1:129], axis=1)
    return {
        "features": np.ascontiguousarray(rest),
        "descriptors": np.ascontiguousarray(rows, np.float32),
        "pixels": pixels.astype(np.int64),
    }


def sigmoid(x: np.ndarray) -> np.ndarray:
    """Logistic function without overflow warnings."""
    return (0.5 * (1 + np.tanh(0.5 * x))).astype(np.float32)


def to_image(out: np.ndarray) -> np.ndarray:
    """(1, 3, H, W) tanh output as an (H, W, 3) image in [0, 1]."""
    return np.clip((out[0].transpose(1, 2, 0) + 1) / 2, 0, 1).astype(np.float32)


@dataclass
class Cascade:
    """The three networks of one variant; VisibNet and RefineNet are optional."""

    attrs: tuple[str, ...]
    coarse: Network
    visib: Network | None = None
    refine: Network | None = None

    @property
    def entries(self) -> list[ModelEntry]:
        """The manifest rows in use."""
        return [n.entry for n in (self.visib, self.coarse, self.refine) if n is not None]

    def render_size(self, size: int) -> int:
        """Feature-map side at which the nets see points as densely as in training.

        Convolutions are not scale-invariant: a net trained on crops of images whose short side
        was about 1.54x the crop (the paper's middle scale) recovers far less from a map
        rendered several times larger, and an audit must not under-report for that reason.
        """
        trained = (self.coarse.entry.meta.get("training") or {}).get("size")
        if not isinstance(trained, int) or trained <= 0:
            return size
        multiple = max(e.size_multiple for e in self.entries)
        return max(multiple, round(trained * TRAINING_SCALE / multiple) * multiple)

    def visibility(self, fm: FeatureMap) -> np.ndarray:
        """Per-pixel probability that the point there is visible, (H, W) float32."""
        if self.visib is None:
            raise RuntimeError("no VisibNet loaded")
        h, w = fm.depth.shape
        # A VisibNet that reads depth only gives every variant's attack at a view the same
        # answer: the subset attacks reuse it instead of running the U-Net again.
        key, attrs = None, self.attrs
        if self.visib.entry.meta.get("visibility_from") == "depth":
            key = (fm.depth.shape, hashlib.blake2b(fm.depth.tobytes(), digest_size=16).digest())
            if key in self.visib.memo:
                return self.visib.memo[key]
            attrs = ("z",)  # it reads channel 0 of any input: lay out no other
        logit = self.visib(self._feeds(fm, attrs, self.visib))
        out = sigmoid(logit[0, 0, :h, :w])
        if key is not None:
            self.visib.memo.clear()  # one view at a time: hold the last answer only
            self.visib.memo[key] = out
        return out

    def reconstruct(self, fm: FeatureMap, timings: dict[str, float] | None = None) -> np.ndarray:
        """(H, W, 3) image in [0, 1] from the (already visibility-filtered) feature map."""
        timings = {} if timings is None else timings
        h, w = fm.depth.shape
        feeds = self._feeds(fm, self.attrs, self.coarse)
        start = time.perf_counter()
        coarse = self.coarse(feeds)
        timings["coarse_s"] = time.perf_counter() - start
        if self.refine is None:
            return to_image(coarse[:, :, :h, :w])
        if self.refine.sparse != self.coarse.sparse:
            feeds = self._feeds(fm, self.attrs, self.refine)
        start = time.perf_counter()
        # RefineNet sees the same filtered features plus CoarseNet's raw tanh output.
        refined = self.refine(feeds | {"coarse": coarse})
        timings["refine_s"] = time.perf_counter() - start
        return to_image(refined[:, :, :h, :w])

    def _feeds(self, fm: FeatureMap, attrs: tuple[str, ...], net: Network) -> dict:
        """`net`'s inputs for the `attrs` of `fm`, padded to the nets' size multiple."""
        if not (net.sparse and "D" in attrs):
            return {"features": self._padded(fm.channels(attrs)[None])}
        features = self._padded(fm.channels(tuple(a for a in attrs if a != "D"))[None])
        descriptors, pixels = fm.descriptor_rows(features.shape[3])
        return {"features": features, "descriptors": descriptors, "pixels": pixels}

    def _padded(self, features: np.ndarray) -> np.ndarray:
        """Features padded with empty pixels to the nets' size multiple (any frame fits)."""
        multiple = max(e.size_multiple for e in self.entries)
        _, _, h, w = features.shape
        pad_h, pad_w = -h % multiple, -w % multiple
        if not pad_h and not pad_w:
            return features
        # Empty pixels: depth 0, descriptor and colour -1 (render.py's layout).
        empty = np.full((1, features.shape[1], 1, 1), -1.0, features.dtype)
        empty[:, 0] = 0.0
        out = np.broadcast_to(empty, (1, features.shape[1], h + pad_h, w + pad_w)).copy()
        out[:, :, :h, :w] = features
        return out


def load_cascade(
    manifest: Manifest,
    attrs: tuple[str, ...],
    cache: SessionCache,
    *,
    visib: bool,
    refine: bool,
) -> Cascade | None:
    """The cascade for `attrs`, or None when the manifest has no CoarseNet for that variant.

    Raises InputError when `visib` is asked for and no VisibNet of the variant is installed.
    A missing RefineNet is not an error: the coarse output is then the reconstruction.
    """
    key = variant_key(attrs)
    coarse = manifest.find("coarse", key)
    if coarse is None:
        return None
    visib_entry = manifest.find("visib", key)
    if visib and visib_entry is None:
        raise InputError(manifest.path, f"--visibility net: no visib model for variant {key}")
    refine_entry = manifest.find("refine", key) if refine else None
    return Cascade(
        attrs=attrs,
        coarse=cache.get(coarse),
        visib=cache.get(visib_entry) if visib and visib_entry else None,
        refine=cache.get(refine_entry) if refine_entry else None,
    )
