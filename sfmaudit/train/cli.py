"""`sfmaudit train build | labels | fit | export`; torch is imported inside the commands only."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import click
from click.core import ParameterSource

from ..errors import InputError

DIR = click.Path(path_type=Path, file_okay=False)
ATTRS = ("z", "D", "C")


def parse_attrs(value: str) -> tuple[str, ...]:
    """'z,D,C' or 'zDC' -> ("z", "D", "C"): the scanner's rule (z required, channel order)."""
    from ..cascade import parse_attrs as parse

    try:
        return parse(value, ATTRS)
    except ValueError as e:
        raise click.BadParameter(f"{value!r}: {e}") from None


def _names(value: str | None) -> tuple[str, ...]:
    """Comma-separated scene names."""
    return tuple(n for n in (value or "").split(",") if n)


class TrainGroup(click.Group):
    """`train` subcommands; torch missing is one line and exit 2, not a traceback and exit 1."""

    def invoke(self, ctx: click.Context):
        """Run the subcommand, turning a failed `import torch` into an InputError."""
        try:
            return super().invoke(ctx)
        except ImportError as e:
            if (e.name or "").split(".")[0] != "torch":
                raise
            command = f"sfmaudit train {ctx.invoked_subcommand}"
            raise InputError(
                "torch",
                f"not installed: `{command}` needs the train extra (pip install -e '.[train]')",
            ) from None


@click.group(cls=TrainGroup)
def train() -> None:
    """Train the VisibNet/CoarseNet/RefineNet cascade (needs the `train` extra: torch)."""


@train.command()
@click.argument("data_dir", type=click.Path(path_type=Path, exists=True, file_okay=False))
@click.argument("cache_dir", type=DIR)
@click.option("--max-features", default=4096, show_default=True, help="SIFT per photo.")
@click.option("--max-image-size", default=1024, show_default=True, help="Long side for SIFT.")
@click.option(
    "--exhaustive-max",
    default=150,
    show_default=True,
    help="Match all pairs up to this many photos, else sequentially by file name.",
)
@click.option("--overlap", default=15, show_default=True, help="Sequential matching overlap.")
@click.option(
    "--camera-mode",
    type=click.Choice(["auto", "single", "per-image"]),
    default="auto",
    show_default=True,
    help="auto: one shared camera when all photos share size and EXIF camera.",
)
@click.option("--threads", default=-1, show_default=True, help="COLMAP threads (-1: all).")
@click.option("--seed", default=0, show_default=True)
@click.option("--force", is_flag=True, help="Rebuild scenes already in the cache.")
@click.option(
    "--no-reuse-model",
    is_flag=True,
    help="Run SfM even where the folder has sparse/0 and database.db.",
)
@click.option(
    "--keep-project",
    is_flag=True,
    help="Keep each scene's database and model as CACHE_DIR/<scene>/project/ (for scans).",
)
@click.option("--verbose", is_flag=True, help="Show COLMAP's log.")
def build(
    data_dir,
    cache_dir,
    max_features,
    max_image_size,
    exhaustive_max,
    overlap,
    camera_mode,
    threads,
    seed,
    force,
    no_reuse_model,
    keep_project,
    verbose,
):
    """Run SfM on every DATA_DIR/<scene>/images/ and cache what training needs in CACHE_DIR."""
    from rich.console import Console

    from .build import BuildOptions, build_scene, quiet_colmap, scene_dirs

    opts = BuildOptions(
        max_features,
        max_image_size,
        exhaustive_max,
        overlap,
        camera_mode,
        threads,
        seed,
        reuse_model=not no_reuse_model,
    )
    console = Console()
    failed = []
    with quiet_colmap(not verbose):
        for scene in scene_dirs(data_dir):
            try:
                with console.status(f"building {scene.name}"):
                    r = build_scene(scene, cache_dir, opts, force, keep_project)
            except InputError as e:
                failed.append(scene.name)
                console.print(f"[red]{scene.name}: failed[/] ({e})")
                continue
            note = " (cached)" if r.skipped else f" ({r.how})" if r.how != "sfm" else ""
            console.print(
                f"{r.scene}: {r.registered}/{r.images} images registered, "
                f"{r.points:,} points, mean track {r.mean_track:.2f}, "
                f"{r.seconds:.1f} s{note}"
            )
    if failed:
        console.print(f"[red]{len(failed)} scene(s) failed: {', '.join(failed)}[/]")
        sys.exit(1)


