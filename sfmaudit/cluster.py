"""`--ray auto|ADDRESS`: scan cameras as tasks on a Ray cluster (the optional `ray` extra).

The plan holds onnxruntime sessions, which do not pickle, so the driver ships a plain
`Payload` once through the object store (`ray.put`): the map's arrays, the strip specs, the
options, the gate, the views, the models (the installed package's, named by the hash of its
manifest, or the bytes of a `--models` folder) and the re-identification gallery's embeddings.
Each worker process rebuilds the plan from it once and runs `scan.scan_one_view` for each view
it is given. The driver reads the photos (workers need not see its files) and collects the
results in view order, so the summary is the one `--jobs 1` writes, apart from timings.
"""

from __future__ import annotations

import itertools
import socket
import tempfile
from collections import deque
from collections.abc import Iterator
from dataclasses import dataclass, replace
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np

from .embedding import ReidNet
from .errors import InputError
from .keypoints import ArrayKeypoints
from .models import DEFAULT_MODELS, MANIFEST, SessionCache, default_models_dir, sha256_file
from .plan import Gate, ScanOptions, ScanPlan, open_decoder, variant
from .reidentify import Gallery
from .results import CameraResult
from .scan import THUMB, scan_one_view
from .sfmmap import SfmMap
from .strip import StripSpec
from .viewpoints import View

INSTALL = 'pip install -e ".[ray]"'
_IN_FLIGHT_PER_CPU = 2  # tasks queued per cluster CPU: workers never wait on the driver's reads
_PROBE_S = 5.0  # seconds to wait for a TCP answer from a HOST:PORT address


@dataclass(frozen=True)
class Models:
    """Where a worker finds the models: its own installed package's, or files shipped here."""

    manifest_sha256: str | None  # of the package's manifest.json, checked on each worker
    files: dict[str, bytes] | None  # name -> bytes; None: the worker's installed package models

    def materialise(self, scratch: Path) -> Path:
        """The models folder on this worker (shipped files are written under `scratch`)."""
        if self.files is None:
            manifest = DEFAULT_MODELS / MANIFEST
            if not manifest.is_file() or sha256_file(manifest) != self.manifest_sha256:
                raise InputError(
                    manifest,
                    "this Ray worker's installed models differ from the driver's: install the "
                    "same sfmaudit on every node, or pass --models DIR to ship them",
                )
            return DEFAULT_MODELS
        scratch.mkdir(parents=True, exist_ok=True)
        for name, data in self.files.items():
            (scratch / name).write_bytes(data)
        return scratch


@dataclass(frozen=True)
class Payload:
    """Everything a worker rebuilds the plan from: plain arrays and values, no sessions."""

    sfm: SfmMap  # without its source and keypoints: a worker reads no files of the driver's
    specs: tuple[StripSpec | None, ...]
    options: ScanOptions  # one onnxruntime thread; models_dir is decided on the worker
    gate: Gate
    views: tuple[View, ...]  # photo paths are the driver's: each task brings its photo's bytes
    models: Models
    gallery_ids: tuple[int, ...] | None
    gallery_embeddings: np.ndarray | None


def _models(plan: ScanPlan, options: ScanOptions) -> Models:
    """The installed package's models by reference, else the bytes of the files the plan uses."""
    folder = Path(options.models_dir or default_models_dir()).resolve()
    manifest = folder / MANIFEST
    if not manifest.is_file():
        return Models(None, {})  # no models: every worker falls back to interpolation too
    if folder == DEFAULT_MODELS.resolve():
        # Every node has the package installed, models included: ship a hash, not 70 MB.
        return Models(sha256_file(manifest), None)
    used = {path.name for v in plan.variants for a in v.attacks for path in a.model_files()}
    if plan.gallery is not None:
        used.add(plan.gallery.net.entry.path.name)
    files = {name: (folder / name).read_bytes() for name in sorted(used)}
    return Models(None, {MANIFEST: manifest.read_bytes(), **files})


