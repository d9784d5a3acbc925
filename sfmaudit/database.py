"""Read a COLMAP database.db strictly read-only, for every schema COLMAP 3.x-4.x has written.

`pycolmap.Database.open` upgrades a file's schema in place, so a user's database is only ever
opened here through sqlite with `mode=ro&immutable=1`: no write, no journal, no side files.
"""

from __future__ import annotations

import sqlite3
import urllib.parse
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .errors import InputError

SIFT_TYPE = 0  # FeatureExtractorType.SIFT in the 4.x `descriptors.type` column; 3.x has no column


@dataclass(frozen=True)
class DatabaseImage:
    """One row of the `images` table."""

    image_id: int
    name: str
    camera_id: int


@contextmanager
def connect_readonly(path: Path) -> Iterator[sqlite3.Connection]:
    """Open `path` read-only and immutable; raise InputError if it is not a readable database."""
    wal = Path(f"{path}-wal")
    if wal.is_file() and wal.stat().st_size > 0:
        # Immutable mode would silently ignore it; plain read-only mode would write a -shm file.
        raise InputError(path, "has an unmerged write-ahead log (-wal): close COLMAP first")
    uri = "file:" + urllib.parse.quote(str(Path(path).absolute())) + "?mode=ro&immutable=1"
    try:
        conn = sqlite3.connect(uri, uri=True)
        conn.execute("SELECT count(*) FROM sqlite_master").fetchone()
    except sqlite3.Error as e:
        raise InputError(path, f"not a readable SQLite database ({e})") from None
    try:
        yield conn
    except sqlite3.Error as e:
        raise InputError(path, f"cannot read COLMAP database ({e})") from None
    finally:
        conn.close()


def _tables(conn: sqlite3.Connection) -> dict[str, set[str]]:
    """Table name -> column names."""
    names = [r[0] for r in conn.execute("SELECT name FROM sqlite_master WHERE type='table'")]
    return {n: {r[1] for r in conn.execute(f"PRAGMA table_info('{n}')")} for n in names}


def _require(path: Path, tables: dict[str, set[str]], table: str, columns: set[str]) -> None:
    """Raise InputError unless `table` exists with at least `columns`."""
    if table not in tables:
        raise InputError(path, f"not a COLMAP database: no '{table}' table")
    missing = columns - tables[table]
    if missing:
        raise InputError(path, f"'{table}' table lacks columns {sorted(missing)}")


def read_images(path: Path) -> dict[str, DatabaseImage]:
    """Image name -> its database row."""
    with connect_readonly(path) as conn:
        _require(path, _tables(conn), "images", {"image_id", "name", "camera_id"})
        rows = conn.execute("SELECT image_id, name, camera_id FROM images").fetchall()
    return {name: DatabaseImage(int(i), name, int(c)) for i, name, c in rows}


def _blob_to_descriptors(
    path: Path, image_id: int, rows: int, cols: int, blob: bytes
) -> np.ndarray:
    """Decode one descriptors blob as uint8 (rows, cols), refusing a size mismatch."""
    if _descriptor_count(path, image_id, rows, cols, None if blob is None else len(blob)) == 0:
        return np.zeros((0, 128), np.uint8)
    return np.frombuffer(blob, np.uint8).reshape(rows, cols)


def _descriptor_count(path: Path, image_id: int, rows: int, cols: int, size: int | None) -> int:
    """Descriptors in a blob of `size` bytes (None: NULL) said to hold rows x cols uint8 SIFT."""
    if size is None or rows == 0:
        return 0
    if cols != 128 or size != rows * cols:
        raise InputError(
            path,
            f"descriptors of image_id {image_id} are not uint8 SIFT: {rows}x{cols} in {size} bytes",
        )
    return rows


def read_descriptors(path: Path, image_ids: set[int] | None = None) -> dict[int, np.ndarray]:
    """image_id -> uint8 (num_keypoints, 128) SIFT descriptors; other feature types are skipped."""
    with connect_readonly(path) as conn:
        tables = _tables(conn)
        _require(path, tables, "descriptors", {"image_id", "rows", "cols", "data"})
        has_type = "type" in tables["descriptors"]
        query = "SELECT image_id, rows, cols, data" + (", type" if has_type else "")
        out: dict[int, np.ndarray] = {}
        for row in conn.execute(query + " FROM descriptors"):
            image_id, rows, cols, blob = int(row[0]), int(row[1]), int(row[2]), row[3]
            if image_ids is not None and image_id not in image_ids:
                continue
            if has_type and row[4] != SIFT_TYPE:
                continue
            out[image_id] = _blob_to_descriptors(path, image_id, rows, cols, blob)
    return out


def _descriptor_query(conn: sqlite3.Connection, path: Path, columns: str) -> tuple[str, bool]:
    """SELECT `columns` (+ type, where the schema has it) FROM descriptors, and whether it has."""
    tables = _tables(conn)
    _require(path, tables, "descriptors", {"image_id", "rows", "cols", "data"})
    has_type = "type" in tables["descriptors"]
    return f"SELECT {columns}{', type' if has_type else ''} FROM descriptors", has_type


