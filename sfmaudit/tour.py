"""`sfmaudit tour`: a video through the map, each frame the strongest attack at its viewpoint.

The paper closes with virtual tours: novel views rendered along a path make a scene easier to
read than any table. The path (`path.py`) follows the registered cameras in capture order, or
orbits the densest points. Each frame runs the variant's attacks at its viewpoint:

* at a registered camera with a photo, every attack `scan` runs, the best by SSIM shown and
  its leak recorded (as `scan` scores that camera);
* elsewhere there is no photo to pick by, so a fixed preference (`preference`): the
  release-setting patch attacks (that camera's own keypoints; registered frames only), then
  the paper-setting patch attacks (shapes inferred from the points), each with the most
  attributes first and its colour composite after it, else the variant's own cascade.

`--show steady` shows the same paper-setting attack at every frame instead (the release
setting's frames stand out of those between them); the leak is still the best of all. The
nets see each frame alone, so each output frame blends in the previous one where little
changed (`Steady`), not across real motion; `tour.json` beside the video measures the flicker
with and without it. Frames are written as they are made, so memory does not grow with their
number, and `--frames` bounds the work on any map.
"""

from __future__ import annotations

import contextlib
import json
import math
import multiprocessing
import os
import signal
import time
from collections import deque
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field, replace
from pathlib import Path

import click
import cv2
import numpy as np

from .attack import VISIBILITY_MODES, Attack, ViewContext
from .errors import InputError
from .path import BETWEEN, MAX_FRAMES, ORBIT_FRAMES, PATHS, camera_path, orbit_path
from .plan import Gate, ScanOptions, ScanPlan, Variant, build_plan
from .scan import load_view_photo, run_attacks, to_u8
from .scores import Target
from .strip import StripSpec
from .viewpoints import View

FPS = 12.0
SIZE = 256
BLEND = 0.5  # weight of the previous frame where a pixel barely changed
STEADY_TAU = 0.1  # mean RGB change (of 1) around which a change counts as motion, not flicker
REPORT_FRAMES, REPORT_FPS = 60, 6.0  # `scan --tour`: about 10 s
SUFFIXES = (".mp4", ".webm", ".gif", ".webp")
INSTALL = 'pip install -e ".[tour]"'
_LABEL_H = 18  # pixels of the label band over each side-by-side panel
_FAR_GAP = 8  # frames apart that "far apart" compares (fewer on a shorter tour)
_CODECS = {  # ffmpeg codec, pixel format, options: what browsers and players open
    ".mp4": (
        "libx264",
        "yuv420p",
        ["-crf", "18", "-preset", "veryfast", "-movflags", "+faststart"],
    ),
    ".webm": ("libvpx-vp9", "yuv420p", ["-crf", "32", "-b:v", "0", "-deadline", "realtime"]),
    ".webp": ("libwebp_anim", "yuv420p", ["-loop", "0", "-quality", "80"]),
    ".gif": ("gif", "pal8", ["-vf", "split[a][b];[a]palettegen[p];[b][p]paletteuse", "-loop", "0"]),
}


@dataclass(frozen=True)
class TourSettings:
    """What the tour looks like: its path, length, speed, size and steadiness."""

    path: str = "cameras"  # "cameras" (capture order) | "orbit"
    frames: int | None = None  # None: BETWEEN per camera step (capped), or ORBIT_FRAMES
    between: int = BETWEEN
    fps: float = FPS
    size: int = SIZE
    blend: float = BLEND  # 0: every frame as the attack made it
    show: str = "best"  # "steady": every frame the same fixed preference (see `preference`)
    frame: str = "full"  # the whole image, or its central square (as scan's --frame)


@dataclass
class Panel:
    """One variant's image at one frame."""

    label: str
    image: np.ndarray  # (H, W, 3) u8
    attack: str  # the attack that made it
    leak: float | None = None  # at a frame scored against its photo


@dataclass
class Frame:
    """One frame of the tour: every variant's panel and, at a registered camera, the photo."""

    index: int
    kind: str  # "registered" | "virtual"
    camera: str | None  # the registered camera's name
    centre: list[float]
    panels: list[Panel]
    photo: np.ndarray | None = None  # (H, W, 3) u8
    seconds: float = 0.0


def tour_views(sfm, settings: TourSettings, seed: int) -> tuple[list[View], str]:
    """The frames' viewpoints and a note saying how they were chosen."""
    if settings.path == "orbit":
        return orbit_path(sfm, settings.frames, seed, settings.size, settings.frame)
    return camera_path(sfm, settings.frames, settings.between, settings.frame)


