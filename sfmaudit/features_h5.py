"""hloc's features.h5 beside a COLMAP model: each image's keypoints and descriptors, in HDF5.

hloc (extract_features.py) writes one group per image name holding `keypoints` (N, 2; pixel
centres at integers, so COLMAP's x is hloc's + 0.5, as hloc's own import adds), `descriptors`
(D, N: transposed), `scores`, and for SIFT `scales` and `oris` (degrees); float16 by default.
Its SIFT (extractors/dog.py) passes pycolmap's descriptors, already RootSIFT, through
`sift_to_rootsift` once more, so squaring them and renormalising gives back COLMAP's uint8
exactly (bench/results/opensfm.md measures each stored form). Descriptors of another kind
(SuperPoint, DISK, ALIKED, ...: named in the file's attributes or name, or signed, or not
128-d) are reported as present and never read as SIFT.

h5py is the `hloc` extra; features.py imports this module, so h5py is imported on first read.
"""

from __future__ import annotations

import re
from contextlib import contextmanager
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import TYPE_CHECKING, ClassVar

import numpy as np

from .errors import InputError
from .image_features import WholeImageDescriptors

if TYPE_CHECKING:
    from .features import SiftSettings

HDF5_MAGIC = b"\x89HDF\r\n\x1a\n"
MAX_KEYPOINTS = 1 << 22  # rows of one image: more is a hostile header, not a photo
# hloc's extractor names (extract_features.confs); any of them but SIFT's is not SIFT.
LEARNED = ("superpoint", "disk", "aliked", "r2d2", "d2net", "sosnet", "hardnet", "xfeat", "orb")
SIFT_NAMES = ("sift", "dog", "rootsift")
# VLFeat clips SIFT at 0.2 and renormalises, so in the histogram's own (L2) form a row with
# tied maxima (clipped entries) peaks at 0.2 or more; RootSIFT is its square root and hloc's
# SIFT the root of that: the lowest power that restores the bound names the form.
FORMS = {1: "sift", 2: "rootsift", 4: "rootsift-twice"}
CLIP = 0.2


def _h5py():
    """h5py, or one line saying which extra brings it."""
    try:
        import h5py
    except ImportError:
        raise InputError(
            "features.h5", "reading hloc's features needs h5py: pip install 'sfmaudit[hloc]'"
        ) from None
    return h5py


def sift_form(desc: np.ndarray) -> str:
    """How unit-length SIFT rows are stored: "sift" (L2), "rootsift" or "rootsift-twice"
    (hloc's default, and the answer when too few rows are clipped to tell)."""
    d = np.maximum(desc.astype(np.float64), 0)
    for power, form in FORMS.items():
        x = d**power
        x /= np.maximum(np.linalg.norm(x, axis=1, keepdims=True), 1e-12)
        top = x.max(1)
        clipped = (x >= top[:, None] * (1 - 1e-3)).sum(1) >= 2
        if clipped.sum() < 20:
            break
        if np.mean(top[clipped] >= CLIP * (1 - 2.5e-3)) >= 0.995:
            return form
    return "rootsift-twice"


def to_colmap(desc: np.ndarray, form: str) -> np.ndarray:
    """COLMAP's uint8 descriptors (round(512 * RootSIFT), clipped) of float SIFT rows."""
    d = np.maximum(desc.astype(np.float64), 0)
    if form == "rootsift-twice":  # hloc: sqrt(r / |r|_1) of RootSIFT r; r is its square
        d = d**2
    elif form == "sift":  # the histogram itself: RootSIFT is sqrt(x / |x|_1)
        d = np.sqrt(d / np.maximum(d.sum(1, keepdims=True), 1e-12))
    d /= np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)
    return np.clip(np.round(512 * d), 0, 255).astype(np.uint8)