@train.command()
@click.argument("cache_dir", type=DIR)
@click.option("--scenes", help="Comma-separated scenes (default: all built).")
@click.option("--size", default=256, show_default=True, help="Feature-map size.")
@click.option("--seed", default=0, show_default=True)
@click.option("--json", "as_json", is_flag=True)
def labels(cache_dir, scenes, size, seed, as_json):
    """How the SfM visibility labels compare with VisibSparse on every registered image."""
    from dataclasses import astuple

    import numpy as np

    from .samples import LabelStats, SampleSpec, label_stats, make_sample, sample_rng
    from .scene import list_scenes, load_scene

    spec = SampleSpec(size=size)
    rows, stats = {}, []
    for name in _names(scenes) or list_scenes(cache_dir):
        scene = load_scene(cache_dir / name)
        samples = [
            make_sample(scene, i, spec, sample_rng(seed, 0, i), augment=False)
            for i in scene.photo_ids
        ]
        stats.append(label_stats(samples))
        rows[name] = stats[-1].as_dict()
    if len(stats) > 1:
        total = np.sum([astuple(st) for st in stats], axis=0)
        rows["all"] = LabelStats(*map(int, total)).as_dict()
    if as_json:
        click.echo(json.dumps(rows, indent=2))
        return
    for name, r in rows.items():
        click.echo(
            f"{name}: {r['points']:,} points; visible {r['visible']:.1%}, occluded "
            f"{r['occluded']:.1%}, undecided {1 - r['labelled']:.1%}; VisibSparse agrees "
            f"on {r['agreement']:.1%} (visible {r['agree_on_visible']:.1%}, occluded "
            f"{r['agree_on_occluded']:.1%})"
        )