def read_descriptor_counts(path: Path, image_ids: set[int] | None = None) -> dict[int, int]:
    """image_id -> number of SIFT descriptors, each checked as read_descriptors does, no blob read.

    SQLite answers length() of a blob from its record header, so this costs no descriptor bytes.
    """
    out: dict[int, int] = {}
    with connect_readonly(path) as conn:
        query, has_type = _descriptor_query(conn, path, "image_id, rows, cols, length(data)")
        for row in conn.execute(query):
            image_id = int(row[0])
            if (image_ids is not None and image_id not in image_ids) or (
                has_type and row[4] != SIFT_TYPE
            ):
                continue
            size = None if row[3] is None else int(row[3])
            out[image_id] = _descriptor_count(path, image_id, int(row[1]), int(row[2]), size)
    return out


def iter_descriptors(path: Path, image_ids: Iterable[int]) -> Iterator[tuple[int, np.ndarray]]:
    """(image_id, uint8 (rows, 128) SIFT descriptors) of each of `image_ids` that has them.

    One blob is fetched per step, so a caller that takes its rows and drops the table holds one
    image's descriptors at a time, not the database's.
    """
    with connect_readonly(path) as conn:
        yield from _iter_descriptors(conn, path, image_ids)


def _iter_descriptors(
    conn: sqlite3.Connection, path: Path, image_ids: Iterable[int]
) -> Iterator[tuple[int, np.ndarray]]:
    """iter_descriptors on an open connection."""
    query, has_type = _descriptor_query(conn, path, "rows, cols, data")
    query += " WHERE image_id = ?"
    for image_id in image_ids:
        row = conn.execute(query, (int(image_id),)).fetchone()
        if row is None or (has_type and row[3] != SIFT_TYPE):
            continue
        yield (
            int(image_id),
            _blob_to_descriptors(path, int(image_id), int(row[0]), int(row[1]), row[2]),
        )


def count_rows(path: Path, table: str) -> int:
    """Rows in `table`, 0 if the table does not exist."""
    with connect_readonly(path) as conn:
        if table not in _tables(conn):
            return 0
        return int(conn.execute(f"SELECT count(*) FROM '{table}'").fetchone()[0])


def copy_database(
    src: Path,
    dst: Path,
    drop_descriptors: bool = False,
    keep_rows: dict[int, np.ndarray] | None = None,
    drop_shapes: bool = False,
) -> None:
    """Copy database `src` to the new file `dst`, schema untouched, descriptors optional.

    `keep_rows` (database image_id -> keypoint indices) zeroes every other descriptor row:
    a subsampled map must not ship the appearance of the keypoints it dropped. Rows are
    zeroed, not deleted, so keypoint indices stay valid. `drop_shapes` keeps only each
    keypoint's position (2 columns), which COLMAP reads as a keypoint of unit shape.
    """
    with connect_readonly(src) as conn:
        out = sqlite3.connect(dst)
        try:
            conn.backup(out)  # page-level copy keeps the schema version the user's COLMAP wrote
            out.execute("PRAGMA journal_mode=DELETE")  # a release file with no -wal companion
            if drop_descriptors:
                out.execute("DELETE FROM descriptors")
            elif keep_rows is not None:
                _zero_rows(out, keep_rows)
            if drop_shapes:
                _positions_only(out)
            if drop_descriptors or keep_rows is not None or drop_shapes:
                out.commit()
                out.execute("VACUUM")  # freed pages would otherwise still hold the descriptors
        finally:
            out.close()


def _zero_rows(conn: sqlite3.Connection, keep_rows: dict[int, np.ndarray]) -> None:
    """Zero each image's descriptor rows outside `keep_rows[image_id]` (all of them if absent)."""
    for image_id, rows, cols, data in conn.execute(
        "SELECT image_id, rows, cols, data FROM descriptors"
    ).fetchall():
        if not rows or not cols or data is None or len(data) != rows * cols:
            continue  # an empty or foreign-typed table: nothing SIFT-shaped to keep or drop
        table = np.frombuffer(data, np.uint8).reshape(rows, cols).copy()
        mask = np.zeros(rows, bool)
        keep = np.asarray(keep_rows.get(image_id, ()), np.int64)
        mask[keep[(keep >= 0) & (keep < rows)]] = True
        table[~mask] = 0
        conn.execute(
            "UPDATE descriptors SET data = ? WHERE image_id = ?", (table.tobytes(), image_id)
        )


def _positions_only(conn: sqlite3.Connection) -> None:
    """Rewrite every keypoints row as its first two columns (x, y): no scale, no orientation."""
    for image_id, rows, cols, data in conn.execute(
        "SELECT image_id, rows, cols, data FROM keypoints"
    ).fetchall():
        if not rows or not cols or cols <= 2 or data is None or len(data) != rows * cols * 4:
            continue
        xy = np.frombuffer(data, np.float32).reshape(rows, cols)[:, :2].copy()
        conn.execute(
            "UPDATE keypoints SET cols = 2, data = ? WHERE image_id = ?", (xy.tobytes(), image_id)
        )