@dataclass(frozen=True)
class HlocFeatures(WholeImageDescriptors):
    """hloc's features.h5, opened read-only for each read (never written)."""

    path: Path
    name: ClassVar[str] = "hloc"

    @classmethod
    def detect(cls, path: Path) -> bool:
        """Whether `path` starts with HDF5's signature."""
        try:
            with open(path, "rb") as f:
                return f.read(len(HDF5_MAGIC)) == HDF5_MAGIC
        except OSError:
            return False

    @contextmanager
    def _file(self):
        """The open file; h5py's errors become one line naming it."""
        h5py = _h5py()
        try:
            with h5py.File(self.path, "r", locking=False) as f:
                yield f
        except (OSError, KeyError, ValueError, TypeError, RuntimeError) as e:
            raise InputError(self.path, f"not a readable features.h5 ({e})") from None

    @cached_property
    def _groups(self) -> dict[int, str]:
        """Store id -> HDF5 path of each image group (one with a `keypoints` dataset)."""
        h5py = _h5py()
        found = []
        with self._file() as f:

            def visit(name, obj):
                if isinstance(obj, h5py.Group) and isinstance(obj.get("keypoints"), h5py.Dataset):
                    found.append(name)

            f.visititems(visit)
        return {k: name for k, name in enumerate(sorted(found), start=1)}

    def image_ids(self) -> dict[str, int]:
        """Image name (hloc's group path) -> store id."""
        return {name: k for k, name in self._groups.items()}

    @cached_property
    def kind(self) -> tuple[str, str | None]:
        """(descriptor kind, why it is not read as SIFT or None), from the file's attributes,
        its name, then its values."""
        named = self._named_kind()
        if named and named not in SIFT_NAMES:
            return named, f"{named} descriptors: the shipped attacks read SIFT only"
        sample = self._sample()
        if sample is None:
            return named or "none", "no descriptors"
        if sample.shape[1] != 128:
            return named or f"{sample.shape[1]}-d", f"{sample.shape[1]}-d descriptors, not SIFT"
        if (sample < 0).any():  # SIFT histograms are never negative; learned ones are signed
            return named or "learned (signed)", "signed descriptors (a learned extractor), not SIFT"
        return f"SIFT ({sift_form(sample)})", None

    def _named_kind(self) -> str | None:
        """An extractor hloc names in the file's attributes or the file name, if any."""
        with self._file() as f:
            said = " ".join(str(v) for v in f.attrs.values())
        words = re.split(r"[^a-z0-9]+", f"{said} {self.path.stem}".lower())
        for name in (*LEARNED, *SIFT_NAMES):
            if name in words:
                return name
        return None

    def _sample(self, rows: int = 2000) -> np.ndarray | None:
        """(N, D) descriptors of the first images, `rows` or more when there are (the form
        test needs enough clipped rows: a photo of 30 keypoints can mislead it)."""
        found: list[np.ndarray] = []
        for store_id in self._groups:
            desc = self._read(store_id, "descriptors")
            if desc is None or not len(desc):
                continue
            if found and desc.shape[1] != found[0].shape[1]:
                break
            found.append(desc.astype(np.float32))
            if sum(map(len, found)) >= rows:
                break
        return np.concatenate(found) if found else None

    def _read(self, store_id: int, key: str) -> np.ndarray | None:
        """One dataset of an image (descriptors as N x D), its shape checked before reading."""
        with self._file() as f:
            group = f[self._groups[store_id]]
            data = group.get(key)
            if data is None:
                return None
            rows = int(group["keypoints"].shape[0])
            if rows > MAX_KEYPOINTS or data.ndim > 2 or (data.ndim and data.shape[-1] > 1 << 16):
                raise InputError(
                    self.path, f"{self._groups[store_id]}/{key} has shape {data.shape}"
                )
            out = np.asarray(data[()])
        if key == "descriptors":  # hloc stores D x N
            out = out.T if out.ndim == 2 and out.shape[1] == rows else out
            if out.ndim != 2 or out.shape[0] != rows:
                raise InputError(
                    self.path,
                    f"{self._groups[store_id]}: {rows} keypoints but descriptors {data.shape}",
                )
        return out

    def _sift(self, store_id: int) -> np.ndarray | None:
        """COLMAP uint8 descriptors of an image, None unless the file holds SIFT."""
        kind, unread = self.kind
        desc = None if unread else self._read(store_id, "descriptors")
        return None if desc is None else to_colmap(desc, kind[len("SIFT (") : -1])

    def descriptor_counts(self, ids: set[int] | None = None) -> dict[int, int]:
        """Store id -> SIFT descriptors (none for another kind), from the shapes."""
        if self.kind[1] is not None:
            return {}
        wanted = self._groups if ids is None else [i for i in ids if i in self._groups]
        counts = {}
        with self._file() as f:
            for store_id in wanted:
                desc = f[self._groups[store_id]].get("descriptors")
                if desc is not None:
                    counts[store_id] = int(f[self._groups[store_id]]["keypoints"].shape[0])
        return counts

    def image_descriptors(self, store_id: int) -> np.ndarray | None:
        """An image's COLMAP uint8 SIFT (None for another kind)."""
        return self._sift(store_id)

    def too_few(self, store_id: int) -> InputError:
        """The error for an image with fewer descriptors than the tracks use."""
        return InputError(self.path, f"{self._groups[store_id]}: too few descriptors")

    def keypoint_counts(self) -> dict[int, int]:
        """Store id -> keypoints stored."""
        with self._file() as f:
            return {i: int(f[g]["keypoints"].shape[0]) for i, g in self._groups.items()}

    def _keypoints(self, store_id: int) -> np.ndarray:
        """COLMAP keypoints: x, y (+0.5) and, for SIFT with scales and oris, scale and radians."""
        kp = self._read(store_id, "keypoints")
        if kp is None or kp.ndim != 2 or kp.shape[1] < 2:
            raise InputError(self.path, f"{self._groups[store_id]}/keypoints is not N x 2")
        xy = kp[:, :2].astype(np.float64) + 0.5
        scales, oris = self._read(store_id, "scales"), self._read(store_id, "oris")
        if scales is None or oris is None or self.kind[1] is not None:
            return xy.astype(np.float32)
        shape = np.column_stack([scales.reshape(-1), np.deg2rad(oris.reshape(-1))])
        return np.column_stack([xy, shape]).astype(np.float32)

    def keypoints(self, ids: set[int]) -> dict[int, np.ndarray]:
        """Store id -> COLMAP keypoints (2 or 4 columns)."""
        return {i: self._keypoints(i) for i in ids if i in self._groups}

    def image_features(self, image_id: int) -> tuple[np.ndarray | None, np.ndarray | None]:
        """One image's keypoints and SIFT descriptors."""
        if image_id not in self._groups:
            return None, None
        return self._keypoints(image_id), self._sift(image_id)

    def has_shapes(self) -> bool:
        """Whether SIFT keypoints come with scales and orientations (hloc's newer files)."""
        if self.kind[1] is not None or not self._groups:
            return False
        return self._keypoints(next(iter(self._groups))).shape[1] == 4

    def extraction_settings(self, sample: int = 8) -> SiftSettings:
        """The SIFT options the keypoints reveal (COLMAP's defaults for the rest)."""
        from .features import settings_from_keypoints

        return settings_from_keypoints(self, sample)

    def facts(self) -> dict:
        """What `info` says of the file."""
        kind, unread = self.kind
        sample = self._sample()
        facts = {
            "file": str(self.path),
            "format": "hloc features.h5",
            "images": len(self._groups),
            "descriptors": kind,
            "descriptor_dtype": None if sample is None else str(self._dtype()),
            "read_as_sift": unread is None,
            "keypoint_shapes": self.has_shapes(),
        }
        note = f"{self.path.name}: {len(self._groups)} images, {kind} descriptors"
        note += f": present but unread ({unread})" if unread else ", read as COLMAP's uint8 SIFT"
        return facts | {"notes": [note]}

    def _dtype(self) -> np.dtype:
        """The stored dtype of the first image's descriptors."""
        with self._file() as f:
            return f[self._groups[next(iter(self._groups))]]["descriptors"].dtype
