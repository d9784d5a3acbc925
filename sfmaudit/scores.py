"""Reconstruction quality against the source photo, on exactly the crop the feature map covers."""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np

from .errors import InputError
from .render import Crop

_ASPECT_TOL = 0.01
PSNR_CAP = 100.0  # dB for a pixel-exact match, so summaries stay finite JSON


@dataclass(frozen=True)
class Scores:
    """MAE and SSIM on RGB in [0, 1], PSNR in dB (at most PSNR_CAP)."""

    mae: float
    ssim: float
    psnr: float

    def to_dict(self) -> dict[str, float]:
        """Plain dict for JSON."""
        return asdict(self)


def score(pred: np.ndarray, target: np.ndarray) -> Scores:
    """Scores of an (H, W, 3) reconstruction in [0, 1] against the target in [0, 1]."""
    # Deferred: scikit-image pulls in scipy.stats, a second of `sfmaudit --help`.
    from skimage.metrics import peak_signal_noise_ratio, structural_similarity

    if pred.shape != target.shape:
        raise ValueError(f"shape mismatch: {pred.shape} vs {target.shape}")
    pred = np.clip(pred.astype(np.float64), 0, 1)
    target = target.astype(np.float64)
    mae = float(np.abs(pred - target).mean())
    ssim = float(structural_similarity(pred, target, channel_axis=2, data_range=1.0))
    psnr = float(peak_signal_noise_ratio(target, pred, data_range=1.0)) if mae > 0 else PSNR_CAP
    return Scores(mae=mae, ssim=ssim, psnr=psnr)


def read_bgr(path: Path) -> np.ndarray:
    """The photo at `path` as COLMAP sees it: BGR uint8, EXIF orientation ignored."""
    # COLMAP reads raw pixels, ignoring EXIF orientation; so must we, or poses will not match.
    # np.fromfile + imdecode, not cv2.imread, which fails on non-ASCII paths on Windows.
    flags = cv2.IMREAD_COLOR | cv2.IMREAD_IGNORE_ORIENTATION
    data = np.fromfile(path, np.uint8) if Path(path).is_file() else None
    image = None if data is None or data.size == 0 else cv2.imdecode(data, flags)
    if image is None:
        raise InputError(path, "not a readable image")
    return image


def load_photo(path: Path, crop: Crop) -> np.ndarray:
    """The photo at `path`, scaled and cropped like the points, RGB float32 in [0, 1]."""
    image = read_bgr(path)
    h, w = image.shape[:2]
    if abs(w / h - crop.width / crop.height) > _ASPECT_TOL * crop.width / crop.height:
        raise InputError(path, f"photo is {w}x{h}, its camera is {crop.width}x{crop.height}")
    rgb = cv2.cvtColor(image, cv2.COLOR_BGR2RGB)
    return crop.apply(rgb).astype(np.float32) / 255