_BATCH = 256  # image ids per `IN (...)` query: well under SQLite's 999-parameter floor


def _batches(ids: list[int]) -> Iterator[list[int]]:
    """`ids` in slices of at most _BATCH."""
    for start in range(0, len(ids), _BATCH):
        yield ids[start : start + _BATCH]


def read_keypoint_descriptors(
    path: Path, image_ids: np.ndarray, point2D_idxs: np.ndarray
) -> np.ndarray:
    """uint8 (E, 128) SIFT descriptors of keypoints (database image_id, keypoint index)."""
    image_ids = np.asarray(image_ids, np.int64)
    point2D_idxs = np.asarray(point2D_idxs, np.int64)
    out = np.zeros((len(image_ids), 128), np.uint8)
    order = np.argsort(image_ids, kind="stable")
    unique, starts, counts = np.unique(image_ids[order], return_index=True, return_counts=True)
    where = {int(i): order[s : s + c] for i, s, c in zip(unique, starts, counts, strict=True)}
    with connect_readonly(path) as conn:
        tables = _tables(conn)
        _require(path, tables, "descriptors", {"image_id", "rows", "cols", "data"})
        has_type = "type" in tables["descriptors"]
        columns = "image_id, rows, cols, data" + (", type" if has_type else "")
        found: set[int] = set()
        for ids in _batches(sorted(where)):
            marks = ",".join("?" * len(ids))
            sql = f"SELECT {columns} FROM descriptors WHERE image_id IN ({marks})"
            for row in conn.execute(sql, ids):
                image_id = int(row[0])
                if has_type and row[4] != SIFT_TYPE:
                    continue
                table = _blob_to_descriptors(path, image_id, int(row[1]), int(row[2]), row[3])
                rows = where[image_id]
                wanted = point2D_idxs[rows]
                if len(wanted) and (wanted.min() < 0 or wanted.max() >= len(table)):
                    raise InputError(
                        path,
                        f"image_id {image_id} has {len(table)} descriptors, "
                        f"keypoint {int(wanted.max())} was asked for",
                    )
                out[rows] = table[wanted]
                found.add(image_id)
    missing = sorted(set(where) - found)
    if missing:
        raise InputError(path, f"no SIFT descriptors for image_id {missing[0]}")
    return out


def keypoint_counts(path: Path) -> dict[int, int]:
    """image_id -> number of keypoints stored."""
    with connect_readonly(path) as conn:
        _require(path, _tables(conn), "keypoints", {"image_id", "rows"})
        return {int(i): int(r) for i, r in conn.execute("SELECT image_id, rows FROM keypoints")}


def read_keypoints(path: Path, image_ids: set[int]) -> dict[int, np.ndarray]:
    """image_id -> float32 (rows, cols) keypoints: x, y and (cols 4) scale, angle or (6) affine."""
    with connect_readonly(path) as conn:
        return _read_keypoints(conn, path, image_ids)


def _read_keypoints(
    conn: sqlite3.Connection, path: Path, image_ids: set[int]
) -> dict[int, np.ndarray]:
    """read_keypoints on an open connection."""
    out: dict[int, np.ndarray] = {}
    _require(path, _tables(conn), "keypoints", {"image_id", "rows", "cols", "data"})
    for ids in _batches(sorted(image_ids)):
        marks = ",".join("?" * len(ids))
        sql = f"SELECT image_id, rows, cols, data FROM keypoints WHERE image_id IN ({marks})"
        for image_id, rows, cols, blob in conn.execute(sql, ids):
            if not rows or blob is None:
                out[int(image_id)] = np.zeros((0, cols or 2), np.float32)
                continue
            if cols not in (2, 4, 6) or len(blob) != rows * cols * 4:
                raise InputError(
                    path,
                    f"keypoints of image_id {image_id} are not float32 COLMAP keypoints: "
                    f"{rows}x{cols} in {len(blob)} bytes",
                )
            out[int(image_id)] = np.frombuffer(blob, np.float32).reshape(rows, cols)
    return out


def read_image_features(path: Path, image_id: int) -> tuple[np.ndarray | None, np.ndarray | None]:
    """One image's keypoints and SIFT descriptors (None where absent), on one connection."""
    with connect_readonly(path) as conn:
        kp = _read_keypoints(conn, path, {image_id}).get(image_id)
        desc = dict(_iter_descriptors(conn, path, [image_id])).get(image_id)
    return kp, desc


def keypoint_columns(path: Path) -> int:
    """The most columns any non-empty keypoints row has (2: x, y; 4 or 6: with shape), 0 if
    none: one image stored without shapes must not hide the shapes of all the others (each
    image's own rows are checked when it is read)."""
    with connect_readonly(path) as conn:
        if "keypoints" not in _tables(conn):
            return 0
        row = conn.execute("SELECT MAX(cols) FROM keypoints WHERE rows > 0").fetchone()
    return int(row[0]) if row and row[0] is not None else 0
