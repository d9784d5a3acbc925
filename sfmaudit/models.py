"""Installed models: the manifest (models/manifest.json), file hashes and onnxruntime sessions.

Every ONNX file is checked against its sha256 before a session is made; each cascade net's
session is made once per process and reused (`SessionCache`). The cascade (cascade.py), the
descriptor decoder (patches.py) and the re-identification net (embedding.py) all load through here.
No torch here: scanning must run on a plain onnxruntime install.
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from types import ModuleType
from typing import TYPE_CHECKING

import numpy as np

from . import data_dir
from .errors import InputError

if TYPE_CHECKING:
    import onnxruntime

NETS = ("visib", "coarse", "refine")
VARIANTS = ("z", "zC", "zD", "zDC")  # attribute sets, letters in channel order (cascade.py)
MANIFEST = "manifest.json"
MANIFEST_FORMAT = 1
DEFAULT_MODELS = data_dir("models")
_CHUNK = 1 << 20


def default_models_dir() -> Path:
    """Where models live unless --models says otherwise: $SFMAUDIT_MODELS, else models/."""
    env = os.environ.get("SFMAUDIT_MODELS")
    return Path(env) if env else DEFAULT_MODELS


def sha256_file(path: Path) -> str:
    """Hex sha256 of a file, read in chunks."""
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        while chunk := f.read(_CHUNK):
            digest.update(chunk)
    return digest.hexdigest()


def num_channels(attrs: tuple[str, ...]) -> int:
    """Input channels of a variant (the manifest's channel layout): depth, 128 SIFT, 3 RGB."""
    return 1 + 128 * ("D" in attrs) + 3 * ("C" in attrs)


# ---------------------------------------------------------------- the manifest


@dataclass(frozen=True)
class ModelEntry:
    """One manifest row: which net, for which variant, in which file."""

    net: str
    variant: str
    path: Path
    sha256: str
    size_multiple: int
    meta: dict = field(default_factory=dict, compare=False, hash=False)

    def describe(self) -> dict:
        """Facts for the report: file, hash, how it was trained and how well it validated."""
        return {
            "net": self.net,
            "variant": self.variant,
            "file": self.path.name,
            "sha256": self.sha256,
            "size_multiple": self.size_multiple,
            "training": self.meta.get("training"),
            "validation": self.meta.get("validation"),
        }


@dataclass(frozen=True)
class Manifest:
    """The parsed models/manifest.json."""

    path: Path
    entries: tuple[ModelEntry, ...]

    def find(self, net: str, variant: str) -> ModelEntry | None:
        """The entry for (net, variant), if installed."""
        return next((e for e in self.entries if e.net == net and e.variant == variant), None)

    def variants(self) -> list[str]:
        """Variant keys that have a CoarseNet (the one net an attack cannot do without)."""
        return sorted({e.variant for e in self.entries if e.net == "coarse"})


def _entry(raw: object, folder: Path, manifest: Path, row: int) -> ModelEntry:
    """Validate one manifest row."""
    if not isinstance(raw, dict):
        raise InputError(manifest, f"models[{row}] is not an object")
    try:
        net, variant, file, sha = (raw[k] for k in ("net", "variant", "file", "sha256"))
    except KeyError as e:
        raise InputError(manifest, f"models[{row}] lacks {e.args[0]!r}") from None
    if net not in NETS:
        raise InputError(manifest, f"models[{row}]: unknown net {net!r} (use {', '.join(NETS)})")
    if not isinstance(variant, str) or variant not in VARIANTS:
        raise InputError(manifest, f"models[{row}]: bad variant {variant!r} (z, zC, zD or zDC)")
    if not isinstance(file, str) or Path(file).name != file:
        raise InputError(manifest, f"models[{row}]: file must be a plain name in the folder")
    if not isinstance(sha, str) or len(sha) != 64:
        raise InputError(manifest, f"models[{row}]: sha256 must be 64 hex digits")
    multiple = raw.get("size_multiple", 64)
    if not isinstance(multiple, int) or multiple < 1:
        raise InputError(manifest, f"models[{row}]: size_multiple must be a positive integer")
    return ModelEntry(net, variant, folder / file, sha.lower(), multiple, dict(raw))


def manifest_object(models_dir: Path | None, key: str) -> tuple[Path, dict | None, bool]:
    """(manifest path, its top-level `key` object or None, whether the manifest exists).

    For the single-file models beside the cascade ("reid", "decoder"); InputError when the
    manifest is unreadable or `key` is not an object.
    """
    folder = Path(models_dir) if models_dir is not None else default_models_dir()
    manifest = folder / MANIFEST
    if not manifest.is_file():
        return manifest, None, False
    try:
        doc = json.loads(manifest.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise InputError(manifest, f"not a readable JSON manifest: {e}") from None
    raw = doc.get(key) if isinstance(doc, dict) else None
    if raw is not None and not isinstance(raw, dict):
        raise InputError(manifest, f'"{key}" must be an object')
    return manifest, raw, True


def file_and_sha(raw: dict, key: str, manifest: Path) -> tuple[Path, str]:
    """The model file (a plain name in the manifest's folder) and sha256 of object `key`."""
    file, sha = raw.get("file"), raw.get("sha256")
    if not isinstance(file, str) or not file or Path(file).name != file:
        raise InputError(manifest, f'"{key}".file must be a plain file name in the folder')
    if not isinstance(sha, str) or len(sha) != 64:
        raise InputError(manifest, f'"{key}".sha256 must be 64 hex digits')
    return manifest.parent / file, sha.lower()


def load_manifest(models_dir: Path) -> Manifest | None:
    """The manifest in `models_dir`, or None when no model is installed there."""
    path = Path(models_dir) / MANIFEST
    if not path.is_file():
        return None
    try:
        raw = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise InputError(path, f"not a readable JSON manifest: {e}") from None
    if not isinstance(raw, dict) or raw.get("format") != MANIFEST_FORMAT:
        raise InputError(path, f'unsupported manifest (want "format": {MANIFEST_FORMAT})')
    models = raw.get("models")
    if not isinstance(models, list):
        raise InputError(path, 'manifest has no "models" list')
    entries = tuple(_entry(m, path.parent, path, i) for i, m in enumerate(models))
    seen: set[tuple[str, str]] = set()
    for e in entries:
        if (e.net, e.variant) in seen:
            raise InputError(path, f"two models for {e.net} {e.variant}")
        seen.add((e.net, e.variant))
    return Manifest(path, entries)


# ---------------------------------------------------------------- sessions


def _onnxruntime() -> ModuleType:
    """onnxruntime, imported with its telemetry off.

    onnxruntime 1.2x+ starts 1DS telemetry when it is imported: it writes `$TMPDIR/.ses` and
    `~/.cache/Microsoft/DeveloperTools/.onnxruntime/` and may upload events. Only the environment
    variable, set before the first import, stops all of it; disable_telemetry_events() covers
    an onnxruntime some other module imported first.
    """
    os.environ["ORT_DISABLE_TELEMETRY"] = "1"
    import onnxruntime as ort  # deferred: only scans with a model pay for the import

    if hasattr(ort, "disable_telemetry_events"):
        ort.disable_telemetry_events()
    return ort


def ort_session(path: Path, threads: int) -> onnxruntime.InferenceSession:
    """A CPU onnxruntime session of the model at `path`, telemetry off, an InputError if bad."""
    ort = _onnxruntime()
    options = ort.SessionOptions()
    options.intra_op_num_threads = max(0, threads)
    options.inter_op_num_threads = 1
    # An arena per session keeps each net's peak activations (GBs at 512²) for good;
    # without it, three sessions need one net's peak, at no measurable cost in speed.
    options.enable_cpu_mem_arena = False
    options.log_severity_level = 3
    try:
        return ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
    except Exception as e:  # onnxruntime raises its own unrelated exception types
        raise InputError(path, f"onnxruntime cannot load the model: {e}") from None


def verified_session(path: Path, sha256: str, threads: int, what: str = "model"):
    """`ort_session` of `path` once the file is there and matches the manifest's sha256."""
    if not path.is_file():
        raise InputError(path, f"{what} file listed in the manifest is missing")
    actual = sha256_file(path)
    if actual != sha256:
        raise InputError(path, f"sha256 mismatch: manifest says {sha256}, file is {actual}")
    return ort_session(path, threads)


class Network:
    """One ONNX model in one onnxruntime session, checked against the manifest's sha256."""

    def __init__(self, entry: ModelEntry, threads: int = 0):
        self.session = verified_session(entry.path, entry.sha256, threads)
        self.entry = entry
        self.inputs = [i.name for i in self.session.get_inputs()]
        outputs = [o.name for o in self.session.get_outputs()]
        self.output = "out" if "out" in outputs else outputs[0]
        self.memo: dict = {}  # see Cascade.visibility
        self._check_inputs()

    @property
    def sparse(self) -> bool:
        """Whether the graph reads descriptors as the points' rows ("descriptors", "pixels")."""
        return "descriptors" in self.inputs

    def _check_inputs(self) -> None:
        """The graph's inputs must be what the manifest format promises for this net."""
        attrs = tuple(self.entry.variant)
        if self.sparse:
            want = ["features", "descriptors", "pixels"] + ["coarse"] * (self.entry.net == "refine")
            if "D" not in attrs or sorted(self.inputs) != sorted(want):
                raise InputError(
                    self.entry.path,
                    f"{self.entry.net} model for {self.entry.variant} has inputs "
                    f"{', '.join(self.inputs)}, want {', '.join(want)}",
                )
            attrs = tuple(a for a in attrs if a != "D")
        want = 2 if self.entry.net == "refine" else 1
        if not self.sparse and len(self.inputs) != want:
            raise InputError(
                self.entry.path,
                f"{self.entry.net} model has {len(self.inputs)} inputs, want {want}",
            )
        shape = self.session.get_inputs()[self._index("features")].shape
        channels = num_channels(attrs)
        if len(shape) != 4 or (isinstance(shape[1], int) and shape[1] != channels):
            raise InputError(
                self.entry.path,
                f"input shape {shape} does not take the {channels} channels of "
                f"{self.entry.variant}",
            )

    def _index(self, role: str) -> int:
        """Position of an input by name, else ('features', 'coarse') by order."""
        if role in self.inputs:
            return self.inputs.index(role)
        return 0 if role == "features" else 1

    def __call__(self, feeds: dict[str, np.ndarray]) -> np.ndarray:
        """Run on inputs by role: "features" (1, C, H, W), "descriptors" and "pixels" where
        the graph reads them apart, "coarse" for RefineNet."""
        named = {self.inputs[self._index(role)]: x for role, x in feeds.items()}
        (out,) = self.session.run([self.output], named)
        return np.asarray(out, np.float32)


class SessionCache:
    """Sessions by model file, so each model is loaded once per process."""

    def __init__(self, threads: int = 0):
        self.threads = threads
        self._nets: dict[Path, Network] = {}

    def get(self, entry: ModelEntry) -> Network:
        """The session for `entry`, made on first use."""
        key = entry.path.resolve()
        if key not in self._nets:
            self._nets[key] = Network(entry, self.threads)
        return self._nets[key]