@train.command()
@click.argument("cache_dir", type=DIR)
@click.argument("run_dir", type=DIR)
@click.option(
    "--net", type=click.Choice(["visib", "coarse", "refine"]), default="coarse", show_default=True
)
@click.option(
    "--attrs",
    default="all",
    show_default=True,
    help="all: one shared net for every variant (random attribute dropout + presence flags; "
    "exported once per variant); or one variant (z, z,C, z,D, z,D,C) as in the paper.",
)
@click.option("--steps", default=1000, show_default=True)
@click.option("--batch", default=4, show_default=True)
@click.option("--size", default=128, show_default=True, help="Crop (multiple of 64; paper 256).")
@click.option("--width", default=0.25, show_default=True, help="Channel multiplier (paper 1).")
@click.option("--lr", default=1e-4, show_default=True, help="Base rate (given with --resume: new).")
@click.option("--val-every", default=200, show_default=True)
@click.option("--val-images", default=6, show_default=True, help="Per validation scene.")
@click.option("--ckpt-every", default=200, show_default=True)
@click.option("--train-scenes", help="Comma-separated (default: all but validation).")
@click.option("--val-scenes", help="Comma-separated held-out scenes (default: every 5th).")
@click.option(
    "--coarse",
    type=click.Path(path_type=Path, dir_okay=False),
    help="CoarseNet checkpoint whose output RefineNet refines.",
)
@click.option("--perceptual", default=1.0, show_default=True, help="Perceptual loss weight.")
@click.option("--ssim", default=1.0, show_default=True, help="1 - SSIM loss weight.")
@click.option("--adversarial", default=0.01, show_default=True, help="GAN loss weight.")
@click.option(
    "--no-fill", is_flag=True, help="No pull-push depth/colour fills as input (older nets)."
)
@click.option(
    "--embed", default=16, show_default=True, help="Filled descriptor code channels (0: none)."
)
@click.option(
    "--single",
    type=click.Path(path_type=Path, file_okay=False, exists=True),
    help="Folder of single photos mixed into training (SIFT inversion, e.g. BSDS500).",
)
@click.option("--single-fraction", default=0.5, show_default=True, help="Their batch share.")
@click.option("--no-balance", is_flag=True, help="visib: plain BCE, not class-balanced.")
@click.option("--seed", default=0, show_default=True)
@click.option("--device", default="auto", show_default=True, help="auto, cpu or cuda.")
@click.option("--no-bf16", is_flag=True, help="Train in fp32.")
@click.option(
    "--threads",
    type=int,
    help="torch CPU threads (default: all; on a busy machine fewer can be faster).",
)
@click.option(
    "--decay-start",
    type=int,
    help="Cosine-decay the learning rate to 0 from this step to --steps (also with --resume).",
)
@click.option("--resume", is_flag=True, help="Continue RUN_DIR/last.pt (to --steps).")
@click.option("--quiet", is_flag=True, help="No progress bar.")
def fit(cache_dir: Path, run_dir: Path, **o) -> None:
    """Train one net on the scenes built in CACHE_DIR; checkpoints and train.log in RUN_DIR."""
    import dataclasses

    import torch

    from .fit import FitConfig, Trainer, config_from_dict, split_scenes
    from .nets import FULL

    if o["threads"]:
        torch.set_num_threads(o["threads"])
    last = run_dir / "last.pt"
    if o["resume"]:
        if not last.is_file():
            raise click.UsageError(f"--resume: no {last}")
        cfg = config_from_dict(torch.load(last, map_location="cpu", weights_only=False)["config"])
        cfg = dataclasses.replace(cfg, steps=o["steps"])
        if o["decay_start"] is not None:
            cfg = dataclasses.replace(cfg, decay_start=o["decay_start"])
        if click.get_current_context().get_parameter_source("lr") is ParameterSource.COMMANDLINE:
            cfg = dataclasses.replace(cfg, lr=o["lr"])  # a warm restart at a chosen rate
    else:
        if last.exists():
            raise click.UsageError(f"{last} exists: pass --resume or another RUN_DIR")
        train, val = split_scenes(cache_dir, _names(o["train_scenes"]), _names(o["val_scenes"]))
        same = "net size width batch steps lr seed val_every val_images ckpt_every perceptual ssim"
        cfg = FitConfig(
            **{k: o[k] for k in (*same.split(), "adversarial")},
            attrs=FULL if o["attrs"] == "all" else parse_attrs(o["attrs"]),
            shared=o["attrs"] == "all",
            balance=not o["no_balance"],
            bf16=not o["no_bf16"],
            fill=not o["no_fill"],
            decay_start=o["decay_start"],
            single=str(o["single"].resolve()) if o["single"] else None,
            single_fraction=o["single_fraction"],
            embed=o["embed"],
            train_scenes=train,
            val_scenes=val,
            coarse=str(o["coarse"]) if o["coarse"] else None,
        )
    try:
        trainer = Trainer(cfg, cache_dir, run_dir, o["device"])
    except ValueError as e:
        raise click.UsageError(str(e)) from None
    if o["resume"]:
        trainer.restore(last)
    overlap = set(cfg.train_scenes) & set(cfg.val_scenes)
    click.echo(
        f"{cfg.net} {'shared' if cfg.shared else ''.join(cfg.attrs)}: train "
        f"{', '.join(cfg.train_scenes)}; validate {', '.join(cfg.val_scenes)}"
        f"{' (not held out: ' + ', '.join(sorted(overlap)) + ')' if overlap else ''}; "
        f"{trainer.device}"
    )
    state = trainer.fit(progress=not o["quiet"])
    if state.history:
        final = state.history[-1]
        click.echo(
            "final validation: "
            + ", ".join(f"{k} {v:.4f}" for k, v in final.items() if isinstance(v, float))
        )


@train.command(name="export")
@click.argument(
    "checkpoints",
    nargs=-1,
    required=True,
    type=click.Path(path_type=Path, exists=True, dir_okay=False),
)
@click.option("--out", type=DIR, default=Path("models"), show_default=True)
@click.option("--variants", help="Shared nets: comma-separated variant keys (default: all).")
@click.option(
    "--weights",
    type=click.Choice(["fp16", "fp32"]),
    default="fp16",
    show_default=True,
    help="How weights are stored (compute is fp32 either way).",
)
def export_cmd(checkpoints, out, variants, weights):
    """Write ONNX files + models/manifest.json; each is checked against torch (onnxruntime)."""
    from .export import PARITY_TOL, export_checkpoint

    keys = tuple(v for v in (variants or "").split(",") if v) or None
    for ckpt in checkpoints:
        try:
            entries = export_checkpoint(ckpt, out, keys, weights)
        except ValueError as e:
            raise click.UsageError(str(e)) from None
        for e in entries:
            click.echo(
                f"{out / e['file']}: parity {e['parity_max_abs_diff']:.1e} "
                f"(<= {PARITY_TOL:g}), validation {e['validation']}"
            )
    click.echo(f"wrote {out / 'manifest.json'}")


