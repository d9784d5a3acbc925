"""The `sfmaudit` command line: info, strip (scan and compare live in their own modules)."""

from __future__ import annotations

import functools
import json
import sys
from pathlib import Path

import click
from rich.console import Console
from rich.markup import escape
from rich.table import Table

from . import __version__
from .consistency import check_facts
from .errors import InputError
from .sfmmap import load_map, map_facts
from .source import open_source
from .strip import StripSpec, check_keep, write_stripped

EXIT_USAGE = 2  # bad usage or bad input; 1 is reserved for "leak over threshold"


class AuditGroup(click.Group):
    """A click group that turns input errors into one line on stderr and exit code 2."""

    def invoke(self, ctx: click.Context):
        """Run the subcommand, reporting InputError/OSError without a traceback."""
        try:
            return super().invoke(ctx)
        except InputError as e:
            _fail(str(e))
        except OSError as e:
            _fail(f"{e.filename or ''}: {e.strerror or e}".lstrip(": "))


def _fail(message: str) -> None:
    """Print one error line and exit with the usage/input code."""
    click.echo(f"sfmaudit: error: {message}", err=True)
    sys.exit(EXIT_USAGE)


def map_options(func):
    """The options every command that reads a MAP shares."""

    @click.option("--database", type=click.Path(path_type=Path), help="COLMAP database.db.")
    @click.option("--images", type=click.Path(path_type=Path), help="Folder of source photos.")
    @click.option("--seed", type=int, default=0, show_default=True, help="Seed of every choice.")
    @click.option(
        "--reconstruction",
        type=click.IntRange(min=0),
        default=0,
        show_default=True,
        help="Which reconstruction of a file holding several (OpenSfM): 0 is the largest.",
    )
    @functools.wraps(func)
    def wrapper(*args, **kwargs):
        return func(*args, **kwargs)

    return wrapper


@click.group(cls=AuditGroup, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="sfmaudit")
def main() -> None:
    """Audit how much of a scene an SfM map leaks to an image-inversion attack."""


def _yes(flag: bool) -> str:
    """Coloured yes/no for rich tables."""
    return "[red]yes[/]" if flag else "[green]no[/]"


@main.command()
@click.argument("map_spec", metavar="MAP")
@map_options
@click.option("--json", "as_json", is_flag=True, help="Print the facts as JSON.")
def info(
    map_spec: str,
    database: Path | None,
    images: Path | None,
    seed: int,
    reconstruction: int,
    as_json: bool,
):
    """Describe MAP: points, images, cameras, attributes present, track lengths."""
    with open_source(
        map_spec, database, images, progress=not as_json, reconstruction=reconstruction
    ) as source:
        sfm = load_map(source, seed, read_descriptors=False)  # checked, not read: facts only
        facts = {**map_facts(sfm), "resolved": source.resolved()}
        if sfm.keypoint_checks:  # whether the database's keypoints are the model's, per image
            facts["database_check"] = check_facts(sfm.keypoint_checks, sfm.images)
    if as_json:
        click.echo(json.dumps(facts, indent=2))
        return
    table = Table(title=f"SfM map {facts['source']}", show_header=False)
    table.add_column("what", style="bold")
    table.add_column("value")
    table.add_row("model format", str(facts.get("model_format", "–")))
    table.add_row("points3D", f"{facts['points3D']:,}")
    table.add_row("registered images", str(facts["registered_images"]))
    if facts.get("unusable_images"):
        table.add_row("unusable images", f"[red]{facts['unusable_images']}[/] (see notes)")
    models = ", ".join(f"{n} × {m}" for m, n in facts["camera_models"].items())
    table.add_row("cameras", f"{facts['cameras']} ({models})")
    attrs = facts["attributes"]
    table.add_row("colour", _yes(attrs["color"]))
    table.add_row("SIFT descriptors", _yes(attrs["descriptors"]))
    shapes = "yes (scale, orientation)"
    table.add_row("keypoint shapes", shapes if attrs.get("keypoint_shapes") else "no")
    table.add_row("photos", f"{attrs['photos']} of {facts['registered_images']}")
    if facts.get("database_check"):
        table.add_row("database keypoints", _check_row(facts["database_check"]))
    t = facts["track_length"]
    table.add_row(
        "track length", f"mean {t['mean']:.2f}, median {t['median']:g}, {t['min']}–{t['max']}"
    )
    table.add_row("observations", f"{facts['observations']:,}")
    if facts.get("mean_observations_per_image") is not None:
        table.add_row("observations per image", f"{facts['mean_observations_per_image']:.1f}")
    if facts.get("mean_reprojection_error") is not None:
        table.add_row("mean reprojection error", f"{facts['mean_reprojection_error']:.3f} px")
    for what, path in facts["resolved"].items():
        table.add_row(f"{what} used", escape(path or "none found"))
    for note in facts["notes"]:
        table.add_row("note", note)
    Console().print(table)


def _check_row(check: dict) -> str:
    """'24 of 24 images match the model' or the verdicts' counts (see the notes)."""
    if check["exact"] == check["checked"]:
        return f"{check['exact']} of {check['checked']} images match the model"
    counts = [
        f"{check[k]} {label}"
        for k, label in (("exact", "match"), ("scaled", "rescaled"), ("refused", "[red]refused[/]"))
        if check[k]
    ]
    counts += [f"{check['unchecked']} unchecked"] if check["unchecked"] else []
    return f"{', '.join(counts)} of {check['checked']} images (see notes)"


@main.command(name="strip")
@click.argument("map_spec", metavar="MAP")
@click.argument("out", type=click.Path(path_type=Path))
@map_options
@click.option(
    "--strip",
    "items",
    multiple=True,
    help="color, sift, keypoints or keep=<fraction>; repeat or comma-separate to compose.",
)
@click.option("--keep", type=float, default=1.0, help="Fraction of points to keep (seeded).")
@click.option("--force", is_flag=True, help="Replace OUT if it holds an earlier stripped model.")
def strip_cmd(map_spec, out, database, images, seed, reconstruction, items, keep, force):
    """Write MAP without the stripped attributes to OUT: the model a release would ship."""
    try:
        check_keep(keep)
    except ValueError as e:
        raise click.BadParameter(str(e), param_hint="--keep") from None
    try:
        spec = StripSpec.parse(items, keep=keep, seed=seed)
    except ValueError as e:
        raise click.BadParameter(str(e), param_hint="--strip") from None
    if spec.label == "unstripped":
        raise click.UsageError(
            "nothing to strip: give --strip color|sift|keypoints|keep=F or --keep F < 1"
        )
    with open_source(map_spec, database, images, reconstruction=reconstruction) as source:
        sfm = load_map(source, seed)
        write_stripped(sfm, spec, out, force)
    click.echo(f"wrote {out} ({spec.label})")


def _register_subcommands() -> None:
    """Attach commands defined in their own modules (none of them imports torch at load time)."""
    from .scan_cli import compare, scan
    from .tour import tour
    from .train.cli import train

    for command in (scan, compare, tour, train):
        main.add_command(command)


_register_subcommands()