def _shipped_keypoints(plan: ScanPlan) -> ArrayKeypoints | None:
    """The scanned views' keypoints in memory: workers cannot read the driver's database."""
    source = plan.sfm.keypoints
    if source is None or not any(v.patches for v in plan.variants):
        return None
    ids = sorted({v.image_id for v in plan.views if v.image_id is not None})
    found = {i: source.read(plan.sfm, i) for i in ids}
    return ArrayKeypoints({i: k for i, k in found.items() if k is not None})


def make_payload(plan: ScanPlan, options: ScanOptions) -> Payload:
    """The plan as plain values a worker can rebuild it from."""
    # Keypoint positions travel only for the scanned cameras: the paper-setting patches read
    # their observations (geometry.py), and no other image's are needed.
    scanned = {v.image_id for v in plan.views if v.image_id is not None}
    images = {
        i: im if i in scanned else replace(im, points2D_xy=None, points2D_point3D_ids=None)
        for i, im in plan.sfm.images.items()
    }
    gallery = plan.gallery
    return Payload(
        sfm=replace(plan.sfm, source=None, images=images, keypoints=_shipped_keypoints(plan)),
        specs=tuple(v.spec for v in plan.variants),
        options=replace(options, threads=1, models_dir=None),
        gate=plan.gate,
        views=plan.views,
        models=_models(plan, options),
        gallery_ids=None if gallery is None else tuple(gallery.image_ids),
        gallery_embeddings=None if gallery is None else gallery.embeddings,
    )


def rebuild_plan(payload: Payload, scratch: Path) -> ScanPlan:
    """The driver's plan, as far as scanning a view needs it, with this process's sessions."""
    models_dir = payload.models.materialise(scratch / "models")
    options = replace(payload.options, models_dir=models_dir)
    cache = SessionCache(1)
    has_keypoints = payload.sfm.keypoints is not None
    decoder = open_decoder(options) if options.release and has_keypoints else None
    variants = tuple(variant(payload.sfm, spec, options, cache, decoder) for spec in payload.specs)
    gallery = None
    if payload.gallery_ids is not None and payload.gallery_embeddings is not None:
        net = ReidNet(models_dir, threads=1)
        gallery = Gallery(net, list(payload.gallery_ids), payload.gallery_embeddings)
    return ScanPlan(
        payload.sfm,
        variants,
        payload.views,
        (),
        payload.gate,
        options.size,
        options.seed,
        0,  # the population only matters to the driver's summary
        gallery,
    )


# ---------------------------------------------------------------- on a worker


class RemoteInputError(Exception):
    """An InputError raised on a worker, as (path, problem): InputError itself does not unpickle."""

    def __init__(self, path: str, problem: str):
        super().__init__(path, problem)
        self.path, self.problem = path, problem


_WORKER: dict[str, tuple[ScanPlan, tempfile.TemporaryDirectory]] = {}  # one payload at a time


def _worker_plan(ref: Any) -> tuple[ScanPlan, Path]:
    """The plan of payload `ref`, rebuilt on this worker process's first task of it."""
    key = ref.hex()
    if key not in _WORKER:
        import ray

        from .memory import tune_malloc

        tune_malloc()

        for _, scratch in _WORKER.values():
            scratch.cleanup()  # a new scan: the last one's models and sessions can go
        _WORKER.clear()
        scratch = tempfile.TemporaryDirectory(prefix="sfmaudit-ray-")
        _WORKER[key] = (rebuild_plan(ray.get(ref), Path(scratch.name)), scratch)
    plan, scratch = _WORKER[key]
    return plan, Path(scratch.name)


def scan_task(
    payload: tuple[Any], index: int, photo: bytes | None, thumb: int = THUMB
) -> list[CameraResult]:
    """One view on a Ray worker, its photo the bytes the driver read.

    `payload` wraps the ObjectRef in a tuple so that Ray passes the reference, not the value:
    a worker fetches and rebuilds the plan only once, not once per task.
    """
    try:
        results = _scan(payload[0], index, photo, thumb)
    except InputError as e:
        raise RemoteInputError(e.path, e.problem) from None
    for r in results:
        r.view = None  # the driver has the view; pycolmap cameras need not travel back
    return results


