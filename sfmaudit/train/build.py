"""Training scenes: pycolmap SfM on photo folders, cached as one compact .npz per scene.

The cache holds what sampling needs and nothing else: points (xyz, colour), CSR tracks, the
SIFT descriptor of every track observation (uint8), cameras, poses, image names and the path of
the photo folder. Photos are never copied; the SfM work folder (database) is deleted once cached.
"""

from __future__ import annotations

import hashlib
import json
import shutil
import tempfile
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import pycolmap

from .. import database as db
from ..colmap_io import read_points3D, read_reconstruction
from ..errors import InputError
from ..files import atomic_path, atomic_write

CACHE_FORMAT = 1
RETRY_BELOW = 0.6  # registered fraction under which mapping is retried with relaxed settings
IMAGE_EXTS = (".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".webp")


@dataclass(frozen=True)
class BuildOptions:
    """SfM settings; the defaults finish the 14 shared scenes in well under 30 min on 2 cores."""

    max_features: int = 4096
    max_image_size: int = 1024
    exhaustive_max: int = 150  # more: sequential matching in file-name order (video frames)
    overlap: int = 15
    camera_mode: str = "auto"  # auto | single | per-image
    threads: int = -1
    seed: int = 0
    reuse_model: bool = True  # a folder with sparse/0 + database.db is cached as it is


@dataclass(frozen=True)
class BuildResult:
    """What one scene's build produced."""

    scene: str
    images: int
    registered: int
    points: int
    mean_track: float
    seconds: float
    skipped: bool = False
    how: str = "sfm"


@contextmanager
def quiet_colmap(quiet: bool = True) -> Iterator[None]:
    """Silence COLMAP's INFO/WARNING log lines for the duration."""
    before = pycolmap.logging.minloglevel
    pycolmap.logging.minloglevel = 2 if quiet else before
    try:
        yield
    finally:
        pycolmap.logging.minloglevel = before


def list_images(folder: Path) -> list[str]:
    """Photo file names in `folder`, sorted (sequential matching relies on this order)."""
    return sorted(p.name for p in folder.iterdir() if p.suffix.lower() in IMAGE_EXTS)


def _camera_key(path: Path) -> tuple:
    """Image size and EXIF make/model/focal: photos with one key share one camera."""
    from PIL import Image  # scikit-image's dependency; reads the header only

    with Image.open(path) as im:
        exif = im.getexif()
        focal = exif.get_ifd(0x8769).get(0x920A)
        return (
            im.size,
            exif.get(0x010F),
            exif.get(0x0110),
            None if focal is None else float(focal),
        )


def camera_mode(folder: Path, names: list[str], mode: str) -> pycolmap.CameraMode:
    """SINGLE when every photo has the same size and EXIF camera, else PER_IMAGE."""
    if mode == "single":
        return pycolmap.CameraMode.SINGLE
    if mode == "per-image":
        return pycolmap.CameraMode.PER_IMAGE
    keys = {_camera_key(folder / n) for n in names}
    return pycolmap.CameraMode.SINGLE if len(keys) == 1 else pycolmap.CameraMode.PER_IMAGE


def run_sfm(images_dir: Path, work: Path, opts: BuildOptions) -> tuple[Path, Path]:
    """Extract, match and map (again, relaxed, if too few register); best model and database."""
    names = list_images(images_dir)
    if len(names) < 2:
        raise InputError(images_dir, f"{len(names)} photos: SfM needs at least 2")
    pycolmap.set_random_seed(opts.seed)
    database = work / "database.db"
    extract = pycolmap.FeatureExtractionOptions(num_threads=opts.threads)
    extract.max_image_size = opts.max_image_size
    extract.sift.max_num_features = opts.max_features
    extract.sift.max_num_orientations = 1  # a second orientation duplicates bytes, not points
    pycolmap.extract_features(
        database,
        images_dir,
        image_names=names,
        camera_mode=camera_mode(images_dir, names, opts.camera_mode),
        reader_options=pycolmap.ImageReaderOptions(camera_model="SIMPLE_RADIAL"),
        extraction_options=extract,
        device=pycolmap.Device.cpu,
    )
    matching = pycolmap.FeatureMatchingOptions(num_threads=opts.threads)
    verify = pycolmap.TwoViewGeometryOptions()
    verify.ransac.random_seed = opts.seed
    if len(names) <= opts.exhaustive_max:
        pycolmap.match_exhaustive(
            database, matching, verification_options=verify, device=pycolmap.Device.cpu
        )
    else:
        pairing = pycolmap.SequentialPairingOptions(overlap=opts.overlap, quadratic_overlap=True)
        pycolmap.match_sequential(
            database, matching, pairing, verification_options=verify, device=pycolmap.Device.cpu
        )
    best = _map(database, images_dir, work / "sparse", opts, relaxed=False)
    if best is None or best[1] < RETRY_BELOW * len(names):
        # Wide-baseline object scenes (turntable-like) fail COLMAP's default initialisation.
        retry = _map(database, images_dir, work / "relaxed", opts, relaxed=True)
        best = retry if retry and (best is None or retry[1] > best[1]) else best
    if best is None:
        raise InputError(images_dir, "SfM registered no model")
    return best[0], database


def _map(
    database: Path, images_dir: Path, out: Path, opts: BuildOptions, relaxed: bool
) -> tuple[Path, int] | None:
    """Incremental mapping into `out`; the largest model's folder and its registered count."""
    mapping = pycolmap.IncrementalPipelineOptions(num_threads=opts.threads, random_seed=opts.seed)
    mapping.min_model_size = 3  # small object scenes have fewer than COLMAP's default 10 photos
    if relaxed:
        mapping.min_num_matches = 10
        mapping.mapper.init_min_tri_angle = 4
        mapping.mapper.init_min_num_inliers = 50
        mapping.mapper.abs_pose_min_num_inliers = 15
        mapping.mapper.abs_pose_min_inlier_ratio = 0.15
    out.mkdir(parents=True, exist_ok=True)
    recs = pycolmap.incremental_mapping(database, images_dir, out, options=mapping)
    if not recs:
        return None
    best = max(recs, key=lambda k: recs[k].num_reg_images())
    return out / str(best), recs[best].num_reg_images()


def _track_descriptors(database: Path, rec: pycolmap.Reconstruction, points) -> np.ndarray:
    """The SIFT descriptor of every track element, (E, 128) uint8, in track order."""
    by_name = db.read_images(database)
    to_db = {i: by_name[im.name].image_id for i, im in rec.images.items()}
    tables = db.read_descriptors(database, set(to_db.values()))
    out = np.zeros((len(points.track_image_ids), 128), np.uint8)
    for image_id in np.unique(points.track_image_ids):
        sel = points.track_image_ids == image_id
        table = tables.get(to_db.get(int(image_id), -1))
        if table is None:
            raise InputError(database, f"no SIFT descriptors for image_id {image_id}")
        idx = points.track_point2D_idxs[sel]
        if idx.max() >= len(table):
            raise InputError(database, f"image_id {image_id}: keypoint {idx.max()} out of range")
        out[sel] = table[idx]
    return out


def write_cache(model_dir: Path, database: Path, images_dir: Path, out: Path) -> dict:
    """Write `out/scene.npz` and then `out/scene.json` (its presence marks a finished build)."""
    rec = read_reconstruction(model_dir, "bin")
    points = read_points3D(model_dir, "bin")
    images = {i: im for i, im in rec.images.items() if im.has_pose}
    if not images or points.point3D_ids.size == 0:
        raise InputError(model_dir, "model has no registered images or no points")
    ids = np.array(sorted(images), np.int64)
    poses = np.stack([np.asarray(images[i].cam_from_world().matrix()) for i in ids])
    out.mkdir(parents=True, exist_ok=True)
    with atomic_path(out / "scene.npz") as tmp:
        np.savez_compressed(
            tmp,
            point3D_ids=points.point3D_ids,
            xyz=points.xyz,
            rgb=points.rgb,
            track_offsets=points.track_offsets,
            track_image_ids=points.track_image_ids.astype(np.int32),
            track_point2D_idxs=points.track_point2D_idxs.astype(np.int32),
            track_descriptors=_track_descriptors(database, rec, points),
            image_ids=ids,
            cam_from_world=poses,
        )
    lengths = np.diff(points.track_offsets)
    meta = {
        "format": CACHE_FORMAT,
        "images_dir": str(images_dir.resolve()),
        "cameras": [
            {
                "camera_id": c,
                "model": cam.model.name,
                "width": cam.width,
                "height": cam.height,
                "params": [float(p) for p in cam.params],
            }
            for c, cam in sorted(rec.cameras.items())
        ],
        "images": [
            {"image_id": int(i), "name": images[i].name, "camera_id": int(images[i].camera_id)}
            for i in ids
        ],
        "num_images": len(list_images(images_dir)) if images_dir.is_dir() else len(rec.images),
        "points": int(points.point3D_ids.size),
        "mean_track": float(lengths.mean()),
    }
    return meta


def _finish(out: Path, meta: dict) -> None:
    """Write scene.json atomically: a scene counts as built once it exists."""
    atomic_write(out / "scene.json", json.dumps(meta, indent=1) + "\n")


def is_built(out: Path, fingerprint: str | None = None) -> bool:
    """Whether `out` holds a finished cache of the current format (and of these inputs)."""
    try:
        meta = json.loads((out / "scene.json").read_text())
    except (OSError, ValueError):
        return False
    fresh = fingerprint is None or meta.get("fingerprint") == fingerprint
    return meta.get("format") == CACHE_FORMAT and (out / "scene.npz").is_file() and fresh


def fingerprint(scene_dir: Path, opts: BuildOptions) -> str:
    """Digest of the inputs (photo and model file names, sizes, times) and the options."""
    files = [scene_dir / "images" / n for n in list_images(scene_dir / "images")]
    model = _existing_model(scene_dir) if opts.reuse_model else None
    if model is not None:
        files += sorted(model.iterdir()) + [scene_dir / "database.db"]
    stats = [
        (str(f.relative_to(scene_dir)), f.stat().st_size, f.stat().st_mtime_ns)
        for f in files
        if f.is_file()
    ]
    settings = asdict(opts) | {"threads": None}  # the thread count does not change the result
    blob = json.dumps([stats, settings]).encode()
    return hashlib.sha256(blob).hexdigest()


def _existing_model(scene_dir: Path) -> Path | None:
    """A user's own reconstruction in the folder (sparse/0 or sparse/), if complete."""
    for cand in (scene_dir / "sparse" / "0", scene_dir / "sparse"):
        if all((cand / f"{n}.bin").is_file() for n in ("cameras", "images", "points3D")):
            return cand
    return None


def build_scene(
    scene_dir: Path,
    cache_dir: Path,
    opts: BuildOptions,
    force: bool = False,
    keep_project: bool = False,
) -> BuildResult:
    """Build `<scene>/images/` into `cache_dir/<scene>/`, or skip it if built from these inputs.

    `keep_project` also keeps the SfM's database and model as `cache_dir/<scene>/project/`
    (`database.db`, `sparse/0`), a COLMAP project that `sfmaudit scan --images` reads.
    """
    out = cache_dir / scene_dir.name
    images_dir = scene_dir / "images"
    digest = fingerprint(scene_dir, opts)
    if is_built(out, digest) and not force:
        return _result(scene_dir.name, json.loads((out / "scene.json").read_text()), True)
    start = time.perf_counter()
    model = _existing_model(scene_dir) if opts.reuse_model else None
    if model is not None and (scene_dir / "database.db").is_file():
        meta = write_cache(model, scene_dir / "database.db", images_dir, out)
        how = "existing model"
    else:
        cache_dir.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryDirectory(prefix=f".{scene_dir.name}-", dir=cache_dir) as work:
            model, database = run_sfm(images_dir, Path(work), opts)
            meta = write_cache(model, database, images_dir, out)
            if keep_project:
                _keep_project(model, database, out / "project")
        how = "sfm"
    meta |= {
        "seconds": time.perf_counter() - start,
        "how": how,
        "options": asdict(opts),
        "fingerprint": digest,
    }
    _finish(out, meta)
    return _result(scene_dir.name, meta, False)


def _keep_project(model: Path, database: Path, dest: Path) -> None:
    """Move the SfM's best model and its database to `dest` as a COLMAP project."""
    if dest.exists():
        shutil.rmtree(dest)
    (dest / "sparse").mkdir(parents=True)
    shutil.move(str(model), dest / "sparse" / "0")
    shutil.move(str(database), dest / "database.db")


def kept_project(cache_dir: Path, scene: str) -> tuple[Path, Path]:
    """(COLMAP project, photo folder) of a scene built with `--keep-project`."""
    project, meta = cache_dir / scene / "project", cache_dir / scene / "scene.json"
    if not (project / "database.db").is_file() or not meta.is_file():
        raise InputError(project, "no project: run `train build --keep-project`")
    return project, Path(json.loads(meta.read_text())["images_dir"])


def _result(name: str, meta: dict, skipped: bool) -> BuildResult:
    """The printed summary of a scene from its cache metadata."""
    return BuildResult(
        name,
        meta["num_images"],
        len(meta["images"]),
        meta["points"],
        meta["mean_track"],
        meta["seconds"],
        skipped=skipped,
        how=meta.get("how", "sfm"),
    )


def scene_dirs(data_dir: Path) -> list[Path]:
    """Every `<scene>/` under `data_dir` with an images/ folder (or `data_dir` itself)."""
    if (data_dir / "images").is_dir():
        return [data_dir]
    found = sorted(p for p in data_dir.iterdir() if (p / "images").is_dir())
    if not found:
        raise InputError(data_dir, "no <scene>/images/ folders")
    return found
