"""Reconstruction quality against the source photo, on exactly the window the feature map covers."""

from __future__ import annotations

from dataclasses import asdict, dataclass
from functools import cached_property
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


# scikit-image's structural_similarity defaults (Wang et al.'s constants, a 7x7 uniform
# window, sample covariance), so every figure stays comparable with the paper's and the
# earlier reports; computed here with box filters so a photo's statistics are shared by
# every guess scored against it, and a flat guess costs no filtering at all.
_WIN = 7
_PAD = (_WIN - 1) // 2
_COV_NORM = _WIN * _WIN / (_WIN * _WIN - 1)
_C1, _C2 = 0.01**2, 0.03**2


def _box(image: np.ndarray) -> np.ndarray:
    """Mean over each pixel's 7x7 window (reflected at the border, which SSIM crops away)."""
    return cv2.boxFilter(image, -1, (_WIN, _WIN), normalize=True, borderType=cv2.BORDER_REFLECT)


@dataclass(frozen=True)
class Target:
    """A photo in [0, 1] with its local means and variances, computed once for all guesses."""

    image: np.ndarray  # (H, W, 3) float32
    mean: np.ndarray  # (H, W, 3) local means
    var: np.ndarray  # (H, W, 3) local sample variances

    @classmethod
    def of(cls, photo: np.ndarray) -> Target:
        """Prepare `photo` ((H, W, 3) in [0, 1]) for scoring."""
        # float32 filtering, float64 sums: 1.6x faster than float64 throughout, SSIM within
        # 2e-8 of it on the example's photos (values in [0, 1] keep the variances exact enough).
        image = np.asarray(photo, np.float32)
        mean = _box(image)
        return cls(image, mean, _COV_NORM * (_box(image * image) - mean * mean))

    @property
    def shape(self) -> tuple[int, ...]:
        """Shape of the photo."""
        return self.image.shape

    @cached_property
    def mean_sq_c1(self) -> np.ndarray:
        """uy² + C1 of SSIM's luminance denominator, the photo's share."""
        return self.mean * self.mean + np.float32(_C1)

    @cached_property
    def var_c2(self) -> np.ndarray:
        """σy² + C2 of SSIM's contrast denominator, the photo's share."""
        return self.var + np.float32(_C2)


def _crop_mean(ssim_map: np.ndarray) -> float:
    """Mean of an SSIM map without the window's radius at the border (as scikit-image)."""
    return _mean(ssim_map[_PAD:-_PAD, _PAD:-_PAD])


def _mean(values: np.ndarray) -> float:
    """Mean accumulated in float64."""
    return float(values.mean(dtype=np.float64))


def _finish(mae: float, mse: float, ssim: float) -> Scores:
    """Scores from the error sums; an exact match gets PSNR_CAP."""
    psnr = PSNR_CAP if mse <= 0 else min(PSNR_CAP, float(10 * np.log10(1 / mse)))
    return Scores(mae=mae, ssim=ssim, psnr=psnr if mae > 0 else PSNR_CAP)


def _errors(x: np.ndarray, target: Target) -> tuple[float, float]:
    """Mean absolute and mean squared error of `x` against the photo."""
    diff = x - target.image
    mse = _mean(np.square(diff))
    return _mean(np.abs(diff, out=diff)), mse


def score(pred: np.ndarray, target: np.ndarray | Target) -> Scores:
    """Scores of an (H, W, 3) reconstruction in [0, 1] against the target in [0, 1]."""
    target = target if isinstance(target, Target) else Target.of(target)
    if pred.shape != target.shape:
        raise ValueError(f"shape mismatch: {pred.shape} vs {target.shape}")
    x = np.clip(pred, 0, 1, dtype=np.float32)
    ux = _box(x)
    uxx, uxy = _box(x * x), _box(x * target.image)
    # SSIM = (2 ux uy + C1)(2 σxy + C2) / ((ux² + uy² + C1)(σx² + σy² + C2)), each factor
    # built in place over the box filters' outputs: a 512² map is several passes fewer.
    luminance = ux * target.mean
    uxy -= luminance  # σxy / COV
    uxy *= np.float32(2 * _COV_NORM)
    uxy += np.float32(_C2)
    luminance *= np.float32(2)
    luminance += np.float32(_C1)
    luminance *= uxy  # the numerator
    ux *= ux
    uxx -= ux  # σx² / COV
    uxx *= np.float32(_COV_NORM)
    uxx += target.var_c2
    ux += target.mean_sq_c1
    ux *= uxx  # the denominator
    luminance /= ux
    return _finish(*_errors(x, target), _crop_mean(luminance))


def score_flat(colour: np.ndarray, target: Target) -> Scores:
    """Scores of a flat image of one RGB colour in [0, 1]: no variance, so no filtering."""
    c = np.clip(np.asarray(colour, np.float64), 0, 1).astype(np.float32).reshape(1, 1, 3)
    ssim_map = target.mean * (2 * c)
    ssim_map += np.float32(_C1)
    ssim_map *= np.float32(_C2)
    den = target.mean_sq_c1 + c * c
    den *= target.var_c2
    ssim_map /= den
    return _finish(*_errors(np.broadcast_to(c, target.shape), target), _crop_mean(ssim_map))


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