@train.command()
@click.argument("checkpoint", type=click.Path(path_type=Path, exists=True, dir_okay=False))
@click.argument("out", type=click.Path(path_type=Path, dir_okay=False))
def compact(checkpoint: Path, out: Path) -> None:
    """Write CHECKPOINT's weights (fp16) and step to OUT, without optimiser state.

    Small enough to commit (models/checkpoints/), so a later session continues training:
    copy it to RUN_DIR/last.pt and run `train fit ... RUN_DIR --resume --steps N`.
    """
    from .fit import compact_checkpoint

    compact_checkpoint(checkpoint, out)
    click.echo(f"wrote {out} ({out.stat().st_size / 2**20:.1f} MiB)")


@train.command()
@click.argument("cache_dir", type=DIR)
@click.argument(
    "folders",
    nargs=-1,
    required=True,
    type=click.Path(path_type=Path, exists=True, file_okay=False),
)
@click.option("--max-features", default=4096, show_default=True, help="SIFT per photo.")
@click.option("--per-photo", default=512, show_default=True, help="Patches kept per photo.")
@click.option("--seed", default=0, show_default=True)
def keypoints(cache_dir: Path, folders, max_features: int, per_photo: int, seed: int) -> None:
    """SIFT keypoints, descriptors and their patches of each photo folder (cached)."""
    from .keypoints import build_keypoint_set

    for folder in folders:
        path = build_keypoint_set(
            folder,
            cache_dir / "_keypoints",
            max_features=max_features,
            per_photo=per_photo,
            seed=seed,
        )
        click.echo(f"{folder}: {path}")


@train.command()
@click.argument("cache_dir", type=DIR)
@click.argument("out_dir", type=DIR)
@click.option("--scenes", default=None, help="Comma-separated scenes (default: every project).")
@click.option("--size", default=256, show_default=True, help="Short side of each camera's arrays.")
@click.option("--seed", default=0, show_default=True)
@click.option(
    "--keep",
    default=1.0,
    show_default=True,
    type=click.FloatRange(0, 1, min_open=True),
    help="Share of the points kept (as `--keep`); below 1 a scene is written as <scene>-keep<F>.",
)
def patchdata(
    cache_dir: Path, out_dir: Path, scenes: str | None, size: int, seed: int, keep: float
) -> None:
    """The patch RefineNet's inputs at every camera of the scenes built with --keep-project."""
    from .build import kept_project
    from .patchdata import write_scene

    names = _names(scenes) or tuple(
        sorted(p.parent.name for p in cache_dir.glob("*/project/database.db"))
    )
    for name in names:
        project, images = kept_project(cache_dir, name)
        folder = name if keep == 1 else f"{name}-keep{keep:g}"
        count = write_scene(project, images, out_dir / folder, size, seed, keep)
        click.echo(f"{folder}: {count} cameras")


@train.command()
@click.argument("run_dir", type=DIR)
@click.option("--train", "train_sets", required=True, help="Comma-separated keypoint .npz sets.")
@click.option("--val", "val_sets", required=True, help="Comma-separated held-out .npz sets.")
@click.option("--steps", default=4000, show_default=True)
@click.option("--batch", default=4096, show_default=True)
@click.option("--lr", default=2e-3, show_default=True)
@click.option("--hidden", default=512, show_default=True)
@click.option("--layers", default=3, show_default=True)
@click.option("--seed", default=0, show_default=True)
@click.option("--threads", default=1, show_default=True)
def decoder(run_dir: Path, train_sets: str, val_sets: str, **o) -> None:
    """Train the descriptor decoder (descriptor -> the patch it describes)."""
    from .decoder import DecoderConfig, fit_decoder

    paths = lambda text: [Path(p) for p in _names(text)]  # noqa: E731
    for p in paths(train_sets) + paths(val_sets):
        if not p.is_file():
            raise InputError(p, "no such keypoint set (run `sfmaudit train keypoints`)")
    fit_decoder(paths(train_sets), paths(val_sets), run_dir, DecoderConfig(**o))


