"""Map readers: one class per on-disk map format, found, loaded and written back through here.

`open_source` asks each reader in `READERS`, in order, whether a folder holds its model
(`detect`); the reader named in the resolved `MapSource` then loads it (`sfmmap.load_map`)
and writes its stripped release (`strip.write_stripped`). To add a format: a class with the
`MapReader` members (typically building its arrays and calling `sfmmap.build_map`) and one
line in `READERS`.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Protocol

import numpy as np

from . import database as db
from .colmap_io import MODEL_FILES, read_model, read_points3D, read_reconstruction
from .errors import InputError
from .features import ColmapDatabase, FeatureStore
from .opensfm import OpenSfmReader
from .sfmmap import SfmMap, build_map

if TYPE_CHECKING:
    from .source import MapSource

FORMATS = ("bin", "txt")  # COLMAP's, in order of preference


@dataclass(frozen=True, eq=False)
class ReleaseEdits:
    """What a stripped release changes in the files a reader writes."""

    point3D_ids: np.ndarray  # the points kept (the stripped map's)
    drop_color: bool  # every point written black
    drop_descriptors: bool
    drop_shapes: bool  # keypoints keep their positions only
    observed_only: bool  # only keypoints that a kept point observes keep their descriptor


class MapReader(Protocol):
    """One map format: how to find it in a folder, load it, and write a stripped release."""

    name: str  # its key in READERS, recorded in MapSource.reader
    formats: tuple[str, ...]  # the MapSource.model_format values it reads and writes

    def detect(self, folder: Path) -> tuple[Path, str] | None:
        """The model folder under `folder` and its format, or None if there is none of this
        reader's; InputError for a model of its format that is partial or unreadable."""

    def load(self, source: MapSource, seed: int = 0, read_descriptors: bool = True) -> SfmMap:
        """The map `source` resolved to (`read_descriptors=False`: checked, not read)."""

    def write_release(
        self, source: MapSource, stripped: SfmMap, edits: ReleaseEdits, folder: Path
    ) -> None:
        """Write the stripped model files and database into the empty folder `folder`."""

    def model_bytes(self, folder: Path) -> int:
        """Bytes of the model files (not the database) in `folder`."""


# ---------------------------------------------------------------- COLMAP


def _present(folder: Path) -> dict[str, list[str]]:
    """Model file names present in folder, grouped by format."""
    return {
        fmt: [f"{n}.{fmt}" for n in MODEL_FILES if (folder / f"{n}.{fmt}").is_file()]
        for fmt in FORMATS
    }


def _complete_format(folder: Path) -> str | None:
    """Format with all three model files in folder (bin preferred); raise if only partial."""
    present = _present(folder)
    for fmt in FORMATS:
        if len(present[fmt]) == len(MODEL_FILES):
            return fmt
    # Partial model: report the missing file of the format that is most nearly complete.
    fmt = max(FORMATS, key=lambda f: len(present[f]))
    if not present[fmt]:
        return None
    missing = next(f"{n}.{fmt}" for n in MODEL_FILES if f"{n}.{fmt}" not in present[fmt])
    found = ", ".join(present["bin"] + present["txt"])
    raise InputError(
        folder / missing,
        f"missing (found {found}; cameras, images and points3D "
        "must all be present, in the same format)",
    )


def _numbered_submodels(sparse: Path) -> list[Path]:
    """Numbered sub-folders of sparse/ that hold model files, lowest number first."""
    if not sparse.is_dir():
        return []
    subs = [p for p in sparse.iterdir() if p.name.isdigit() and p.is_dir()]
    return [p for p in sorted(subs, key=lambda p: int(p.name)) if any(_present(p).values())]


def _kept_keypoints(sfm: SfmMap, store: FeatureStore) -> dict[int, np.ndarray]:
    """Store image id -> keypoint indices that the kept points' tracks observe."""
    by_name = store.image_ids()
    order = np.argsort(sfm.track_image_ids, kind="stable")
    ids, starts = np.unique(sfm.track_image_ids[order], return_index=True)
    groups = np.split(sfm.track_point2D_idxs[order], starts[1:]) if len(order) else []
    out = {}
    for image_id, keypoints in zip(ids.tolist(), groups, strict=True):
        store_id = by_name.get(sfm.images[image_id].name) if image_id in sfm.images else None
        if store_id is not None:
            out[store_id] = keypoints
    return out


class ColmapReader:
    """A COLMAP sparse model (cameras, images, points3D; all .bin or all .txt) and its
    database.db."""

    name = "colmap"
    formats = FORMATS

    def detect(self, folder: Path) -> tuple[Path, str] | None:
        """The model in ., sparse/ or the lowest-numbered sparse/N/, and its format."""
        sparse = folder / "sparse"
        for candidate in (folder, sparse, *_numbered_submodels(sparse)[:1]):
            fmt = _complete_format(candidate)
            if fmt:
                return candidate, fmt
        return None

    def load(self, source: MapSource, seed: int = 0, read_descriptors: bool = True) -> SfmMap:
        """The strict readers' model (each file read once) and its features, read-only."""
        model = read_model(source.model_dir, source.model_format)
        points = read_points3D(source.model_dir, source.model_format)
        return build_map(source, model, points, seed, read_descriptors=read_descriptors)

    def write_release(
        self, source: MapSource, stripped: SfmMap, edits: ReleaseEdits, folder: Path
    ) -> None:
        """pycolmap's copy of the model without the dropped points, and a copy of the database."""
        rec = read_reconstruction(source.model_dir, source.model_format)
        kept = set(edits.point3D_ids.tolist())
        for point3D_id in [p for p in rec.points3D if p not in kept]:
            rec.delete_point3D(point3D_id)
        if edits.drop_color:
            black = np.zeros(3, np.uint8)
            for point in rec.points3D.values():
                point.color = black
        (rec.write_binary if source.model_format == "bin" else rec.write_text)(str(folder))
        if source.database is None:
            return
        store = ColmapDatabase(source.database)
        keep_rows = _kept_keypoints(stripped, store) if edits.observed_only else None
        db.copy_database(
            source.database,
            folder / "database.db",
            drop_descriptors=edits.drop_descriptors,
            keep_rows=keep_rows,
            drop_shapes=edits.drop_shapes,
        )

    def model_bytes(self, folder: Path) -> int:
        """Bytes of cameras, images and points3D, in either format."""
        files = (folder / f"{n}.{e}" for n in MODEL_FILES for e in FORMATS)
        return sum(f.stat().st_size for f in files if f.is_file())


# The readers `open_source` asks, in order (hloc-style: one line per format).
READERS: dict[str, MapReader] = {
    ColmapReader.name: ColmapReader(),
    OpenSfmReader.name: OpenSfmReader(),
}


def reader_of(source: MapSource) -> MapReader:
    """The reader that resolved `source`."""
    # MapSource-like views made without source.py (the tests' namespaces) are COLMAP's.
    name = getattr(source, "reader", ColmapReader.name)
    try:
        return READERS[name]
    except KeyError:
        raise ValueError(f"no map reader {name!r} (known: {', '.join(READERS)})") from None
