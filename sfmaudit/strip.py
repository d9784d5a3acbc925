"""Strip attributes from a map (colour, SIFT, a seeded subsample) and write what would ship."""

from __future__ import annotations

import shutil
import tempfile
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Protocol

import numpy as np

from .errors import InputError
from .files import replace_folder
from .readers import MapReader, ReleaseEdits, reader_of
from .sfmmap import SfmMap


class Strip(Protocol):
    """One step of a release: what it removes or changes, and how it names itself."""

    token: str  # how `--strip` names it
    label: str  # how reports name it, e.g. "no color"
    removes: frozenset[str]  # attributes it takes away: "C" colour, "D" descriptors, "K" shapes
    alters: bool  # whether it changes the points or values it keeps (no image may be shared)
    order: int  # steps apply in this order (a subsample first)

    @property
    def fingerprint(self) -> str:
        """What it does, parameters included: two steps with one fingerprint are the same."""

    def covers(self, other: Strip) -> bool:
        """Whether it strips at least what `other` strips (so its map holds less)."""

    def apply(self, sfm: SfmMap) -> SfmMap:
        """The map without what it strips."""

    def release(self, edits: ReleaseEdits) -> ReleaseEdits:
        """What it changes in the files a release ships (the reader writes them)."""


@dataclass(frozen=True)
class DropAttribute:
    """Removes an attribute: colour, descriptors (and with them keypoint shapes), or shapes.

    `edits`: the `ReleaseEdits` flags it sets in the written release.
    """

    token: str
    label: str
    removes: frozenset[str]
    edits: frozenset[str] = frozenset()
    alters: bool = False
    order: int = 1

    @property
    def fingerprint(self) -> str:
        """The token: it has no parameters."""
        return self.token

    def covers(self, other: Strip) -> bool:
        """A strip that removes some of the attributes it removes (nothing: not an attribute
        strip, e.g. a subsample)."""
        return bool(other.removes) and other.removes <= self.removes

    def apply(self, sfm: SfmMap) -> SfmMap:
        """The map without the attribute."""
        out = sfm
        if "C" in self.removes:
            out = replace(out, rgb=None)
        if "D" in self.removes:
            out = replace(out, descriptors=None, own_descriptors=None)
        if "K" in self.removes:
            out = replace(out, keypoints=None)
        return out

    def release(self, edits: ReleaseEdits) -> ReleaseEdits:
        """Its flags set."""
        return replace(edits, **dict.fromkeys(self.edits, True))


@dataclass(frozen=True)
class Subsample:
    """Keeps a seeded random fraction of the points (the fractions of one seed are nested)."""

    keep: float
    seed: int = 0
    token: str = "keep"
    removes: frozenset[str] = frozenset()
    alters: bool = True
    order: int = 0

    @property
    def label(self) -> str:
        """e.g. 'keep 50%'."""
        return f"keep {self.keep:.0%}"

    @property
    def fingerprint(self) -> str:
        """Fraction and seed."""
        return f"keep={self.keep!r}@{self.seed}"

    def covers(self, other: Strip) -> bool:
        """A subsample of no more points with the same seed (a subset of its points)."""
        return isinstance(other, Subsample) and other.seed == self.seed and self.keep <= other.keep

    def apply(self, sfm: SfmMap) -> SfmMap:
        """The map restricted to the subsample; its keypoints to the points' observations."""
        out = keep_points(sfm, subsample(sfm.num_points, self.keep, self.seed))
        if out.keypoints is not None:  # a subsample ships only its points' observations
            out = replace(out, keypoints=replace(out.keypoints, observed_only=True))
        return out

    def release(self, edits: ReleaseEdits) -> ReleaseEdits:
        """Only the kept points' observed keypoints keep their descriptors."""
        return replace(edits, observed_only=True)