@train.command()
@click.argument("run_dir", type=DIR)
@click.option("--train", "train_sets", required=True, help="Comma-separated keypoint .npz sets.")
@click.option("--val", "val_sets", required=True, help="Comma-separated held-out .npz sets.")
@click.option("--steps", default=6000, show_default=True, help="Total steps (resumes).")
@click.option("--batch", default=256, show_default=True)
@click.option("--lr", default=1e-3, show_default=True)
@click.option("--seed", default=0, show_default=True)
@click.option("--threads", default=1, show_default=True)
@click.option("--maps", default="", help="Comma-separated map keypoint sets (train map-keypoints).")
@click.option("--val-maps", default="", help="Comma-separated held-out map keypoint sets.")
@click.option("--map-fraction", default=0.5, show_default=True, help="Share of map batches.")
@click.option("--schedule-from", default=0, show_default=True, help="Cosine schedule's start.")
@click.option("--spacing", is_flag=True, help="Also read log2(spacing / image side) for the scale.")
def orient(run_dir: Path, train_sets: str, val_sets: str, maps: str, val_maps: str, **o) -> None:
    """Train the keypoint-geometry head (orientation and scale from the neighbourhood)."""
    from .orient import OrientConfig, fit_orient

    paths = lambda text: [Path(p) for p in _names(text)]  # noqa: E731
    for p in paths(train_sets) + paths(val_sets) + paths(maps) + paths(val_maps):
        if not p.is_file():
            raise InputError(p, "no such keypoint set (run `sfmaudit train keypoints`)")
    cfg = OrientConfig(**o)
    best = fit_orient(
        paths(train_sets), paths(val_sets), run_dir, cfg, paths(maps), paths(val_maps)
    )
    click.echo(json.dumps(best))


@train.command(name="map-keypoints")
@click.argument("cache_dir", type=DIR)
@click.option("--scenes", required=True, help="Comma-separated scenes built with --keep-project.")
@click.option("--out", type=DIR, default=None, help="Default: CACHE_DIR/_mapkeypoints.")
def map_keypoints_cmd(cache_dir: Path, scenes: str, out: Path | None) -> None:
    """Write each scene's observed keypoints with their true shapes, for `train orient --maps`."""
    import numpy as np

    from .build import kept_project
    from .map_keypoints import write_map_keypoints

    for scene in _names(scenes):
        kept_project(cache_dir, scene)  # every scene's project is there before any is written
    for path in write_map_keypoints(
        cache_dir, list(_names(scenes)), out or cache_dir / "_mapkeypoints"
    ):
        with np.load(path) as z:
            click.echo(f"{path}: {len(z['counts'])} images, {len(z['keypoints']):,} keypoints")


@train.command(name="patch-refine")
@click.argument("data_dir", type=DIR)
@click.argument("run_dir", type=DIR)
@click.option("--train", "train_scenes", required=True, help="Comma-separated scenes.")
@click.option("--val", "val_scenes", required=True, help="Comma-separated held-out scenes.")
@click.option("--steps", default=3000, show_default=True)
@click.option("--batch", default=8, show_default=True)
@click.option("--crop", default=192, show_default=True)
@click.option("--lr", default=1e-3, show_default=True)
@click.option("--width", default=1.0, show_default=True, help="Channel multiplier.")
@click.option(
    "--hinge",
    default=0.0,
    show_default=True,
    help="Weight of losing to an attack reading fewer attributes.",
)
@click.option("--seed", default=0, show_default=True)
@click.option("--threads", default=2, show_default=True)
@click.option("--eval-every", default=250, show_default=True)
def patch_refine(data_dir: Path, run_dir: Path, train_scenes: str, val_scenes: str, **o) -> None:
    """Train the patch RefineNet on `train patchdata` arrays (resumes from RUN_DIR/last.pt)."""
    from .patch_refine import PatchRefineConfig, fit_patch_refine

    best = fit_patch_refine(
        data_dir,
        list(_names(train_scenes)),
        list(_names(val_scenes)),
        run_dir,
        PatchRefineConfig(**o),
    )
    click.echo(json.dumps(best, indent=1))


