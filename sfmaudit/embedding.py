"""Re-identification: does a reconstruction pick its own photo out of the map's photos?

An attacker who inverts a map gets images, not labels. If an image embedder ranks the true photo
(or a photo of the same surfaces) first among all the map's photos, the reconstruction identifies
the place and the view. This module embeds images with an ImageNet-pretrained EfficientNet-Lite0
exported to ONNX (`sfmaudit/train/export_reid.py`, the top-level "reid" entry of
models/manifest.json) and turns similarities into ranks and rates beside their chance levels.

Embedding: an RGB image in [0, 1] (H, W, 3), any size, float or uint8 (uint8 is divided by 255).
Its short side is scaled to the net's input side (224; INTER_AREA when shrinking, INTER_LINEAR
when growing) and the central square is taken, with the arithmetic of `render.Crop.center`, so
a full photo embeds exactly as its centre crop. Inside the graph: (255 x - 127) / 128 (the
normalisation Lite0 was trained with), the stem and blocks 0-14 (the 192-channel, stride-32
stage), global average pooling, L2 normalisation. Cosine similarity is then a dot product.

What counts as a hit (`covisible_hits`): the true photo, and every photo that observes at least
`COVISIBLE_SHARE` of the 3D points the query camera observes. A reconstruction is made from
exactly those points; a photo that sees most of them shows mostly the same surfaces, and
ranking it first identifies the place as well as ranking the true photo first does. The chance
levels count the hits of each query, so extra hits never inflate a rate relative to chance.
Pass `hits=None` to `reid_rank` for the strict rank of the true photo alone.

No torch here: this runs on a plain onnxruntime install, like cascade.py.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from .errors import InputError
from .models import file_and_sha, manifest_object, verified_session
from .scores import read_bgr
from .sfmmap import SfmMap

REID_KEY = "reid"
COVISIBLE_SHARE = 0.5
TOP_K = (1, 5)
BATCH = 8
SHRINK_FIRST = 4  # a photo this many times the net's side is shrunk in uint8 before float32


@dataclass(frozen=True)
class ReidEntry:
    """The manifest's "reid" object: which file, its hash, input side and embedding size."""

    path: Path
    sha256: str
    size: int
    dim: int
    meta: dict = field(default_factory=dict, compare=False, hash=False)

    def describe(self) -> dict:
        """Facts for the report: file, hash, network, tap, weights and parity."""
        keys = ("architecture", "weights", "source", "parity")
        facts = {"file": self.path.name, "sha256": self.sha256, "size": self.size, "dim": self.dim}
        return facts | {k: self.meta[k] for k in keys if k in self.meta}


def _positive_int(raw: dict, section: str, name: str, manifest: Path) -> int:
    """raw[section][name], which must be a positive integer."""
    part = raw.get(section)
    value = part.get(name) if isinstance(part, dict) else None
    if not isinstance(value, int) or isinstance(value, bool) or value < 1:
        raise InputError(manifest, f'"reid".{section}.{name} must be a positive integer')
    return value


def load_reid_entry(models_dir: Path | None = None) -> ReidEntry:
    """The validated "reid" entry of `models_dir`/manifest.json; InputError when absent or bad."""
    manifest, raw, exists = manifest_object(models_dir, REID_KEY)
    if not exists:
        raise InputError(manifest, "no model manifest: re-identification needs the reid model")
    if raw is None:
        raise InputError(
            manifest,
            'no "reid" entry: export one with `python -m sfmaudit.train.export_reid --out DIR`',
        )
    path, sha = file_and_sha(raw, REID_KEY, manifest)
    size = _positive_int(raw, "input", "size", manifest)
    dim = _positive_int(raw, "output", "dim", manifest)
    return ReidEntry(path, sha, size, dim, dict(raw))


def preprocess(image: np.ndarray, size: int) -> np.ndarray:
    """(3, size, size) float32 in [0, 1]: short side scaled to `size`, centre square kept."""
    if image.ndim != 3 or image.shape[2] != 3 or min(image.shape[:2]) < 1:
        raise ValueError(f"want an (H, W, 3) RGB image, got shape {image.shape}")
    rgb = image.astype(np.float32) / 255 if image.dtype == np.uint8 else image.astype(np.float32)
    h, w = rgb.shape[:2]
    scale = size / min(w, h)
    # The same rounding as render.Crop.center, so a full photo embeds as its centre crop.
    rw, rh = math.ceil(w * scale - 1e-9), math.ceil(h * scale - 1e-9)
    if (rw, rh) != (w, h):
        interp = cv2.INTER_AREA if rw < w else cv2.INTER_LINEAR
        rgb = cv2.resize(rgb, (rw, rh), interpolation=interp)
    x0, y0 = (rw - size) // 2, (rh - size) // 2
    out = rgb[y0 : y0 + size, x0 : x0 + size]
    return np.ascontiguousarray(np.clip(out, 0, 1).transpose(2, 0, 1), dtype=np.float32)