# ---------------------------------------------------------------- one frame


def make_frame(plan: ScanPlan, view: View, size: int, show: str = "best") -> Frame:
    """Every variant's strongest image at `view` (the photo read once, images shared).

    `show`: "best" (by SSIM where a photo can pick), or "steady": every frame the first
    paper-setting attack of `preference` that applies, the one attack every viewpoint allows
    (the release setting's need a registered camera); the leak is the best of all either way.
    """
    start = time.perf_counter()
    photo, note, _ = load_view_photo(view, size)
    target = None if photo is None else Target.of(photo)
    memo: dict = {}  # variants holding the same points share their reconstructions
    panels = [_panel(v, view, size, target, memo, note, show) for v in plan.variants]
    _dominate(plan.variants, panels)
    centre = view.describe()["centre"]
    camera = view.name if view.kind == "registered" else None
    shown = None if photo is None else to_u8(photo)
    return Frame(view.index, view.kind, camera, centre, panels, shown, time.perf_counter() - start)


def _panel(
    variant: Variant,
    view: View,
    size: int,
    target: Target | None,
    memo: dict,
    note: str | None,
    show: str,
) -> Panel:
    """One variant at one view: the best by SSIM against the photo, else the preferred one."""
    ctx = ViewContext(variant.sfm, view, size, target, variant.colour, memo, variant.content)
    ctx.main = variant.attack
    leak = None
    if target is not None:  # every attack scan runs, scored: the leak is scan's
        result = run_attacks(ctx, variant.attacks, note)
        if result.leak is not None and math.isfinite(result.leak.ssim):  # JSON has no NaN
            leak = float(result.leak.ssim)
        if show == "best":
            best = max(
                (c for c in result.candidates if c.kind == "attack"), key=lambda c: c.scores.ssim
            )
            return Panel(variant.label, to_u8(ctx.image_of(best.name)), best.name, leak)
    by_name = {a.name: a for a in variant.attacks}
    registered = view.image_id is not None and show == "best"
    if show == "steady" and view.image_id is not None:
        # Scanning guesses no shapes where a camera ships its true ones; a steady tour shows
        # the guessed ones there too, made apart (no photo, own memo) from the scored images.
        ctx = ViewContext(
            variant.sfm, view, size, None, variant.colour, {}, variant.content, guess_shapes=True
        )
        ctx.main = variant.attack
    for attack in preference(variant.attacks, registered):
        image = _run(ctx, attack, by_name)  # made already where the photo was scored
        if image is not None:
            return Panel(variant.label, to_u8(image), attack.name, leak)
    raise AssertionError("the variant's own attack always gives an image")


def _dominate(variants: tuple[Variant, ...], panels: list[Panel]) -> None:
    """Raise each variant's leak to that of every variant it holds (as scan does): an
    attacker of the map as it is can also run the attacks on what a strip leaves."""
    leaks = [p.leak for p in panels]
    for mine, panel in zip(variants, panels, strict=True):
        held = [leak for v, leak in zip(variants, leaks, strict=True) if mine.holds(v)]
        if panel.leak is not None:
            panel.leak = max([panel.leak, *(x for x in held if x is not None)])


def preference(attacks: tuple[Attack, ...], registered: bool) -> list[Attack]:
    """The attacks a frame without a photo tries, in order; the first that applies is shown.

    Release-setting patches first (they read the camera's own keypoints, so registered frames
    only), then paper-setting patches (shapes inferred from the points); within each, the one
    with the most attributes first (the patch RefineNet over patches before them) and
    composites after; last, the variant's own attack.
    """
    patches = [
        a
        for a in attacks
        if a.kind == "attack"
        and a.family in ("patches", "geometry", "composite")
        and (registered or a.setting != "release")
    ]
    # An attack that reads another's patches (the patch RefineNet) goes before them.
    patches.sort(
        key=lambda a: (
            a.setting != "release",
            a.family == "composite",
            -len(_attrs(a)),
            getattr(a, "source", None) is None,
        )
    )
    return [*patches, attacks[0]]


def _attrs(attack: Attack) -> tuple[str, ...]:
    """The attributes an attack reads (none named: a composite of two others)."""
    return tuple(getattr(attack, "attrs", ()))


def _inputs(attack: Attack) -> list[str]:
    """The attacks whose images `attack` reads: a patch attack's base, a composite's two."""
    names = (getattr(attack, k, None) for k in ("base", "structure", "colour"))
    return [n for n in names if isinstance(n, str)]


