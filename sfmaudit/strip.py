"""Strip attributes from a map (colour, SIFT, a seeded subsample) and write what would ship."""

from __future__ import annotations

import shutil
import tempfile
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from . import database as db
from .colmap_io import read_reconstruction
from .errors import InputError
from .sfmmap import SfmMap

STRIPPABLE = ("color", "sift", "keypoints")


@dataclass(frozen=True)
class StripSpec:
    """What to remove: colour, descriptors, keypoint shapes, and the fraction of points to keep.

    `keypoints` removes what the release setting of the attack reads beyond the paper's: the
    database's keypoint shapes (scale, orientation) and every keypoint no 3D point observes.
    """

    color: bool = False
    sift: bool = False
    keep: float = 1.0
    seed: int = 0
    keypoints: bool = False

    @classmethod
    def parse(
        cls, items: tuple[str, ...] | list[str], keep: float = 1.0, seed: int = 0
    ) -> StripSpec:
        """Parse `--strip color --strip sift --strip keep=0.5` style items (comma lists too)."""
        color = sift = keypoints = False
        for item in (part.strip() for raw in items for part in raw.split(",")):
            if item == "color" or item == "colour":
                color = True
            elif item in ("sift", "descriptors"):
                sift = True
            elif item in ("keypoints", "geometry"):
                keypoints = True
            elif item.startswith("keep="):
                try:
                    keep *= float(item[5:])
                except ValueError:
                    raise ValueError(f"bad keep fraction in '{item}'") from None
            elif item:
                raise ValueError(
                    f"unknown strip '{item}' (use color, sift, keypoints or keep=<fraction>)"
                )
        if not 0 < keep <= 1:
            raise ValueError(f"keep fraction must be in (0, 1], got {keep:g}")
        return cls(color=color, sift=sift, keep=keep, seed=seed, keypoints=keypoints)

    @property
    def label(self) -> str:
        """Short human name, e.g. 'no color, no sift, keep 50%'."""
        parts = ["no color"] * self.color + ["no sift"] * self.sift
        parts += ["no keypoints"] * (self.keypoints and not self.sift)
        parts += [f"keep {self.keep:.0%}"] if self.keep < 1 else []
        return ", ".join(parts) or "unstripped"


def keep_points(sfm: SfmMap, keep: np.ndarray) -> SfmMap:
    """The map restricted to the points at indices `keep` (sorted), tracks re-sliced."""
    lengths = sfm.track_lengths[keep]
    offsets = np.zeros(len(keep) + 1, np.int64)
    np.cumsum(lengths, out=offsets[1:])
    starts = np.repeat(sfm.track_offsets[keep] - offsets[:-1], lengths)
    elements = starts + np.arange(offsets[-1])
    return replace(
        sfm,
        point3D_ids=sfm.point3D_ids[keep],
        xyz=sfm.xyz[keep],
        rgb=None if sfm.rgb is None else sfm.rgb[keep],
        descriptors=None if sfm.descriptors is None else sfm.descriptors[keep],
        track_offsets=offsets,
        track_image_ids=sfm.track_image_ids[elements],
        track_point2D_idxs=sfm.track_point2D_idxs[elements],
    )


def subsample(num_points: int, fraction: float, seed: int) -> np.ndarray:
    """Sorted indices of round(fraction * n) points drawn without replacement from `seed`."""
    count = max(1, round(fraction * num_points))
    return np.sort(np.random.default_rng(seed).permutation(num_points)[:count])


def strip(sfm: SfmMap, spec: StripSpec) -> SfmMap:
    """A new map without the attributes `spec` removes."""
    out = sfm
    if spec.keep < 1:
        out = keep_points(out, subsample(out.num_points, spec.keep, spec.seed))
        if out.keypoints is not None:  # a subsample ships only its points' observations
            out = replace(out, keypoints=replace(out.keypoints, observed_only=True))
    if spec.color:
        out = replace(out, rgb=None)
    if spec.sift:
        out = replace(out, descriptors=None)
    if spec.sift or spec.keypoints:
        out = replace(out, keypoints=None)
    return out


# What `strip` writes: with --force, only a folder holding nothing else may be replaced.
_WRITTEN = {f"{n}.{e}" for n in ("cameras", "images", "points3D") for e in ("bin", "txt")}
_WRITTEN |= {"database.db", "rigs.bin", "frames.bin", "rigs.txt", "frames.txt"}


