"""Reconstruction quality against the source photo, on exactly the window the feature map covers.

`score` and `score_flat` give a guess's value by every image metric of the registry
(metrics.py); this module holds the photo's shared statistics (`Target`), what one guess shares
between its metrics (`Guess`) and the kernels of the built-in metrics: SSIM, MAE and PSNR.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import cv2
import numpy as np

from .errors import InputError
from .render import Crop

_ASPECT_TOL = 0.01
PSNR_CAP = 100.0  # dB for a pixel-exact match, so summaries stay finite JSON


@dataclass(frozen=True, init=False, repr=False)
class Scores:
    """One guess's value by every image metric: `scores.ssim` or `scores["ssim"]`.

    MAE and SSIM on RGB in [0, 1], PSNR in dB (at most PSNR_CAP); see metrics.py for the rest.
    """

    values: dict[str, float]

    def __init__(self, **values: float):
        object.__setattr__(self, "values", values)

    def __getattr__(self, name: str) -> float:
        """A metric's value as an attribute, e.g. `scores.mae`."""
        # Through __dict__: while unpickling, `values` is not set yet and must not recurse.
        try:
            return self.__dict__["values"][name]
        except KeyError:
            raise AttributeError(f"no metric {name!r} in these scores") from None

    def __getitem__(self, name: str) -> float:
        """A metric's value by name."""
        return self.values[name]

    def to_dict(self) -> dict[str, float]:
        """Plain dict for JSON: every image metric registered when it was scored."""
        return dict(self.values)

    def __repr__(self) -> str:
        """`Scores(ssim=..., mae=..., psnr=...)`, as they are built."""
        values = ", ".join(f"{name}={value!r}" for name, value in self.values.items())
        return f"Scores({values})"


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


@dataclass(frozen=True, eq=False)
class Guess:
    """One guess at the photo as the image metrics see it, with what they share computed once."""

    image: np.ndarray  # (H, W, 3) float32 in [0, 1], read-only (a flat guess: a broadcast view)
    target: Target
    colour: np.ndarray | None = None  # a flat guess's (1, 1, 3) float32 colour (the fast paths)

    @cached_property
    def errors(self) -> tuple[float, float]:
        """Mean absolute and mean squared error against the photo (MAE and PSNR share them)."""
        diff = self.image - self.target.image
        mse = _mean(np.square(diff))
        return _mean(np.abs(diff, out=diff)), mse


def _crop_mean(ssim_map: np.ndarray) -> float:
    """Mean of an SSIM map without the window's radius at the border (as scikit-image)."""
    return _mean(ssim_map[_PAD:-_PAD, _PAD:-_PAD])


def _mean(values: np.ndarray) -> float:
    """Mean accumulated in float64."""
    return float(values.mean(dtype=np.float64))


def ssim(guess: Guess) -> float:
    """Mean SSIM of the guess, from box filters over it and the photo's shared statistics."""
    x, target = guess.image, guess.target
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
    return _crop_mean(luminance)


def ssim_flat(guess: Guess) -> float:
    """Mean SSIM of a flat guess: it has no variance, so no filtering."""
    c, target = guess.colour, guess.target
    ssim_map = target.mean * (2 * c)
    ssim_map += np.float32(_C1)
    ssim_map *= np.float32(_C2)
    den = target.mean_sq_c1 + c * c
    den *= target.var_c2
    ssim_map /= den
    return _crop_mean(ssim_map)


def mae(guess: Guess) -> float:
    """Mean absolute error on RGB in [0, 1]."""
    return guess.errors[0]


def psnr(guess: Guess) -> float:
    """PSNR in dB on RGB in [0, 1]; an exact match gets PSNR_CAP."""
    absolute, squared = guess.errors
    if not (absolute > 0 and squared > 0):
        return PSNR_CAP
    return min(PSNR_CAP, float(10 * np.log10(1 / squared)))


def score(pred: np.ndarray, target: np.ndarray | Target) -> Scores:
    """Scores of an (H, W, 3) reconstruction in [0, 1] against the target in [0, 1]."""
    target = target if isinstance(target, Target) else Target.of(target)
    if pred.shape != target.shape:
        raise ValueError(f"shape mismatch: {pred.shape} vs {target.shape}")
    x = np.clip(pred, 0, 1, dtype=np.float32)
    x.flags.writeable = False  # shared by every metric: none may change it for the next
    return _measure(Guess(x, target))


def score_flat(colour: np.ndarray, target: Target) -> Scores:
    """Scores of a flat image of one RGB colour in [0, 1], by each metric's fast path."""
    c = np.clip(np.asarray(colour, np.float64), 0, 1).astype(np.float32).reshape(1, 1, 3)
    return _measure(Guess(np.broadcast_to(c, target.shape), target, c))


def _measure(guess: Guess) -> Scores:
    """The guess by every registered image metric."""
    # metrics.py registers this module's kernels, so it imports this module: read it here.
    from .metrics import IMAGE, of_kind

    return Scores(**{m.name: m.measure(guess) for m in of_kind(IMAGE)})