def _run(ctx: ViewContext, attack: Attack, by_name: dict[str, Attack]) -> np.ndarray | None:
    """`attack`'s image at the view (the images it reads made first), None where n/a."""
    for name in _inputs(attack):
        if name in by_name and name not in ctx.images:
            _run(ctx, by_name[name], by_name)
    ctx.run(attack)
    return ctx.image_of(attack.name)


# ---------------------------------------------------------------- many frames


_WORKER: tuple[ScanPlan, int, str] | None = None  # a forked worker's plan, size and `show`


def tour_frames(
    plan: ScanPlan, size: int, show: str = "best", *, jobs: int = 1, cluster=None
) -> Iterator[Frame]:
    """Every frame of `plan.views`, in order: here, in forked workers or on a Ray cluster."""
    if cluster is not None:
        yield from _ray_frames(cluster, plan, size, show)
    elif jobs <= 1 or len(plan.views) <= 1:
        for view in plan.views:
            yield make_frame(plan, view, size, show)
    else:
        yield from _forked(plan, size, show, jobs)


def _quiet() -> None:
    """A worker ends silently when the pool stops it; the parent alone answers Ctrl-C."""
    signal.signal(signal.SIGTERM, lambda *_: os._exit(0))
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def _worker(index: int) -> Frame:
    """One frame in a worker process."""
    assert _WORKER is not None
    plan, size, show = _WORKER
    return make_frame(plan, plan.views[index], size, show)


def _forked(plan: ScanPlan, size: int, show: str, jobs: int) -> Iterator[Frame]:
    """Every frame from `jobs` forked workers (as executor.py forks them), in order."""
    global _WORKER
    _WORKER = (plan, size, show)
    pool = multiprocessing.get_context("fork").Pool(jobs, initializer=_quiet)
    finished = False
    try:
        yield from pool.imap(_worker, range(len(plan.views)))
        finished = True
    finally:
        _WORKER = None
        if finished:
            pool.close()
        else:
            pool.terminate()
        pool.join()


def ray_frame(payload: tuple, index: int, photo: bytes | None, size: int, show: str) -> Frame:
    """One frame on a Ray worker (the plan rebuilt once per worker, as `cluster` does)."""
    from .cluster import RemoteInputError, _worker_plan

    try:
        plan, scratch = _worker_plan(payload[0])
        view = plan.views[index]
        if photo is None or view.photo is None:
            return make_frame(plan, view, size, show)
        path = scratch / f"tour_{index}{view.photo.suffix}"
        path.write_bytes(photo)
        try:
            return make_frame(plan, replace(view, photo=path), size, show)
        finally:
            path.unlink(missing_ok=True)
    except InputError as e:
        raise RemoteInputError(e.path, e.problem) from None


def _ray_frames(cluster, plan: ScanPlan, size: int, show: str) -> Iterator[Frame]:
    """Every frame as a Ray task, a few in flight per CPU, in order."""
    from .cluster import make_payload

    ray = cluster.ray
    payload = (ray.put(make_payload(plan, cluster.options)),)
    task = ray.remote(num_cpus=1)(ray_frame)
    indices = iter(range(len(plan.views)))
    pending: deque = deque()

    def submit(count: int) -> None:
        for _, index in zip(range(count), indices, strict=False):
            view = plan.views[index]
            photo = view.photo.read_bytes() if view.photo and view.photo.is_file() else None
            pending.append(task.remote(payload, index, photo, size, show))

    try:
        submit(2 * cluster._cpus())
        while pending:
            yield cluster._get(pending.popleft())
            submit(1)
    finally:
        for ref in pending:
            ray.cancel(ref)


# ---------------------------------------------------------------- steadiness


class Steady:
    """Blends each panel's stream with its previous output where a pixel barely changed.

    Weight `blend` at no change, falling off (Gaussian in the mean RGB change, width
    STEADY_TAU) where the scene moves, so flicker is damped and motion is not smeared.
    """

    def __init__(self, blend: float):
        self.blend = blend
        self.previous: dict[int, np.ndarray] = {}

    def __call__(self, stream: int, image: np.ndarray) -> np.ndarray:
        """`image` (u8) steadied against the last output of `stream`."""
        last = self.previous.get(stream)
        if self.blend <= 0 or last is None or last.shape != image.shape:
            self.previous[stream] = image
            return image
        now, before = image.astype(np.float32), last.astype(np.float32)
        change = np.abs(now - before).mean(axis=2, keepdims=True) / 255
        weight = self.blend * np.exp(-((change / STEADY_TAU) ** 2))
        out = np.clip(now + weight * (before - now) + 0.5, 0, 255).astype(np.uint8)
        self.previous[stream] = out
        return out


