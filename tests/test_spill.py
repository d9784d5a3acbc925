"""Bulk arrays in unlinked temp files, and the chunked readers that fill them."""

from __future__ import annotations

import os

import numpy as np
import pytest
from conftest import EXAMPLE

from sfmaudit import colmap_io, sfmmap, spill
from sfmaudit import database as db
from sfmaudit.source import open_source

MODEL = EXAMPLE / "sparse" / "0"


def _resident_kib(a: np.ndarray) -> int:
    """Resident KiB of the mapping that holds `a`, from /proc/self/smaps."""
    start = a.__array_interface__["data"][0]
    inside, total = False, 0
    with open("/proc/self/smaps") as f:
        for line in f:
            head = line.split()
            if "-" in head[0] and len(head) >= 5 and all(c in "0123456789abcdef-" for c in head[0]):
                lo, hi = (int(x, 16) for x in head[0].split("-"))
                inside = lo <= start < hi
            elif inside and line.startswith("Rss:"):
                total += int(head[1])
    return total


def test_spilled_arrays_are_zeroed_writable_and_leave_no_file(tmp_path, monkeypatch):
    monkeypatch.setenv("TMPDIR", str(tmp_path))
    monkeypatch.setattr(spill.tempfile, "tempdir", None)
    a = spill.spilled((1 << 18, 2), np.float64)  # 4 MiB: in a file
    assert a.dtype == np.float64 and a.shape == (1 << 18, 2) and not a.any()
    a[:] = 7.0
    assert list(tmp_path.iterdir()) == []  # unlinked as soon as it is mapped
    small = spill.spilled(10, np.int64)
    assert small.base is None  # a tiny array stays on the heap


@pytest.mark.skipif(not os.path.exists("/proc/self/smaps"), reason="needs /proc (Linux)")
def test_release_drops_resident_pages_and_keeps_the_data():
    a = spill.spilled(1 << 21, np.int64)  # 16 MiB
    a[:] = np.arange(len(a))
    assert _resident_kib(a) >= 15 << 10
    spill.release(a)
    assert _resident_kib(a) < 1 << 10
    assert a[12345] == 12345 and a[-1] == len(a) - 1
    spill.release(np.zeros(3))  # a heap array: nothing to do


def _arrays_equal(a, b) -> None:
    for field in a.__dataclass_fields__:
        x, y = getattr(a, field), getattr(b, field)
        if isinstance(x, np.ndarray):
            np.testing.assert_array_equal(x, y, err_msg=field)
        else:
            assert x == y, field


def test_chunked_readers_match_one_big_read(monkeypatch):
    whole_points = colmap_io.read_points3D_bin(MODEL / "points3D.bin")
    whole_images = colmap_io.read_images_bin(MODEL / "images.bin")
    # Chunks shorter than one record: every record straddles a boundary and is read on.
    monkeypatch.setattr(colmap_io, "_CHUNK_BYTES", 37)
    monkeypatch.setattr(colmap_io, "chunks", lambda n, size=5: spill.chunks(n, size))
    _arrays_equal(colmap_io.read_points3D_bin(MODEL / "points3D.bin"), whole_points)
    _arrays_equal(colmap_io.read_images_bin(MODEL / "images.bin"), whole_images)
    assert not whole_points.xyz.flags.writeable  # a read map is frozen


def test_chosen_descriptors_are_the_chosen_keypoints_own(monkeypatch):
    monkeypatch.setattr(sfmmap, "chunks", lambda n, size=7: spill.chunks(n, size))
    with open_source(EXAMPLE) as source:
        sfm = sfmmap.load_map(source, seed=3)
        chosen = sfmmap.choose_track_elements(sfm.track_offsets, 3)
        lengths = np.diff(sfm.track_offsets)
        u = np.random.default_rng(3).random(len(lengths))  # the unchunked draw
        want = sfm.track_offsets[:-1] + np.minimum((u * lengths).astype(int), lengths - 1)
        np.testing.assert_array_equal(chosen, want)
        by_name = db.read_images(source.database)
        to_db = {i: by_name[im.name].image_id for i, im in sfm.images.items()}
        image_ids = [to_db[i] for i in sfm.track_image_ids[chosen].tolist()]
        expect = db.read_keypoint_descriptors(
            source.database, np.asarray(image_ids), sfm.track_point2D_idxs[chosen]
        )
    np.testing.assert_array_equal(sfm.descriptors, expect)


def test_track_length_facts_come_from_the_histogram():
    rng = np.random.default_rng(0)
    for n in (1, 2, 5, 1000):
        lengths = rng.integers(0, 9, n)
        offsets = np.concatenate([[0], np.cumsum(lengths)])
        got = sfmmap._length_stats(sfmmap._length_histogram(offsets))
        assert got["median"] == np.median(lengths)
        assert got["mean"] == pytest.approx(lengths.mean())
        assert (got["min"], got["max"]) == (lengths.min(), lengths.max())
    assert sfmmap._length_stats(np.zeros(1, np.int64))["median"] == 0.0


def test_a_map_loaded_to_describe_has_descriptors_but_cannot_be_attacked():
    with open_source(EXAMPLE) as source:
        full = sfmmap.load_map(source)
        described = sfmmap.load_map(source, read_descriptors=False)
    assert described.descriptors is None and described.descriptors_unread
    assert sfmmap.map_facts(described)["attributes"] == sfmmap.map_facts(full)["attributes"]
    assert sfmmap.map_facts(described)["attributes"]["descriptors"]
    with pytest.raises(RuntimeError, match="describe only"):
        described.attributes  # noqa: B018


def test_a_full_temp_disk_is_an_error_not_a_crash(monkeypatch):
    def full(fd, offset, length):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(spill.os, "posix_fallocate", full)
    with pytest.raises(OSError, match="point TMPDIR at a disk with room") as err:
        spill.spilled((1 << 20, 2), np.float64)
    assert err.value.filename  # the CLI names the folder


def test_scratch_reads_and_writes_work_without_positional_io(tmp_path, monkeypatch):
    monkeypatch.delattr(spill.os, "pwrite", raising=False)
    monkeypatch.delattr(spill.os, "preadv", raising=False)
    with open(tmp_path / "f", "w+b") as f:
        spill.write_at(f, b"abcdef", 4)
        view = memoryview(bytearray(3))
        spill.read_into(f, view, 5)
        assert bytes(view) == b"bcd"
        with pytest.raises(OSError, match="short read"):
            spill.read_into(f, memoryview(bytearray(8)), 6)
