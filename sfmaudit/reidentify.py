"""The re-identification stage of a scan: rank each camera's photo among the map's photos.

The gallery is every photo of the loaded map (embedded once per scan); each scored camera's
reported reconstruction is the query. A hit is the true photo or a photo that sees at least
half of the points the camera sees (`reid.covisible_hits`, from the full map's tracks): the
reconstruction shows those same surfaces. Chance is computed per camera from its hit count.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .embedding import (
    ReidNet,
    chance_top_k,
    covisible_hits,
    embed_map_photos,
    gallery_rows,
    reid_rank,
)
from .errors import InputError
from .sfmmap import SfmMap


@dataclass(frozen=True)
class Gallery:
    """The map's photos as embeddings, and the net that made them."""

    net: ReidNet
    image_ids: list[int]
    embeddings: np.ndarray  # (N, dim), rows in the order of image_ids


def open_gallery(sfm: SfmMap, models_dir: Path | None, threads: int) -> tuple[Gallery | None, str]:
    """The gallery of `sfm`'s photos, or None and why re-identification cannot run."""
    try:
        net = ReidNet(models_dir, threads=max(1, threads))
    except InputError as e:
        return None, f"re-identification skipped: {e.problem}"
    ids, embeddings = embed_map_photos(net, sfm)
    if len(ids) < 2:
        return None, "re-identification skipped: fewer than two photos to rank among"
    return Gallery(net, ids, embeddings), f"re-identification among {len(ids)} photos"


def identify(gallery: Gallery, sfm: SfmMap, image_id: int, embedding: np.ndarray) -> dict | None:
    """Rank of `image_id`'s photo for a reconstruction's embedding; None if it has no photo."""
    if image_id not in gallery.image_ids:
        return None
    true_row = gallery.image_ids.index(image_id)
    hits = gallery_rows(gallery.image_ids, covisible_hits(sfm, image_id)) | {true_row}
    rank = reid_rank(embedding, gallery.embeddings, true_row, hits)
    size = len(gallery.image_ids)
    return {
        "rank": rank,
        "hit_top1": rank <= 1,
        "hit_top5": rank <= 5,
        "hits": len(hits),
        "gallery": size,
        "chance_top1": chance_top_k(size, len(hits), 1),
        "chance_top5": chance_top_k(size, len(hits), 5),
    }