class Flicker:
    """Mean absolute difference of consecutive frames and of frames `gap` apart, streamed."""

    def __init__(self, gap: int):
        self.gap = max(1, gap)
        self.recent: deque[np.ndarray] = deque(maxlen=self.gap)
        self.sums = {"consecutive": [0.0, 0], "far": [0.0, 0]}

    def add(self, image: np.ndarray) -> None:
        """Count one frame (u8, kept as such: `gap` frames of memory, whatever the tour)."""
        if self.recent and self.recent[-1].shape == image.shape:
            self._count("consecutive", image, self.recent[-1])
        if len(self.recent) == self.gap and self.recent[0].shape == image.shape:
            self._count("far", image, self.recent[0])
        self.recent.append(image)

    def _count(self, what: str, a: np.ndarray, b: np.ndarray) -> None:
        """Add one pair's mean absolute difference (in [0, 1])."""
        diff = np.abs(a.astype(np.int16) - b.astype(np.int16))
        self.sums[what][0] += float(diff.mean()) / 255
        self.sums[what][1] += 1

    def result(self) -> dict:
        """{'consecutive', 'far', 'gap', 'ratio'}: ratio < 1 means steadier than the path moves."""
        mean = {k: (s / n if n else None) for k, (s, n) in self.sums.items()}
        ratio = None
        if mean["consecutive"] is not None and mean["far"]:
            ratio = mean["consecutive"] / mean["far"]
        return {
            **{k: None if v is None else round(v, 5) for k, v in mean.items()},
            "gap": self.gap,
            "ratio": None if ratio is None else round(ratio, 4),
        }


# ---------------------------------------------------------------- composing


def compose(frame: Frame, images: list[np.ndarray], side_by_side: bool) -> np.ndarray:
    """The video frame: the one panel, or every panel and the photo side by side, labelled."""
    if not side_by_side:
        return images[0]
    h, w = images[0].shape[:2]
    photo = frame.photo if frame.photo is not None else np.full((h, w, 3), 40, np.uint8)
    columns = []
    for panel, image in zip(frame.panels, images, strict=True):
        leak = "" if panel.leak is None else f"  leak {panel.leak:.2f}"
        columns.append(_labelled(cv2.resize(image, (w, h)), f"{panel.label}{leak}"))
    what = "photo" if frame.photo is not None else "no photo here"
    columns.append(_labelled(cv2.resize(photo, (w, h)), what))
    return np.concatenate(columns, axis=1)


def _labelled(image: np.ndarray, text: str) -> np.ndarray:
    """`image` under a dark band carrying `text` (ASCII: cv2's fonts have no other glyphs)."""
    band = np.full((_LABEL_H, image.shape[1], 3), 24, np.uint8)
    shown = text.encode("ascii", "replace").decode()
    cv2.putText(
        band, shown, (4, 13), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (235, 235, 235), 1, cv2.LINE_AA
    )
    return np.concatenate([band, image], axis=0)


def _even(image: np.ndarray, shape: tuple[int, int] | None) -> np.ndarray:
    """`image` at the video's (H, W) (the first frame's, cut to even sides for yuv420p)."""
    if shape is None:
        h, w = image.shape[:2]
        return np.ascontiguousarray(image[: h - h % 2, : w - w % 2])
    if image.shape[:2] != shape:
        return cv2.resize(image, (shape[1], shape[0]), interpolation=cv2.INTER_AREA)
    return np.ascontiguousarray(image)


# ---------------------------------------------------------------- video files


def video_path(out: Path) -> Path:
    """`out`, or a GIF beside it when MP4/WebM cannot be written here (no ffmpeg)."""
    if out.is_dir():
        raise InputError(out, "is a folder: give the video's file name, e.g. tour.mp4")
    suffix = out.suffix.lower()
    if suffix not in SUFFIXES:
        got = f"'{out.suffix}'" if out.suffix else "no suffix"
        raise InputError(out, f"a tour is written as {', '.join(SUFFIXES)}; got {got}")
    if suffix in (".mp4", ".webm") and not _has("imageio_ffmpeg"):
        if _has("PIL"):
            return out.with_suffix(".gif")
        raise InputError(out, f"writing {suffix} needs ffmpeg (imageio-ffmpeg): {INSTALL}")
    if suffix in (".gif", ".webp") and not (_has("PIL") or _has("imageio_ffmpeg")):
        raise InputError(out, f"writing {suffix} needs Pillow or imageio-ffmpeg: {INSTALL}")
    return out