@train.command(name="export-patch-refine")
@click.argument("run_dir", type=DIR)
@click.option("--out", type=DIR, default=Path("models"), show_default=True)
@click.option("--size", default=256, show_default=True, help="Short side it runs at.")
@click.option("--compact", type=Path, default=None, help="Also write a compact checkpoint here.")
def export_patch_refine_cmd(run_dir: Path, out: Path, size: int, compact: Path | None) -> None:
    """Export RUN_DIR/best.pt as models/patch_refine.onnx and record it in the manifest."""
    from .patch_refine import compact_patch_refine, export_patch_refine

    entry = export_patch_refine(run_dir, out, size)
    if compact is not None:
        compact_patch_refine(run_dir, compact)
    step, diff = entry["training"]["steps"], entry["parity_max_abs_diff"]
    click.echo(f"{entry['file']}: step {step}, parity {diff:.1e}")


@train.command(name="export-geometry")
@click.argument("run_dir", type=click.Path(path_type=Path, exists=True, file_okay=False))
@click.option("--out", type=DIR, default=Path("models"), show_default=True)
@click.option("--compact", type=click.Path(path_type=Path, dir_okay=False), default=None)
@click.option(
    "--alternative",
    type=click.Path(path_type=Path, exists=True, dir_okay=False),
    default=None,
    help="A second head's checkpoint (photos only), tried at its own scale.",
)
def export_geometry_cmd(
    run_dir: Path, out: Path, compact: Path | None, alternative: Path | None
) -> None:
    """Export the best keypoint-geometry head of RUN_DIR to OUT/geometry.onnx (and compact it)."""
    from .orient import PHOTO_SETS, compact_orient, export_geometry

    entry = export_geometry(run_dir / "best.pt", out, dict(PHOTO_SETS), alternative)
    if compact is not None:
        compact_orient(run_dir, compact)
    diff = entry["parity_max_abs_diff"]
    click.echo(f"{out / entry['file']}: {entry['bytes']:,} bytes, parity {diff:.2e}")


@train.command(name="calibrate-scale")
@click.argument("cache_dir", type=DIR)
@click.option("--train", "train_scenes", required=True, help="Comma-separated scenes to fit on.")
@click.option("--val", "val_scenes", required=True, help="Comma-separated held-out scenes.")
@click.option("--models", type=DIR, default=Path("models"), show_default=True)
@click.option("--cameras", default=10, show_default=True, help="Cameras per scene.")
def calibrate_scale_cmd(
    cache_dir: Path, train_scenes: str, val_scenes: str, models: Path, cameras: int
) -> None:
    """Fit the geometry head's scale calibration on scenes built with --keep-project."""
    from .scale_calibration import calibrate

    record = calibrate(cache_dir, list(_names(train_scenes)), list(_names(val_scenes)), models,
                       cameras)  # fmt: skip
    for name, found in record["validation"].items():
        head, cal = found["head"], found["calibrated"]
        click.echo(
            f"{name}: median |error| {head['median_abs_octaves']:.2f} -> "
            f"{cal['median_abs_octaves']:.2f} octaves (bias {head['bias']:+.2f} -> "
            f"{cal['bias']:+.2f}), {found['keypoints']} keypoints"
        )


@train.command(name="export-decoder")
@click.argument("run_dir", type=click.Path(path_type=Path, exists=True, file_okay=False))
@click.option("--out", type=DIR, default=Path("models"), show_default=True)
def export_decoder_cmd(run_dir: Path, out: Path) -> None:
    """Export a trained descriptor decoder to OUT/decoder.onnx and the manifest."""
    from .decoder import install_decoder

    entry = install_decoder(run_dir, out)
    diff = entry["parity_max_abs_diff"]
    click.echo(f"{out / entry['file']}: {entry['bytes']:,} bytes, parity {diff:.2e}")


@train.command()
@click.argument("photos_dir", type=DIR)
@click.argument("cache_dir", type=DIR)
@click.option("--scenes", "count", default=16, show_default=True, help="Scenes to generate.")
@click.option("--start", default=0, show_default=True, help="Index of the first scene.")
@click.option(
    "--textures",
    type=click.Path(path_type=Path, exists=True, file_okay=False),
    required=True,
    help="Folder of photos to texture the scenes with.",
)
@click.option("--seed", default=0, show_default=True)
def synth(photos_dir: Path, cache_dir: Path, count: int, start: int, textures: Path, seed: int):
    """Generate synthetic rooms, reconstruct them and label visibility exactly (cached)."""
    from .synth import build_synth

    for facts in build_synth(photos_dir, cache_dir, count, textures, seed, start):
        click.echo(json.dumps(facts))