MAX_PHOTO_PIXELS = 1 << 27  # 134 megapixels: past any camera an SfM map is made with
REDUCE_MARGIN = 2  # a reduced decode keeps at least twice the pixels it is scored at
_REDUCED = {
    8: cv2.IMREAD_REDUCED_COLOR_8,
    4: cv2.IMREAD_REDUCED_COLOR_4,
    2: cv2.IMREAD_REDUCED_COLOR_2,
}
_JPEG_SOF = {0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF}


def _jpeg_size(head: bytes) -> tuple[int, int] | None:
    """(width, height) from a JPEG's frame header, walking the markers before it."""
    at = 2
    while at + 9 <= len(head):
        if head[at] != 0xFF:
            return None
        marker = head[at + 1]
        if marker == 0xFF:  # fill byte
            at += 1
            continue
        if marker in (0x01, *range(0xD0, 0xD8)):  # markers without a length
            at += 2
            continue
        if marker in _JPEG_SOF:
            return int.from_bytes(head[at + 7 : at + 9], "big"), int.from_bytes(
                head[at + 5 : at + 7], "big"
            )
        at += 2 + int.from_bytes(head[at + 2 : at + 4], "big")
    return None


def _pil_size(path: Path) -> tuple[int, int] | None:
    """(width, height) by Pillow's lazy open, where Pillow is installed (it reads the header)."""
    try:
        from PIL import Image
    except ImportError:
        return None
    try:
        with Image.open(path) as image:
            return image.size
    except Exception:  # a format Pillow cannot size: OpenCV's own limit decides
        return None


def photo_size(path: Path, head: bytes | None = None) -> tuple[int, int] | None:
    """(width, height) of a photo from its header, without decoding it (None: unknown)."""
    if head is None:
        with open(path, "rb") as f:
            head = f.read(1 << 16)
    if head[:3] == b"\xff\xd8\xff":
        found = _jpeg_size(head)
        if found is None and len(head) >= 1 << 16:  # a long EXIF block: the frame comes later
            with open(path, "rb") as f:
                found = _jpeg_size(f.read(1 << 22))
        return found
    if head[:8] == b"\x89PNG\r\n\x1a\n" and len(head) >= 24:
        return int.from_bytes(head[16:20], "big"), int.from_bytes(head[20:24], "big")
    return _pil_size(path)


def check_photo_size(path: Path, size: tuple[int, int] | None) -> None:
    """Raise InputError for a photo over MAX_PHOTO_PIXELS, before anything decodes it."""
    if size is not None and size[0] * size[1] > MAX_PHOTO_PIXELS:
        w, h = size
        raise InputError(
            path,
            f"photo is {w}x{h} ({w * h / 1e6:.0f} megapixels), over the "
            f"{MAX_PHOTO_PIXELS / 1e6:.0f}-megapixel limit: not decoded",
        )


def _reduction(size: tuple[int, int] | None, jpeg: bool, need: tuple[int, int] | None) -> int:
    """The JPEG decoder's reduction (1, 2, 4 or 8) that still keeps REDUCE_MARGIN x `need`."""
    if not jpeg or size is None or need is None:
        return 1
    for factor in (8, 4, 2):
        if all(s // factor >= REDUCE_MARGIN * n for s, n in zip(size, need, strict=True)):
            return factor
    return 1


def read_bgr(path: Path, need: tuple[int, int] | None = None) -> np.ndarray:
    """The photo at `path` as COLMAP sees it: BGR uint8, EXIF orientation ignored.

    `need` (width, height): the pixels it will be scaled to; a JPEG far larger is decoded
    reduced (libjpeg scales in the DCT), so a 50-megapixel photo scored at 256 px costs its
    eighth. A photo over MAX_PHOTO_PIXELS by its header is refused before decoding.
    """
    # COLMAP reads raw pixels, ignoring EXIF orientation; so must we, or poses will not match.
    # np.fromfile + imdecode, not cv2.imread, which fails on non-ASCII paths on Windows.
    if not Path(path).is_file():
        raise InputError(path, "not a readable image")
    with open(path, "rb") as f:
        head = f.read(1 << 16)
    size = photo_size(path, head)
    check_photo_size(path, size)  # before the file is read whole, let alone decoded
    data = np.fromfile(path, np.uint8)
    if data.size == 0:
        raise InputError(path, "not a readable image")
    factor = _reduction(size, head[:3] == b"\xff\xd8\xff", need)
    flags = (_REDUCED[factor] if factor > 1 else cv2.IMREAD_COLOR) | cv2.IMREAD_IGNORE_ORIENTATION
    try:
        image = cv2.imdecode(data, flags)
    except cv2.error:  # OpenCV's own limits (2^30 pixels) on a format with no header read
        image = None
    if image is None:
        raise InputError(path, "not a readable image")
    return image


def load_photo(path: Path, crop: Crop) -> np.ndarray:
    """The photo at `path`, scaled and cropped like the points, RGB float32 in [0, 1]."""
    image = read_bgr(path, (crop.resized_w, crop.resized_h))
    h, w = image.shape[:2]
    if abs(w / h - crop.width / crop.height) > _ASPECT_TOL * crop.width / crop.height:
        raise InputError(path, f"photo is {w}x{h}, its camera is {crop.width}x{crop.height}")
    rgb = cv2.cvtColor(image, cv2.COLOR_BGR2RGB)
    return crop.apply(rgb).astype(np.float32) / 255