@dataclass(frozen=True)
class DropUnmatched:
    """Keeps the shapes of observed keypoints and drops the keypoints no 3D point uses.

    What `--strip keypoints` does beside dropping the shapes: apart, it bounds what shapes
    inferred from context (the paper's setting) can reach.
    """

    token: str = "unmatched"
    label: str = "no unmatched keypoints"
    removes: frozenset[str] = frozenset("U")
    alters: bool = True  # the release attack reads fewer keypoints: no image may be shared
    order: int = 1

    @property
    def fingerprint(self) -> str:
        """The token: it has no parameters."""
        return self.token

    def covers(self, other: Strip) -> bool:
        """Itself only."""
        return other.fingerprint == self.fingerprint

    def apply(self, sfm: SfmMap) -> SfmMap:
        """The map whose keypoint store serves only observed keypoints."""
        if sfm.keypoints is None:
            return sfm
        return replace(sfm, keypoints=replace(sfm.keypoints, observed_only=True))

    def release(self, edits: ReleaseEdits) -> ReleaseEdits:
        """Only observed keypoints keep their rows."""
        return replace(edits, observed_only=True)


COLOR = DropAttribute("color", "no color", frozenset("C"), frozenset({"drop_color"}))
SIFT = DropAttribute("sift", "no sift", frozenset("DKU"), frozenset({"drop_descriptors"}))
KEYPOINTS = DropAttribute(
    "keypoints", "no keypoints", frozenset("KU"), frozenset({"drop_shapes", "observed_only"})
)
UNMATCHED = DropUnmatched()

# token -> the step it names (hloc-style: one line per strip); `keep=F` is parsed apart.
STRIPS: dict[str, Strip] = {
    "color": COLOR,
    "colour": COLOR,
    "sift": SIFT,
    "descriptors": SIFT,
    "keypoints": KEYPOINTS,
    "geometry": KEYPOINTS,
    "unmatched": UNMATCHED,
}


def check_keep(keep: float) -> float:
    """`keep` if it is a fraction in (0, 1]; ValueError otherwise."""
    if not 0 < keep <= 1:
        raise ValueError(f"keep fraction must be in (0, 1], got {keep:g}")
    return keep


class StripSpec:
    """A release: the composition of strip steps (colour, descriptors, shapes, a subsample...).

    `StripSpec(color=True, keep=0.5)` names the built-in steps; `steps` adds any registered
    others. Two specs with the same steps are equal, whatever order they were given in.
    """

    __slots__ = ("steps",)

    def __init__(
        self,
        color: bool = False,
        sift: bool = False,
        keep: float = 1.0,
        seed: int = 0,
        keypoints: bool = False,
        steps: tuple[Strip, ...] = (),
    ):
        chosen = [COLOR] * color + [SIFT] * sift + [KEYPOINTS] * keypoints + list(steps)
        if keep < 1:
            chosen.append(Subsample(check_keep(keep), seed))
        unique = {s.fingerprint: s for s in chosen}
        ordered = sorted(unique.values(), key=lambda s: (s.order, s.fingerprint))
        object.__setattr__(self, "steps", tuple(ordered))

    def __setattr__(self, name, value):
        raise AttributeError("StripSpec is immutable")

    def __eq__(self, other: object) -> bool:
        return isinstance(other, StripSpec) and self.fingerprint == other.fingerprint

    def __hash__(self) -> int:
        return hash(self.fingerprint)

    def __repr__(self) -> str:
        return f"StripSpec({self.fingerprint or 'unstripped'})"

    def __reduce__(self):
        return (StripSpec, (False, False, 1.0, 0, False, self.steps))

    @classmethod
    def parse(
        cls, items: tuple[str, ...] | list[str], keep: float = 1.0, seed: int = 0
    ) -> StripSpec:
        """Parse `--strip color --strip sift --strip keep=0.5` style items (comma lists too)."""
        steps: list[Strip] = []
        for item in (part.strip() for raw in items for part in raw.split(",")):
            if item.startswith("keep="):
                try:
                    keep *= float(item[5:])
                except ValueError:
                    raise ValueError(f"bad keep fraction in '{item}'") from None
            elif item in STRIPS:
                steps.append(STRIPS[item])
            elif item:
                names = ", ".join(dict.fromkeys(s.token for s in STRIPS.values()))
                raise ValueError(f"unknown strip '{item}' (use {names} or keep=<fraction>)")
        return cls(keep=check_keep(keep), seed=seed, steps=tuple(steps))

    @property
    def fingerprint(self) -> str:
        """Every step's fingerprint: what decides the release."""
        return "+".join(s.fingerprint for s in self.steps)

    @property
    def content(self) -> tuple[str, ...]:
        """The steps that change the points or values kept: variants alike here share images."""
        return tuple(s.fingerprint for s in self.steps if s.alters)

    @property
    def removes(self) -> frozenset[str]:
        """Every attribute it removes."""
        return frozenset().union(*(s.removes for s in self.steps))

    def covers(self, other: StripSpec) -> bool:
        """Whether every step of `other` is covered by one of its own (it holds less)."""
        return all(any(mine.covers(s) for mine in self.steps) for s in other.steps)

    @property
    def color(self) -> bool:
        """Whether colour is removed."""
        return "C" in self.removes

    @property
    def sift(self) -> bool:
        """Whether descriptors are removed."""
        return "D" in self.removes

    @property
    def keypoints(self) -> bool:
        """Whether the keypoint-shape strip is one of its steps (with sift it is implied)."""
        return KEYPOINTS in self.steps

    @property
    def keep(self) -> float:
        """The fraction of points kept."""
        return min((s.keep for s in self.steps if isinstance(s, Subsample)), default=1.0)

    @property
    def seed(self) -> int:
        """The subsample's seed (0 without one)."""
        return next((s.seed for s in self.steps if isinstance(s, Subsample)), 0)

    @property
    def tokens(self) -> list[str]:
        """`--strip` items that give it back (a subsample is --keep), covered steps left out."""
        return [s.token for s in self._shown() if not isinstance(s, Subsample)]

    def _shown(self) -> list[Strip]:
        """Its steps in label order, without those another covers (no sift implies no shapes)."""
        shown = [
            s
            for s in self.steps
            if not any(o is not s and o.covers(s) and not s.covers(o) for o in self.steps)
        ]
        return sorted(shown, key=lambda s: (isinstance(s, Subsample), _rank(s)))

    @property
    def label(self) -> str:
        """Short human name, e.g. 'no color, no sift, keep 50%'."""
        return ", ".join(s.label for s in self._shown()) or "unstripped"