def _has(module: str) -> bool:
    """Whether `module` can be imported."""
    import importlib.util

    try:
        return importlib.util.find_spec(module) is not None
    except ValueError:
        return False


def write_video(path: Path, frames: Iterable[np.ndarray], fps: float) -> int:
    """Write RGB u8 frames (all one size) to `path` as they come; returns how many."""
    suffix = path.suffix.lower()
    if suffix in (".gif", ".webp") and _has("PIL"):
        return _write_pillow(path, frames, fps)
    return _write_ffmpeg(path, frames, fps)


def _write_ffmpeg(path: Path, frames: Iterable[np.ndarray], fps: float) -> int:
    """Through imageio-ffmpeg's own ffmpeg: one frame at a time down a pipe."""
    import imageio_ffmpeg

    codec, pix_fmt, params = _CODECS[path.suffix.lower()]
    count, writer = 0, None
    try:
        for image in frames:
            if writer is None:
                size = (image.shape[1], image.shape[0])
                writer = imageio_ffmpeg.write_frames(
                    str(path),
                    size,
                    fps=fps,
                    codec=codec,
                    pix_fmt_out=pix_fmt,
                    quality=None,
                    macro_block_size=1,
                    ffmpeg_log_level="error",
                    output_params=params,
                )
                writer.send(None)
            writer.send(np.ascontiguousarray(image))
            count += 1
    finally:
        if writer is not None:
            writer.close()
    return count


def _write_pillow(path: Path, frames: Iterable[np.ndarray], fps: float) -> int:
    """Animated GIF or WebP with Pillow, pulling the frames as it encodes."""
    from PIL import Image

    it = iter(frames)
    first = next(it, None)
    if first is None:
        return 0
    count = [1]

    def rest() -> Iterator:
        for image in it:
            count[0] += 1
            yield Image.fromarray(image)

    duration = round(1000 / fps)
    Image.fromarray(first).save(
        path, save_all=True, append_images=rest(), duration=duration, loop=0
    )
    return count[0]


# ---------------------------------------------------------------- the tour


FrameBar = Callable[[int], contextlib.AbstractContextManager[Callable[[], None]]]


@contextlib.contextmanager
def silent_bar(total: int) -> Iterator[Callable[[], None]]:
    """No progress to show."""
    yield lambda: None


def frame_bar(console=None) -> FrameBar:
    """A rich bar of frames with frames per second and the time left (on stderr by default)."""
    from rich.console import Console
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        ProgressColumn,
        TextColumn,
        TimeElapsedColumn,
        TimeRemainingColumn,
    )
    from rich.text import Text

    class Rate(ProgressColumn):
        """Frames per second so far."""

        def render(self, task) -> Text:
            speed = task.finished_speed or task.speed
            return Text("–" if speed is None else f"{speed:.2f} frames/s")

    @contextlib.contextmanager
    def bar(total: int) -> Iterator[Callable[[], None]]:
        columns = (
            TextColumn("tour"),
            BarColumn(),
            MofNCompleteColumn(),
            Rate(),
            TimeElapsedColumn(),
            TextColumn("left"),
            TimeRemainingColumn(),
        )
        shown = console or Console(stderr=True)
        with Progress(*columns, console=shown, transient=True) as progress:
            task = progress.add_task("tour", total=total)
            yield lambda: progress.advance(task)

    return bar


@dataclass
class Tour:
    """A finished tour: where the video is and what each frame showed (tour.json)."""

    video: Path
    record: dict = field(default_factory=dict)