def _replaceable(out: Path) -> bool:
    """Whether `out` is a folder of nothing but a COLMAP model and database (a stripped map)."""
    return out.is_dir() and all(p.is_file() and p.name in _WRITTEN for p in out.iterdir())


def _check_output(out: Path, sfm: SfmMap, force: bool = False) -> None:
    """Refuse an output folder that exists non-empty (unless forced) or lies inside the input."""
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        if not force:
            raise InputError(out, "output exists and is not an empty folder (--force replaces it)")
        if not _replaceable(out):
            raise InputError(out, "--force replaces only a folder holding a COLMAP model")
    if sfm.source is not None:
        src = Path(sfm.source.model_dir).resolve()
        target = out.resolve()
        roots = {src, Path(sfm.source.origin).resolve() if "://" not in sfm.source.origin else src}
        if any(target == r or r in target.parents for r in roots if r.is_dir()):
            raise InputError(out, "output must not lie inside the input map")


def _kept_keypoints(sfm: SfmMap, database: Path) -> dict[int, np.ndarray]:
    """Database image_id -> keypoint indices that the kept points' tracks observe."""
    by_name = db.read_images(database)
    order = np.argsort(sfm.track_image_ids, kind="stable")
    ids, starts = np.unique(sfm.track_image_ids[order], return_index=True)
    groups = np.split(sfm.track_point2D_idxs[order], starts[1:]) if len(order) else []
    out = {}
    for image_id, keypoints in zip(ids.tolist(), groups, strict=True):
        row = by_name.get(sfm.images[image_id].name) if image_id in sfm.images else None
        if row is not None:
            out[row.image_id] = keypoints
    return out


def write_stripped(sfm: SfmMap, spec: StripSpec, out: Path, force: bool = False) -> None:
    """Write `strip(sfm, spec)` as a COLMAP model (+ database) in `out`, all or nothing."""
    if sfm.source is None:
        raise ValueError("the map has no source files to strip")
    _check_output(out, sfm, force)
    stripped = strip(sfm, spec)
    source = sfm.source
    rec = read_reconstruction(source.model_dir, source.model_format)
    kept = set(stripped.point3D_ids.tolist())
    for point3D_id in [p for p in rec.points3D if p not in kept]:
        rec.delete_point3D(point3D_id)
    if stripped.rgb is None:
        black = np.zeros(3, np.uint8)
        for point in rec.points3D.values():
            point.color = black
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=".sfmaudit-strip-", dir=out.parent))
    try:
        (rec.write_binary if source.model_format == "bin" else rec.write_text)(str(tmp))
        if source.database is not None:
            # A subsample, and a release without keypoint shapes, ship only observed keypoints.
            observed = spec.keep < 1 or spec.keypoints
            keep_rows = _kept_keypoints(stripped, source.database) if observed else None
            db.copy_database(
                source.database,
                tmp / "database.db",
                drop_descriptors=spec.sift,
                keep_rows=keep_rows,
                drop_shapes=spec.keypoints,
            )
        old = None
        if out.exists():
            old = Path(tempfile.mkdtemp(prefix=".sfmaudit-old-", dir=out.parent))
            out.rename(old / "model")
        tmp.rename(out)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def release_size(sfm: SfmMap, spec: StripSpec | None) -> dict[str, int] | None:
    """Bytes of the model files and database the variant would ship (written to a scratch dir)."""
    source = sfm.source
    if source is None or source.model_format not in ("bin", "txt"):
        return None
    if spec is None:
        folder, database = Path(source.model_dir), source.database
    else:
        scratch = Path(tempfile.mkdtemp(prefix=".sfmaudit-size-"))
        try:
            write_stripped(sfm, spec, scratch / "map")
            return _sizes(scratch / "map", scratch / "map" / "database.db")
        finally:
            shutil.rmtree(scratch, ignore_errors=True)
    return _sizes(folder, database)


def _sizes(folder: Path, database: Path | None) -> dict[str, int]:
    """Model bytes (cameras, images, points3D) and database bytes."""
    model = sum(
        (folder / f"{n}.{e}").stat().st_size
        for n in ("cameras", "images", "points3D")
        for e in ("bin", "txt")
        if (folder / f"{n}.{e}").is_file()
    )
    db_bytes = database.stat().st_size if database is not None and database.is_file() else 0
    return {"model_bytes": model, "database_bytes": db_bytes}
