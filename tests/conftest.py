"""Shared fixtures and helpers: small real COLMAP maps made on the fly with pycolmap's synthesizer,
the CLI run in-process, maps loaded as `scan` loads them."""

from __future__ import annotations

import os

# Before numpy loads: OpenBLAS threads fighting over 2 cores make SciPy's Delaunay 1000x slower.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import hashlib  # noqa: E402
import json
import types
from pathlib import Path
from typing import NamedTuple

import numpy as np
import pycolmap
import pytest

REPO = Path(__file__).resolve().parents[1]
EXAMPLE = REPO / "examples" / "room"


def make_map(
    root: Path,
    *,
    num_points: int = 400,
    seed: int = 0,
    colours: bool = True,
    database: bool = True,
    photos: bool = False,
    fmt: str = "bin",
    camera_model: pycolmap.CameraModelId = pycolmap.CameraModelId.SIMPLE_RADIAL,
) -> Path:
    """Write a synthetic map as a user's COLMAP project folder: sparse/0, database.db, images/."""
    pycolmap.set_random_seed(seed)
    options = pycolmap.SyntheticDatasetOptions()
    options.num_points3D = num_points
    options.num_rigs, options.num_frames_per_rig = 1, 6
    options.camera_width, options.camera_height = 320, 240
    options.camera_model_id = camera_model
    default = pycolmap.Camera.create_from_model_id(1, camera_model, 300.0, 320, 240)
    options.camera_params = list(default.params)
    root.mkdir(parents=True, exist_ok=True)
    db = pycolmap.Database.open(str(root / "database.db")) if database else None
    rec = pycolmap.synthesize_dataset(options, db)
    if db is not None:
        db.close()
    if colours:
        rng = np.random.default_rng(seed)
        for point in rec.points3D.values():
            point.color = rng.integers(0, 256, 3).astype(np.uint8)
    model = root / "sparse" / "0"
    model.mkdir(parents=True)
    (rec.write_binary if fmt == "bin" else rec.write_text)(str(model))
    if photos:
        (root / "images").mkdir()
        pycolmap.synthesize_images(pycolmap.SyntheticImageOptions(), rec, str(root / "images"))
    return root


def tree_hash(root: Path) -> dict[str, str]:
    """sha256 of every file under `root` (or of `root` itself), by relative path."""
    files = [root] if root.is_file() else sorted(p for p in root.rglob("*") if p.is_file())
    return {
        str(p.relative_to(root.parent)): hashlib.sha256(p.read_bytes()).hexdigest() for p in files
    }


class CliRun(NamedTuple):
    """What one in-process run of the CLI gave: exit code, stdout, stderr."""

    code: int
    out: str
    err: str


def run_cli(*args) -> CliRun:
    """`sfmaudit ARGS` in-process through click (arguments str()-ed, exceptions raised)."""
    from click.testing import CliRunner

    from sfmaudit.cli import main

    result = CliRunner().invoke(main, [str(a) for a in args], catch_exceptions=False)
    return CliRun(result.exit_code, result.stdout, result.stderr)


def run_summary(*args, codes: tuple[int, ...] = (0, 1)) -> dict:
    """`sfmaudit ARGS` in-process; its exit code must be one of `codes`; the summary.json it
    wrote to its `-o OUT` folder."""
    run = run_cli(*args)
    assert run.code in codes, run.out + run.err
    out = Path(str(args[list(map(str, args)).index("-o") + 1]))
    return json.loads((out / "summary.json").read_text())


# What changes from run to run of the same scan: times, versions, paths.
VOLATILE = frozenset(
    {
        "created_utc",
        "timing_s",
        "command",
        "versions",
        "source",
        "next_step",  # holds the map's path
        "seconds",
        "seconds_per_query",
        "extract_seconds_per_query",
    }
)


def stable(value):
    """A summary without its VOLATILE keys, at any depth: what two equal scans share."""
    if isinstance(value, dict):
        return {k: stable(v) for k, v in value.items() if k not in VOLATILE}
    if isinstance(value, list):
        return [stable(v) for v in value]
    return value


def map_source(
    root: Path, *, fmt: str = "bin", database: bool | Path = True, photos: bool = False
) -> types.SimpleNamespace:
    """A MapSource-like view of a make_map() folder, without going through source.py.

    `database`: True for root/database.db, False for none, or a path to another one.
    """
    if database is True:
        database = root / "database.db"
    return types.SimpleNamespace(
        origin=str(root),
        model_dir=root / "sparse" / "0",
        model_format=fmt,
        database=database or None,
        images_dir=root / "images" if photos else None,
    )


def load(path: Path | str, seed: int = 0):
    """The map in folder `path` as `scan` loads it, through source.py (an archive's unpacked
    photos would be gone once this returns)."""
    from sfmaudit.sfmmap import load_map
    from sfmaudit.source import open_source

    with open_source(str(path), progress=False) as source:
        return load_map(source, seed)


def scan_plan(sfm, specs=(None,), **options):
    """`build_plan` of `sfm` and strip `specs` with `ScanOptions(**options)`, no --fail-on
    thresholds: (plan, options)."""
    from sfmaudit.plan import Gate, ScanOptions, build_plan

    opts = ScanOptions(**options)
    return build_plan(sfm, list(specs), opts, Gate.parse(())), opts


@pytest.fixture
def synthetic_map(tmp_path: Path) -> Path:
    """A binary model with colours, a database and photos."""
    return make_map(tmp_path / "project", photos=True)


@pytest.fixture(scope="module")
def project(tmp_path_factory) -> Path:
    """A small colour + SIFT map with photos (300 points), made once per module that asks."""
    return make_map(tmp_path_factory.mktemp("project") / "map", num_points=300, photos=True)


@pytest.fixture(autouse=True, scope="session")
def no_installed_models(tmp_path_factory):
    """Tests see no models unless they pass --models: the shipped ones change with training."""
    before = os.environ.get("SFMAUDIT_MODELS")
    os.environ["SFMAUDIT_MODELS"] = str(tmp_path_factory.mktemp("no-models"))
    yield
    if before is None:
        os.environ.pop("SFMAUDIT_MODELS")
    else:
        os.environ["SFMAUDIT_MODELS"] = before