def run_tour(
    plan: ScanPlan,
    out: Path,
    settings: TourSettings,
    *,
    jobs: int = 1,
    cluster=None,
    bar: FrameBar = silent_bar,
    note: str = "",
) -> Tour:
    """Attack every frame of `plan.views`, write the video to `out` and tour.json beside it."""
    path = video_path(out)
    side_by_side = len(plan.variants) > 1
    steady = Steady(settings.blend)
    gap = min(_FAR_GAP, max(1, len(plan.views) // 4))
    raw, shown = Flicker(gap), Flicker(gap)
    records: list[dict] = []
    shape: list[tuple[int, int] | None] = [None]
    start = time.perf_counter()

    def video_frames(advance: Callable[[], None]) -> Iterator[np.ndarray]:
        frames = tour_frames(plan, settings.size, settings.show, jobs=jobs, cluster=cluster)
        for frame in frames:
            images = [p.image for p in frame.panels]
            raw.add(images[0])
            images = [steady(i, image) for i, image in enumerate(images)]
            shown.add(images[0])
            image = _even(compose(frame, images, side_by_side), shape[0])
            shape[0] = image.shape[:2]
            records.append(_frame_record(frame, side_by_side))
            advance()
            yield image

    path.parent.mkdir(parents=True, exist_ok=True)
    with _published(path) as tmp, bar(len(plan.views)) as advance:
        count = write_video(tmp, video_frames(advance), settings.fps)
    seconds = time.perf_counter() - start
    record = {
        "video": path.name,
        "count": count,
        "fps": settings.fps,
        "size": [int(shape[0][1]), int(shape[0][0])] if shape[0] else None,
        "path": settings.path,
        "note": note,
        "variants": [v.label for v in plan.variants],
        "blend": settings.blend,
        "show": settings.show,
        "flicker": {"raw": raw.result(), "shown": shown.result()},
        "seconds": round(seconds, 3),
        "frames_per_second": round(count / seconds, 3) if seconds else None,
        "scored": sum(r["leak"] is not None for r in records),
        "frames": records,
    }
    with _published(path.with_name(f"{path.stem}.json")) as tmp:
        tmp.write_text(json.dumps(record, indent=2) + "\n", encoding="utf-8")
    return Tour(path, record)


@contextlib.contextmanager
def _published(path: Path) -> Iterator[Path]:
    """A temporary name beside `path`, renamed to it once written: a stopped tour leaves no
    half file. Not made by mkstemp, whose 0600 would keep a shared video private."""
    tmp = path.with_name(f".{path.stem}-{os.getpid()}-{time.monotonic_ns()}{path.suffix}")
    try:
        yield tmp
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def _frame_record(frame: Frame, side_by_side: bool) -> dict:
    """What tour.json keeps of a frame: its kind, camera, attack and leak."""
    main = frame.panels[0]
    record = {
        "index": frame.index,
        "kind": frame.kind,
        "camera": frame.camera,
        "centre": frame.centre,
        "attack": main.attack,
        "leak": None if main.leak is None else round(main.leak, 6),
        "seconds": round(frame.seconds, 4),
    }
    if side_by_side:
        record["variants"] = [
            {"label": p.label, "attack": p.attack, "leak": p.leak} for p in frame.panels
        ]
    return record


# ---------------------------------------------------------------- plans


def tour_specs(
    strip: Iterable[str], keep: float, compare: Iterable[str], seed: int
) -> list[StripSpec | None]:
    """The baseline (`strip`, `keep`; None: as it is) and one variant per `compare` item.

    An item's steps join with '+' (color+sift) and add to the baseline's. ValueError for a bad
    item and for one that strips nothing more than the baseline.
    """
    strip = [s for s in strip if s]
    base = StripSpec.parse(strip, keep=keep, seed=seed) if strip or keep < 1 else None
    specs: list[StripSpec | None] = [base]
    for item in compare:
        spec = StripSpec.parse([*strip, *item.split("+")], keep=keep, seed=seed)
        if spec == (base or StripSpec()):
            raise ValueError(f"'{item}' strips nothing the baseline keeps")
        if spec not in specs:
            specs.append(spec)
    return specs


def tour_plan(
    sfm, specs: list[StripSpec | None], options: ScanOptions, settings: TourSettings
) -> tuple[ScanPlan, str]:
    """The scan plan of `specs` with the tour's frames as its views; and the path's note."""
    plan = build_plan(sfm, list(specs), options, Gate.parse(()))
    views, note = tour_views(sfm, settings, options.seed)
    return replace(plan, views=tuple(views), notes=()), note


def check_out(out: Path, protect: list[Path]) -> None:
    """Refuse a video path inside the input map (never written)."""
    target = out.resolve()
    for root in protect:
        root = root.resolve()
        if target == root or root in target.parents:
            raise InputError(out, "the tour must not be written inside the input map")


# ---------------------------------------------------------------- in the scan report


def report_tour(folder: Path, plan: ScanPlan, *, jobs: int = 1, bar: FrameBar = silent_bar) -> dict:
    """`scan --tour`: a short tour of the scan's variant into `folder`, for report.html."""
    posed = sum(
        im.cam_from_world is not None and im.problem is None for im in plan.sfm.images.values()
    )
    settings = TourSettings(
        path="cameras" if posed else "orbit",
        frames=REPORT_FRAMES,
        # Stop at every camera where the frames allow (more of them scored), one frame between.
        between=max(2, (REPORT_FRAMES - 1) // max(1, posed - 1)),
        fps=REPORT_FPS,
        frame=plan.settings.get("frame", "full"),
    )
    views, note = tour_views(plan.sfm, settings, plan.seed)
    tour = run_tour(
        replace(plan, views=tuple(views)),
        folder / "tour.mp4",
        settings,
        jobs=jobs,
        bar=bar,
        note=note,
    )
    record = tour.record
    width, height = record["size"] or (SIZE, SIZE)
    return {
        "video": tour.video.name,
        "moving": tour.video.suffix in (".mp4", ".webm"),  # else an animated image
        "json": f"{tour.video.stem}.json",
        "width": width,
        "height": height,
        "count": record["count"],
        "fps": record["fps"],
        "note": note,
        "scored": record["scored"],
        "flicker": record["flicker"],
        "chart": leak_chart(record, plan.gate.thresholds),
    }


def leak_chart(record: dict, thresholds: tuple = ()) -> dict:
    """The leak at each scored frame, one series per variant, as report.py plots cameras."""
    from .plots import camera_plot

    frames = record["frames"]
    labels = [f["camera"] or f"frame {f['index']}" for f in frames]
    series = []
    for k, label in enumerate(record["variants"]):
        leaks = [f["leak"] if k == 0 else f["variants"][k]["leak"] for f in frames]
        series.append((label, leaks))
    return camera_plot(labels, series, thresholds, height=220)


# ---------------------------------------------------------------- the command


def _check_size(ctx: click.Context, param: click.Parameter, value: int) -> int:
    """Feature maps go through U-Nets with six 2x poolings: multiples of 64 only."""
    if value < 64 or value % 64:
        raise click.BadParameter(f"{value} is not a positive multiple of 64")
    return value


@click.command(name="tour", context_settings={"help_option_names": ["-h", "--help"]})
@click.argument("map_spec", metavar="MAP")
@click.option(
    "-o",
    "--out",
    type=click.Path(path_type=Path),
    default=Path("tour.mp4"),
    show_default=True,
    help="The video: .mp4 or .webm (ffmpeg, from the tour extra), .gif or .webp (Pillow, "
    "else ffmpeg); tour.json beside it says what each frame showed.",
)
@click.option(
    "--path",
    "path_kind",
    type=click.Choice(PATHS),
    default="cameras",
    show_default=True,
    help="Along the registered cameras in capture order (EXIF time, else name), or an orbit "
    "around the densest points.",
)
@click.option(
    "--frames",
    type=click.IntRange(min=1),
    default=None,
    help=f"Frames in all (cameras spread evenly when fewer than needed to stop at each) "
    f"[default: --between per camera step, at most {MAX_FRAMES}; an orbit {ORBIT_FRAMES}].",
)
@click.option(
    "--between",
    type=click.IntRange(min=1),
    default=BETWEEN,
    show_default=True,
    help="Frames per step from one camera to the next (the rest of them virtual).",
)
@click.option("--fps", type=click.FloatRange(0.5, 120), default=FPS, show_default=True)
@click.option(
    "--size",
    type=int,
    default=SIZE,
    show_default=True,
    callback=_check_size,
    help="Short side of each frame in pixels, a multiple of 64.",
)
@click.option(
    "--blend",
    type=click.FloatRange(0, 0.9),
    default=BLEND,
    show_default=True,
    help="Weight of the previous frame where a pixel barely changed (damps the nets' "
    "flicker, not the motion); 0 shows each frame as the attack made it.",
)
@click.option(
    "--show",
    type=click.Choice(("best", "steady")),
    default="best",
    show_default=True,
    help="What each frame shows: the strongest attack (by SSIM where a photo can pick), or "
    "the same paper-setting attack at every frame (the release setting needs a registered "
    "camera's keypoints, so its frames stand out of those between); the leak is the best of "
    "all either way.",
)
@click.option(
    "--frame",
    type=click.Choice(("full", "centre")),
    default="full",
    show_default=True,
    help="The whole image, or its central square (the paper's layout).",
)
@click.option(
    "--strip",
    "strip_items",
    multiple=True,
    metavar="WHAT",
    help="Tour the map as it would ship without: color, sift, keypoints, keep=<fraction> "
    "(repeat or comma-separate to compose).",
)
@click.option("--keep", type=float, default=1.0, help="Keep this fraction of the points (seeded).")
@click.option(
    "--compare-strips",
    default=None,
    metavar="A,B",
    help="Side by side: the baseline and one variant per comma-separated item (join steps "
    "with +: color+sift), and the photo where the frame is a registered camera.",
)
@click.option("--database", type=click.Path(path_type=Path), help="COLMAP database.db.")
@click.option("--images", type=click.Path(path_type=Path), help="Folder of source photos.")
@click.option("--seed", type=int, default=0, show_default=True, help="Seed of every choice.")
@click.option(
    "--models",
    type=click.Path(path_type=Path),
    default=None,
    help="Folder with manifest.json [default: $SFMAUDIT_MODELS or models/].",
)
@click.option(
    "--visibility",
    type=click.Choice(VISIBILITY_MODES),
    default=None,
    help="How occluded points are dropped [default: net when installed, else sparse].",
)
@click.option("--no-refine", is_flag=True, help="Stop after CoarseNet.")
@click.option(
    "--subsets/--no-subsets",
    default=True,
    show_default=True,
    help="At scored frames, also attack with every subset of the attributes (as scan).",
)
@click.option(
    "--release/--no-release",
    default=True,
    show_default=True,
    help="At registered frames, also attack with the camera's own keypoints (as scan).",
)
@click.option(
    "--threads",
    type=click.IntRange(min=0),
    default=0,
    show_default=True,
    help="onnxruntime intra-op threads with --jobs 1 (0: one per core).",
)
@click.option(
    "--jobs",
    "-j",
    type=click.IntRange(min=1),
    default=None,
    help="Worker processes, one frame each at a time [default: one per core].",
)
@click.option(
    "--ray",
    default=None,
    metavar="auto|ADDRESS",
    help="Run the frames as tasks on a Ray cluster (replaces --jobs). Needs the ray extra.",
)
@click.option("--quiet", "-q", is_flag=True, help="No progress bar or notes.")
def tour(map_spec: str, **opts) -> None:
    """A video through MAP: at each frame, the strongest attack at that viewpoint.

    At a registered camera with a photo, every attack scan runs and the best by SSIM is shown
    (its leak goes into tour.json); between cameras (no photo to pick by), the release- or
    paper-setting patch attacks where they apply, else the variant's own cascade.
    """
    from .api import tour as api_tour
    from .terminal import Ui

    try:
        compare = [i for i in (opts["compare_strips"] or "").split(",") if i.strip()]
        specs = tour_specs(opts["strip_items"], opts["keep"], compare, opts["seed"])
    except ValueError as e:
        raise click.BadParameter(str(e), param_hint="'--strip'/'--compare-strips'") from None
    ui = Ui(opts["quiet"], False)
    jobs = opts["jobs"] or os.cpu_count() or 1
    record = api_tour(
        map_spec,
        opts["out"],
        specs=specs,
        jobs=jobs,
        ray=opts["ray"],
        database=opts["database"],
        images=opts["images"],
        reporter=ui,
        bar=frame_bar(ui.err) if ui.bars else silent_bar,
        path=opts["path_kind"],
        frames=opts["frames"],
        between=opts["between"],
        fps=opts["fps"],
        size=opts["size"],
        blend=opts["blend"],
        show=opts["show"],
        frame=opts["frame"],
        seed=opts["seed"],
        models_dir=opts["models"],
        visibility=opts["visibility"],
        refine=not opts["no_refine"],
        subsets=opts["subsets"],
        release=opts["release"],
        threads=opts["threads"],
    )
    if record["video"] != opts["out"].name:
        click.echo(f"sfmaudit: note: no ffmpeg here ({INSTALL}): wrote a GIF instead", err=True)
    click.echo(summary_line(opts["out"].parent / record["video"], record))


def summary_line(video: Path, record: dict) -> str:
    """'wrote tour.mp4: 93 frames at 12 fps, 342x256; leak 0.36 over 24 scored frames'."""
    w, h = record["size"] or (0, 0)
    line = f"wrote {video}: {record['count']} frames at {record['fps']:g} fps, {w}x{h}"
    leaks = [f["leak"] for f in record["frames"] if f["leak"] is not None]
    if leaks:
        line += f"; mean leak {np.mean(leaks):.3f} over {len(leaks)} scored frames"
    rate = record["frames_per_second"]
    return f"{line} ({rate:.2f} frames/s; {video.stem}.json beside it)"