def _rank(step: Strip) -> int:
    """Where a step's label goes: the registry's order (colour, sift, keypoints, others)."""
    tokens = list(dict.fromkeys(s.token for s in STRIPS.values()))
    return tokens.index(step.token) if step.token in tokens else len(tokens)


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
    """A new map without what `spec`'s steps remove."""
    out = sfm
    for step in spec.steps:
        out = step.apply(out)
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


def write_stripped(sfm: SfmMap, spec: StripSpec, out: Path, force: bool = False) -> None:
    """Write `strip(sfm, spec)` in the source's format (+ database) in `out`, all or nothing."""
    if sfm.source is None:
        raise ValueError("the map has no source files to strip")
    _check_output(out, sfm, force)
    stripped = strip(sfm, spec)
    # A map whose points share one colour carries none (sfmmap): it too ships black.
    edits = ReleaseEdits(stripped.point3D_ids, stripped.rgb is None, False, False, False)
    for step in spec.steps:
        edits = step.release(edits)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=".sfmaudit-strip-", dir=out.parent))
    try:
        reader_of(sfm.source).write_release(sfm.source, stripped, edits, tmp)
        replace_folder(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def release_size(sfm: SfmMap, spec: StripSpec | None) -> dict[str, int] | None:
    """Bytes of the model files and database the variant would ship (written to a scratch dir)."""
    source = sfm.source
    reader = None if source is None else reader_of(source)
    if reader is None or source.model_format not in reader.formats:
        return None
    if spec is None:
        return _sizes(reader, Path(source.model_dir), source.database)
    scratch = Path(tempfile.mkdtemp(prefix=".sfmaudit-size-"))
    try:
        write_stripped(sfm, spec, scratch / "map")
        return _sizes(reader, scratch / "map", scratch / "map" / "database.db")
    finally:
        shutil.rmtree(scratch, ignore_errors=True)


def _sizes(reader: MapReader, folder: Path, database: Path | None) -> dict[str, int]:
    """Model bytes (the reader's model files) and database bytes."""
    db_bytes = database.stat().st_size if database is not None and database.is_file() else 0
    return {"model_bytes": reader.model_bytes(folder), "database_bytes": db_bytes}