class ReidNet:
    """The re-identification embedder in one onnxruntime session, checked against its sha256."""

    def __init__(self, models_dir: Path | None = None, threads: int = 1):
        self.entry = load_reid_entry(models_dir)
        self.session = verified_session(self.entry.path, self.entry.sha256, threads, "reid model")
        self.input = self.session.get_inputs()[0].name
        self.output = self.session.get_outputs()[0].name
        self._check_shapes()

    def _check_shapes(self) -> None:
        """The graph must take (N, 3, size, size) and give (N, dim), as the manifest says."""
        shape = self.session.get_inputs()[0].shape
        want = [3, self.entry.size, self.entry.size]
        if len(shape) != 4 or list(shape[1:]) != want:
            raise InputError(self.entry.path, f"input shape {shape}, manifest says Nx{want}")
        out = self.session.get_outputs()[0].shape
        if len(out) != 2 or out[1] != self.entry.dim:
            want_out = f"Nx{self.entry.dim}"
            raise InputError(self.entry.path, f"output shape {out}, manifest says {want_out}")

    @property
    def size(self) -> int:
        """Input side in pixels."""
        return self.entry.size

    @property
    def dim(self) -> int:
        """Embedding length."""
        return self.entry.dim

    def embed(self, images: list[np.ndarray], batch: int = BATCH) -> np.ndarray:
        """(N, dim) float32 L2-normalised embeddings of RGB images in [0, 1] (see module doc)."""
        if not images:
            return np.zeros((0, self.dim), np.float32)
        out = []
        for start in range(0, len(images), max(1, batch)):
            x = np.stack([preprocess(im, self.size) for im in images[start : start + batch]])
            (emb,) = self.session.run([self.output], {self.input: x})
            out.append(np.asarray(emb, np.float32))
        return np.concatenate(out)


def reid_rank(
    query: np.ndarray, gallery: np.ndarray, true_index: int, hits: set[int] | None = None
) -> int:
    """1-based rank of the best-ranked hit (gallery row indices; the true row always counts).

    Ties count against the query: a degenerate embedding that matches everything equally
    ranks last, never first.
    """
    sims = gallery @ query
    rows = {true_index} | (hits or set())
    is_hit = np.zeros(len(gallery), bool)
    is_hit[list(rows)] = True
    best = sims[is_hit].max()
    return 1 + int((sims[~is_hit] >= best).sum())


def covisible_hits(sfm: SfmMap, image_id: int, share: float = COVISIBLE_SHARE) -> set[int]:
    """Image ids (`image_id` included) observing at least `share` of the points it observes."""
    point_of = sfm.element_point
    seen = np.zeros(sfm.num_points, bool)
    seen[point_of[sfm.track_image_ids == image_id]] = True
    total = int(seen.sum())
    if total == 0:
        return {image_id}
    sel = seen[point_of]
    # A point observed twice in one image must count once.
    pairs = np.unique(np.stack([sfm.track_image_ids[sel], point_of[sel]]), axis=1)
    ids, counts = np.unique(pairs[0], return_counts=True)
    return {image_id} | {int(i) for i, c in zip(ids, counts, strict=True) if c >= share * total}


def embed_map_photos(net: ReidNet, sfm: SfmMap) -> tuple[list[int], np.ndarray]:
    """Image ids with a readable photo, and the embeddings of those full photos (the gallery)."""
    ids, parts, batch = [], [], []
    for image_id, image in sorted(sfm.images.items()):
        path = sfm.photo_path(image)
        if path is None:
            continue
        try:
            bgr = read_bgr(path, (net.size, net.size))  # a large JPEG decodes reduced
        except InputError:  # the scan reports the unusable photo on its own camera
            continue
        ids.append(image_id)
        # Shrunk at once: a thousand full-size photos must not be held in memory together.
        rgb = cv2.cvtColor(_shrunk(bgr, net.size), cv2.COLOR_BGR2RGB)
        batch.append(preprocess(rgb, net.size).transpose(1, 2, 0))
        if len(batch) == BATCH:
            parts.append(net.embed(batch))
            batch = []
    parts.append(net.embed(batch))
    return ids, np.concatenate(parts)


def _shrunk(image: np.ndarray, size: int) -> np.ndarray:
    """`image`, its short side brought to twice `size` in uint8 if it is far larger: its float32
    copy in `preprocess` would take 12 bytes a pixel (a PNG decodes at full size)."""
    h, w = image.shape[:2]
    if min(h, w) <= SHRINK_FIRST * size:
        return image
    scale = 2 * size / min(h, w)
    return cv2.resize(image, (round(w * scale), round(h * scale)), interpolation=cv2.INTER_AREA)


def gallery_rows(gallery_ids: list[int], image_ids: set[int]) -> set[int]:
    """Rows of `gallery_ids` holding any of `image_ids` (images without a photo drop out)."""
    return {row for row, image_id in enumerate(gallery_ids) if image_id in image_ids}


def chance_top_k(gallery_size: int, hits: int, k: int) -> float:
    """P(some hit is in the top k) when the gallery is ordered at random."""
    if not 1 <= hits <= gallery_size:
        raise ValueError(f"{hits} hits in a gallery of {gallery_size}")
    k = min(k, gallery_size)
    return 1 - math.comb(gallery_size - hits, k) / math.comb(gallery_size, k)


def reid_rates(ranks: list[int], gallery_size: int, hit_counts: list[int]) -> dict:
    """Top-1 and top-5 rates of `ranks`, with chance computed per query and averaged."""
    if len(ranks) != len(hit_counts):
        raise ValueError(f"{len(ranks)} ranks but {len(hit_counts)} hit counts")
    out: dict = {"queries": len(ranks), "gallery": gallery_size}
    if not ranks:
        return out | {f"{p}top{k}": None for k in TOP_K for p in ("", "chance_")}
    r = np.asarray(ranks)
    for k in TOP_K:
        out[f"top{k}"] = float((r <= k).mean())
        out[f"chance_top{k}"] = float(
            np.mean([chance_top_k(gallery_size, h, k) for h in hit_counts])
        )
    out["median_rank"] = float(np.median(r))
    out["mean_hits"] = float(np.mean(hit_counts))
    return out