def _scan(ref: Any, index: int, photo: bytes | None, thumb: int) -> list[CameraResult]:
    """Every variant's result at view `index` of the payload, the photo written to scratch."""
    plan, scratch = _worker_plan(ref)
    view = plan.views[index]
    if photo is None or view.photo is None:
        return scan_one_view(plan, view, thumb)
    path = scratch / f"photo_{index}{view.photo.suffix}"
    path.write_bytes(photo)
    try:
        return scan_one_view(plan, replace(view, photo=path), thumb)
    finally:
        path.unlink(missing_ok=True)


# ---------------------------------------------------------------- on the driver


def _import_ray() -> ModuleType:
    """The ray module, or the one-line error naming the extra to install."""
    try:
        import ray
    except ImportError:
        raise InputError("--ray", f"Ray is not installed: {INSTALL}") from None
    return ray


def _answers(address: str) -> bool:
    """Whether HOST:PORT accepts a TCP connection (Ray itself retries a dead one for minutes)."""
    host, _, port = address.rpartition(":")
    try:
        with socket.create_connection((host.strip("[]"), int(port)), timeout=_PROBE_S):
            return True
    except (OSError, ValueError):
        return False


def _photo_bytes(view: View) -> bytes | None:
    """The view's photo file as the driver reads it; b'' for one that is gone."""
    if view.photo is None:
        return None
    # A vanished photo reads as empty: the worker then reports it unreadable, as a local scan
    # would; any other OSError stops the scan here, as it does locally.
    return view.photo.read_bytes() if view.photo.is_file() else b""


@dataclass
class RayScan:
    """A connection to a Ray cluster and the options to ship, for scanning plans on it."""

    address: str
    options: ScanOptions
    ray: ModuleType
    owned: bool  # whether this process connected (and so disconnects when done)

    @classmethod
    def connect(cls, address: str, options: ScanOptions) -> RayScan:
        """Connect to the cluster at `address` ('auto': the running one), or use Ray as is."""
        ray = _import_ray()
        if ray.is_initialized():  # a caller (a test, a notebook) set Ray up itself
            return cls(address, options, ray, owned=False)
        if address != "auto" and "://" not in address and not _answers(address):
            raise InputError(address, "no Ray cluster answers there (want auto or HOST:PORT)")
        try:
            ray.init(address=address, log_to_driver=False, logging_level="WARNING")
        except (ConnectionError, RuntimeError, ValueError) as e:
            first = str(e).split(". ")[0].rstrip(".")  # Ray's advice after it names its own CLI
            raise InputError(address, f"cannot connect to a Ray cluster: {first}") from None
        return cls(address, options, ray, owned=True)

    def describe(self) -> str:
        """One line for the terminal: where the cameras go."""
        return f"Ray cluster ({self._cpus()} CPUs): one camera per task"

    def _cpus(self) -> int:
        """CPUs the cluster has."""
        return max(1, int(self.ray.cluster_resources().get("CPU", 1)))

    def _get(self, ref: Any) -> list[CameraResult]:
        """A task's results; a bad input on a worker is the same one-line error as locally."""
        try:
            return self.ray.get(ref)
        except self.ray.exceptions.RayTaskError as e:
            if isinstance(e.cause, RemoteInputError):
                raise InputError(e.cause.path, e.cause.problem) from None
            raise

    def view_results(
        self, plan: ScanPlan, thumb: int = THUMB
    ) -> Iterator[tuple[int, list[CameraResult]]]:
        """(view index, its variants' results) in view order; queued tasks cancelled on close."""
        ray = self.ray
        payload = (ray.put(make_payload(plan, self.options)),)  # shipped once, for every task
        task = ray.remote(num_cpus=1)(scan_task)
        indices = iter(range(len(plan.views)))
        pending: deque[tuple[int, Any]] = deque()

        def submit(count: int) -> None:
            for index in itertools.islice(indices, count):
                photo = _photo_bytes(plan.views[index])
                pending.append((index, task.remote(payload, index, photo, thumb)))

        try:
            submit(self._cpus() * _IN_FLIGHT_PER_CPU)
            while pending:
                index, ref = pending.popleft()
                yield index, self._get(ref)
                submit(1)
        finally:
            for _, ref in pending:
                ray.cancel(ref)
            if self.owned:
                ray.shutdown()
