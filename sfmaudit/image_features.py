"""Descriptor access shared by feature stores that read one image's descriptors whole."""

from __future__ import annotations

from collections.abc import Iterable, Iterator

import numpy as np

from .errors import InputError


class WholeImageDescriptors:
    """`iter_descriptors` and `element_descriptors` from a store's `image_descriptors(id)`
    (uint8 SIFT of one image, or None) and `too_few(id)` (the error for a short image)."""

    def image_descriptors(self, store_id: int) -> np.ndarray | None:
        """One image's uint8 descriptors, None when it has none the attacks can read."""
        raise NotImplementedError

    def too_few(self, store_id: int) -> InputError:
        """The error for an image with fewer descriptors than the tracks use."""
        raise NotImplementedError

    def iter_descriptors(self, ids: Iterable[int]) -> Iterator[tuple[int, np.ndarray]]:
        """(store id, uint8 descriptors) of each of `ids` that has them."""
        for store_id in ids:
            desc = self.image_descriptors(store_id)
            if desc is not None:
                yield store_id, desc

    def element_descriptors(self, ids: np.ndarray, keypoints: np.ndarray) -> np.ndarray:
        """uint8 descriptors of (store id, keypoint index) pairs, one image read at a time."""
        out = np.zeros((len(ids), 128), np.uint8)
        for store_id in np.unique(ids).tolist():
            rows = np.flatnonzero(ids == store_id)
            desc = self.image_descriptors(store_id)
            if desc is None or keypoints[rows].max() >= len(desc):
                raise self.too_few(store_id)
            out[rows] = desc[keypoints[rows]]
        return out
