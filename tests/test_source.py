"""Tests for sfmaudit.source: folders, archives and URLs resolved safely into model paths."""

from __future__ import annotations

import contextlib
import io
import shutil
import socket
import stat
import tarfile
import tempfile
import threading
import time
import zipfile
from collections.abc import Iterator
from functools import partial
from http.server import SimpleHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import pycolmap
import pytest
from conftest import tree_hash

from sfmaudit.errors import InputError
from sfmaudit.source import Limits, find_model_dir, open_source

# ---------------------------------------------------------------- fixtures and helpers


@pytest.fixture(scope="session")
def template(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """One tiny synthetic model written once in binary and once in text form."""
    rec = pycolmap.synthesize_dataset(pycolmap.SyntheticDatasetOptions())
    base = tmp_path_factory.mktemp("template")
    (base / "bin").mkdir()
    (base / "txt").mkdir()
    rec.write(str(base / "bin"))
    rec.write_text(str(base / "txt"))
    return {"bin": base / "bin", "txt": base / "txt"}


@pytest.fixture(autouse=True)
def scratch(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """Point tempfile at a per-test folder so leftovers and escapes are observable."""
    path = tmp_path / "scratch"
    path.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(path))
    return path


def put_model(template: dict[str, Path], dest: Path, fmt: str = "bin") -> Path:
    """Copy the template model of format fmt into dest (created) and return dest."""
    dest.mkdir(parents=True, exist_ok=True)
    for f in template[fmt].iterdir():
        shutil.copy(f, dest / f.name)
    return dest


def make_project(template: dict[str, Path], root: Path) -> Path:
    """A typical COLMAP project: sparse/0 model, database.db and images/."""
    put_model(template, root / "sparse" / "0")
    (root / "database.db").write_bytes(b"SQLite format 3\x00")
    (root / "images").mkdir()
    (root / "images" / "a.jpg").write_bytes(b"\xff\xd8")
    return root


def assert_readable(src_model: Path) -> None:
    """The resolved model folder loads with pycolmap."""
    assert pycolmap.Reconstruction(str(src_model)).num_points3D() > 0


def zip_of(folder: Path, dest: Path, prefix: str = "") -> Path:
    """Zip the contents of folder, optionally under a top-level prefix."""
    with zipfile.ZipFile(dest, "w", zipfile.ZIP_DEFLATED) as zf:
        for p in sorted(folder.rglob("*")):
            zf.write(p, prefix + p.relative_to(folder).as_posix())
    return dest


def tar_of(folder: Path, dest: Path, mode: str = "w", arcname: str = ".") -> Path:
    """Tar the contents of folder under arcname."""
    with tarfile.open(dest, mode) as tf:
        tf.add(folder, arcname=arcname)
    return dest


def hostile_tar(dest: Path, *members: tuple[tarfile.TarInfo, bytes | None]) -> Path:
    """Tar built from hand-made members (data None for non-files)."""
    with tarfile.open(dest, "w") as tf:
        for info, data in members:
            if data is not None:
                info.size = len(data)
            tf.addfile(info, io.BytesIO(data) if data is not None else None)
    return dest


def tinfo(name: str, kind: bytes = tarfile.REGTYPE, linkname: str = "") -> tarfile.TarInfo:
    """TarInfo of a given type."""
    info = tarfile.TarInfo(name)
    info.type = kind
    info.linkname = linkname
    return info


def hostile_zip(dest: Path, *entries: tuple[zipfile.ZipInfo | str, bytes]) -> Path:
    """Zip with entry names kept verbatim (no sanitising by zipfile.write)."""
    with zipfile.ZipFile(dest, "w") as zf:
        for info, data in entries:
            zf.writestr(info, data)
    return dest


# ---------------------------------------------------------------- folders


def test_folder_with_model_at_root(template, tmp_path):
    root = put_model(template, tmp_path / "m")
    with open_source(root) as src:
        assert src.model_dir == root
        assert src.model_format == "bin"
        assert src.origin == str(root)
        assert_readable(src.model_dir)


def test_folder_with_model_in_sparse(template, tmp_path):
    put_model(template, tmp_path / "m" / "sparse")
    assert find_model_dir(tmp_path / "m") == (tmp_path / "m" / "sparse", "bin")


def test_folder_with_model_in_sparse_0(template, tmp_path):
    put_model(template, tmp_path / "m" / "sparse" / "0")
    assert find_model_dir(tmp_path / "m") == (tmp_path / "m" / "sparse" / "0", "bin")


def test_several_submodels_pick_sparse_0(template, tmp_path):
    for n in ("1", "0", "10"):
        put_model(template, tmp_path / "m" / "sparse" / n)
    assert find_model_dir(tmp_path / "m")[0] == tmp_path / "m" / "sparse" / "0"


def test_several_submodels_without_0_pick_lowest_number(template, tmp_path):
    for n in ("10", "2", "3"):
        put_model(template, tmp_path / "m" / "sparse" / n)
    assert find_model_dir(tmp_path / "m")[0] == tmp_path / "m" / "sparse" / "2"


def test_txt_model_found(template, tmp_path):
    root = put_model(template, tmp_path / "m", "txt")
    with open_source(root) as src:
        assert src.model_format == "txt"
        assert_readable(src.model_dir)


def test_bin_preferred_when_both_formats_present(template, tmp_path):
    root = put_model(template, tmp_path / "m", "txt")
    put_model(template, root, "bin")
    assert find_model_dir(root) == (root, "bin")


def test_missing_points3d_names_that_file(template, tmp_path):
    model = put_model(template, tmp_path / "m" / "sparse" / "0")
    (model / "points3D.bin").unlink()
    with pytest.raises(InputError) as err:
        find_model_dir(tmp_path / "m")
    assert err.value.path == str(model / "points3D.bin")
    assert "missing" in err.value.problem


def test_mixed_formats_name_the_missing_file(template, tmp_path):
    model = put_model(template, tmp_path / "m")
    (model / "images.bin").unlink()
    shutil.copy(template["txt"] / "images.txt", model / "images.txt")
    with pytest.raises(InputError, match=r"images\.bin: missing"):
        find_model_dir(model)


def test_not_a_model_folder_says_what_is_missing(tmp_path):
    (tmp_path / "photos").mkdir()
    (tmp_path / "photos" / "x.jpg").write_bytes(b"")
    with pytest.raises(InputError) as err, open_source(tmp_path / "photos"):
        pass
    assert err.value.path == str(tmp_path / "photos")
    assert "not a COLMAP model" in err.value.problem
    assert "cameras.bin/cameras.txt" in err.value.problem
    assert "sparse/0/" in err.value.problem


def test_database_and_images_discovered_beside_root(template, tmp_path):
    root = make_project(template, tmp_path / "proj")
    with open_source(root) as src:
        assert src.model_dir == root / "sparse" / "0"
        assert src.database == root / "database.db"
        assert src.images_dir == root / "images"


def test_no_database_or_images_gives_none(template, tmp_path):
    with open_source(put_model(template, tmp_path / "m")) as src:
        assert src.database is None
        assert src.images_dir is None


def test_given_database_and_images_override_discovery(template, tmp_path):
    root = make_project(template, tmp_path / "proj")
    db = tmp_path / "other.db"
    db.write_bytes(b"")
    photos = tmp_path / "photos"
    photos.mkdir()
    with open_source(root, database=db, images=photos) as src:
        assert (src.database, src.images_dir) == (db, photos)


@pytest.mark.parametrize("which", ["database", "images"])
def test_given_path_that_does_not_exist_is_refused(template, tmp_path, which):
    root = put_model(template, tmp_path / "m")
    with (
        pytest.raises(InputError, match="no such file"),
        open_source(root, **{which: tmp_path / "nope"}),
    ):
        pass


def test_nonexistent_path_is_refused(tmp_path):
    with pytest.raises(InputError) as err, open_source(tmp_path / "nope"):
        pass
    assert str(err.value) == f"{tmp_path / 'nope'}: no such file or directory"


def test_plain_file_that_is_not_an_archive_is_refused(tmp_path):
    f = tmp_path / "points3D.bin"
    f.write_bytes(b"\x00" * 100)
    with pytest.raises(InputError, match="not a folder or a supported archive"), open_source(f):
        pass


def test_unsupported_url_scheme_is_refused():
    with (
        pytest.raises(InputError, match="unsupported URL scheme"),
        open_source("ftp://example.com/m.zip"),
    ):
        pass


# ---------------------------------------------------------------- archives


@pytest.mark.parametrize("prefix", ["", "project/"])
def test_zip_of_model_opens(template, tmp_path, scratch, prefix):
    proj = make_project(template, tmp_path / "proj")
    archive = zip_of(proj, tmp_path / "m.zip", prefix)
    with open_source(archive) as src:
        assert_readable(src.model_dir)
        assert src.origin == str(archive)
        assert src.database is not None and src.database.name == "database.db"
        assert src.images_dir is not None and (src.images_dir / "a.jpg").is_file()
        assert scratch in src.model_dir.parents
    assert list(scratch.iterdir()) == []


@pytest.mark.parametrize(
    "mode,suffix", [("w", ".tar"), ("w:gz", ".tar.gz"), ("w:bz2", ".tbz"), ("w:xz", ".tar.xz")]
)
@pytest.mark.parametrize("arcname", [".", "project"])
def test_tar_of_model_opens(template, tmp_path, scratch, mode, suffix, arcname):
    proj = make_project(template, tmp_path / "proj")
    archive = tar_of(proj, tmp_path / f"m{suffix}", mode, arcname)
    with open_source(archive) as src:
        assert_readable(src.model_dir)
        assert src.model_dir.parts[-2:] == ("sparse", "0")
        assert src.database is not None
    assert list(scratch.iterdir()) == []


def test_archive_type_detected_by_content_not_extension(template, tmp_path):
    model = put_model(template, tmp_path / "m", "txt")
    archive = tar_of(model, tmp_path / "model.zip", "w:gz")
    with open_source(archive) as src:
        assert src.model_format == "txt"


def test_temp_dir_removed_even_when_body_raises(template, tmp_path, scratch):
    archive = zip_of(put_model(template, tmp_path / "m"), tmp_path / "m.zip")
    with pytest.raises(KeyError), open_source(archive):
        assert list(scratch.iterdir())
        raise KeyError("boom")
    assert list(scratch.iterdir()) == []


def test_archive_without_model_is_refused_naming_the_archive(tmp_path, scratch):
    archive = hostile_zip(tmp_path / "x.zip", ("readme.txt", b"hi"))
    with pytest.raises(InputError) as err, open_source(archive):
        pass
    assert err.value.path == str(archive)
    assert "not a COLMAP model" in err.value.problem
    assert list(scratch.iterdir()) == []


def test_archive_with_partial_model_names_missing_member(template, tmp_path):
    model = put_model(template, tmp_path / "m" / "sparse" / "0")
    (model / "cameras.bin").unlink()
    archive = zip_of(tmp_path / "m", tmp_path / "m.zip")
    with (
        pytest.raises(InputError, match=r"sparse/0/cameras\.bin \(in archive\): missing") as err,
        open_source(archive),
    ):
        pass
    assert err.value.path == str(archive)


def test_corrupt_archive_is_refused_without_traceback(template, tmp_path):
    archive = tar_of(put_model(template, tmp_path / "m"), tmp_path / "m.tgz", "w:gz")
    data = archive.read_bytes()
    archive.write_bytes(data[: len(data) // 2])
    with pytest.raises(InputError) as err, open_source(archive):
        pass
    assert err.value.path == str(archive)


def test_in_archive_symlink_is_allowed(template, tmp_path):
    model = put_model(template, tmp_path / "m")
    (model / "photos").mkdir()
    (model / "images").symlink_to("photos")
    with open_source(tar_of(model, tmp_path / "m.tar")) as src:
        assert src.images_dir is not None and src.images_dir.is_symlink()


# ---------------------------------------------------------------- hostile archives


def assert_refused(archive: Path, scratch: Path, member: str, limits: Limits | None = None) -> None:
    """open_source refuses archive naming it and the member, and leaves nothing behind."""
    with pytest.raises(InputError) as err, open_source(archive, limits=limits or Limits()):
        pass
    assert err.value.path == str(archive)
    assert member in err.value.problem
    assert list(scratch.iterdir()) == []


def test_zip_slip_is_refused(tmp_path, scratch):
    archive = hostile_zip(
        tmp_path / "x.zip",
        (zipfile.ZipInfo("../evil"), b"pwned"),
        (zipfile.ZipInfo("ok/../../evil2"), b"pwned"),
    )
    assert_refused(archive, scratch, "../evil")
    assert not (tmp_path / "evil").exists()
    assert not (scratch.parent / "evil").exists()


@pytest.mark.parametrize("name", ["/tmp/sfmaudit-evil", "C:/evil", "..\\evil", "a\\..\\..\\evil"])
def test_zip_absolute_drive_and_backslash_names_are_refused(tmp_path, scratch, name):
    archive = hostile_zip(tmp_path / "x.zip", (zipfile.ZipInfo(name), b"pwned"))
    assert_refused(archive, scratch, name.replace("\\", "\\\\"))
    assert not Path("/tmp/sfmaudit-evil").exists()


def test_zip_symlink_entry_is_refused(tmp_path, scratch):
    info = zipfile.ZipInfo("link")
    info.create_system = 3
    info.external_attr = (stat.S_IFLNK | 0o777) << 16
    archive = hostile_zip(tmp_path / "x.zip", (info, b"/etc"))
    assert_refused(archive, scratch, "link")


def test_zip_member_bigger_than_declared_is_refused(tmp_path, scratch):
    archive = tmp_path / "bomb.zip"
    with zipfile.ZipFile(archive, "w", zipfile.ZIP_DEFLATED) as zf:
        zf.writestr("bomb.bin", b"\x00" * 100_000)
    data = bytearray(archive.read_bytes())
    # Shrink the declared uncompressed size in both the local and the central header.
    local = data.find(b"PK\x03\x04")
    central = data.find(b"PK\x01\x02")
    data[local + 22 : local + 26] = (10).to_bytes(4, "little")
    data[central + 24 : central + 28] = (10).to_bytes(4, "little")
    archive.write_bytes(bytes(data))
    assert_refused(archive, scratch, "bomb.bin")


def test_tar_traversal_and_absolute_names_are_refused(tmp_path, scratch):
    for i, name in enumerate(["../evil", "/tmp/sfmaudit-evil", "a/../../evil"]):
        archive = hostile_tar(tmp_path / f"x{i}.tar", (tinfo(name), b"pwned"))
        assert_refused(archive, scratch, name)
    assert not (tmp_path / "evil").exists()
    assert not Path("/tmp/sfmaudit-evil").exists()


@pytest.mark.parametrize("target", ["/etc", "../..", "../../x", "./../.."])
def test_tar_symlink_pointing_out_is_refused(tmp_path, scratch, target):
    archive = hostile_tar(
        tmp_path / "x.tar",
        (tinfo("sub", tarfile.DIRTYPE), None),
        (tinfo("sub/link", tarfile.SYMTYPE, target), None),
    )
    assert_refused(archive, scratch, "sub/link")


def test_tar_write_through_symlink_is_refused(tmp_path, scratch):
    archive = hostile_tar(
        tmp_path / "x.tar",
        (tinfo("link", tarfile.SYMTYPE, "."), None),
        (tinfo("link/cameras.bin"), b"x"),
    )
    assert_refused(archive, scratch, "link/cameras.bin")


def test_tar_symlink_chain_escape_is_refused(tmp_path, scratch):
    # Lexically 'a/..' is inside, but with a -> . it resolves to the parent of the root.
    archive = hostile_tar(
        tmp_path / "x.tar",
        (tinfo("a", tarfile.SYMTYPE, "."), None),
        (tinfo("b", tarfile.SYMTYPE, "a/.."), None),
    )
    assert_refused(archive, scratch, "goes through another link")


@pytest.mark.parametrize("target", ["../outside", "/etc/passwd", "missing-file"])
def test_tar_hardlink_out_is_refused(tmp_path, scratch, target):
    archive = hostile_tar(tmp_path / "x.tar", (tinfo("hl", tarfile.LNKTYPE, target), None))
    assert_refused(archive, scratch, "hl")


@pytest.mark.parametrize("kind", [tarfile.CHRTYPE, tarfile.BLKTYPE, tarfile.FIFOTYPE])
def test_tar_device_and_fifo_members_are_refused(tmp_path, scratch, kind):
    archive = hostile_tar(tmp_path / "x.tar", (tinfo("dev", kind), None))
    assert_refused(archive, scratch, "dev")


def test_duplicate_member_is_refused(tmp_path, scratch):
    archive = hostile_tar(
        tmp_path / "x.tar", (tinfo("f"), b"1"), (tinfo("f", tarfile.SYMTYPE, "g"), None)
    )
    assert_refused(archive, scratch, "duplicate")


@pytest.mark.parametrize("kind", ["zip", "tar"])
def test_archive_over_size_limit_is_refused(template, tmp_path, scratch, kind):
    model = put_model(template, tmp_path / "m")
    archive = (
        zip_of(model, tmp_path / "m.zip") if kind == "zip" else tar_of(model, tmp_path / "m.tar")
    )
    assert_refused(archive, scratch, "more than 1000 bytes", Limits(max_bytes=1000))


@pytest.mark.parametrize("kind", ["zip", "tar"])
def test_archive_with_too_many_members_is_refused(template, tmp_path, scratch, kind):
    model = put_model(template, tmp_path / "m")
    archive = (
        zip_of(model, tmp_path / "m.zip") if kind == "zip" else tar_of(model, tmp_path / "m.tar")
    )
    assert_refused(archive, scratch, "more than 3 members", Limits(max_members=3))


# ---------------------------------------------------------------- URLs


class _Handler(SimpleHTTPRequestHandler):
    """Serves files plus a few misbehaving endpoints."""

    def do_GET(self) -> None:  # noqa: N802 - name fixed by http.server
        """Dispatch misbehaving endpoints; anything else is a static file."""
        if self.path == "/truncated":
            self._raw(b"x" * 100, length=100_000)
        elif self.path == "/huge-length":
            self._raw(b"", length=10**12)
        elif self.path == "/no-length":
            self._raw(b"x" * 300_000, length=None)
        else:
            super().do_GET()

    def _raw(self, body: bytes, length: int | None) -> None:
        """Send body with a possibly lying Content-Length, then close."""
        self.send_response(200)
        if length is not None:
            self.send_header("Content-Length", str(length))
        self.end_headers()
        with contextlib.suppress(OSError):
            self.wfile.write(body)
        self.close_connection = True

    def log_message(self, *args: object) -> None:
        """Keep test output quiet."""


class _QuietServer(ThreadingHTTPServer):
    """Test server that ignores clients hanging up early."""

    daemon_threads = True

    def handle_error(self, request: object, client_address: object) -> None:
        """Clients that abort on purpose are not errors here."""


@pytest.fixture
def server(tmp_path: Path) -> Iterator[tuple[str, Path]]:
    """(base URL, served folder) of an HTTP server on 127.0.0.1."""
    served = tmp_path / "www"
    served.mkdir()
    httpd = _QuietServer(("127.0.0.1", 0), partial(_Handler, directory=str(served)))
    thread = threading.Thread(target=httpd.serve_forever, args=(0.05,), daemon=True)
    thread.start()
    yield f"http://127.0.0.1:{httpd.server_address[1]}", served
    httpd.shutdown()
    httpd.server_close()


FAST = Limits(timeout_s=5)


def test_url_of_archive_opens_and_cleans_up(template, tmp_path, scratch, server):
    base, served = server
    tar_of(make_project(template, tmp_path / "proj"), served / "m.tar.gz", "w:gz", "proj")
    url = f"{base}/m.tar.gz"
    with open_source(url, limits=FAST, progress=True) as src:
        assert src.origin == url
        assert_readable(src.model_dir)
        assert src.database is not None
    assert list(scratch.iterdir()) == []


def test_truncated_download_is_refused(server, scratch):
    url = f"{server[0]}/truncated"
    with pytest.raises(InputError) as err, open_source(url, limits=FAST):
        pass
    assert str(err.value) == f"{url}: download truncated: got 100 of 100000 bytes"
    assert list(scratch.iterdir()) == []


def test_content_length_over_limit_is_refused(server):
    url = f"{server[0]}/huge-length"
    with (
        pytest.raises(InputError, match="over the 1000 byte limit"),
        open_source(url, limits=Limits(max_bytes=1000, timeout_s=5)),
    ):
        pass


def test_body_without_length_over_limit_is_refused(server, scratch):
    url = f"{server[0]}/no-length"
    with (
        pytest.raises(InputError, match="exceeds the 1000 byte limit") as err,
        open_source(url, limits=Limits(max_bytes=1000, timeout_s=5)),
    ):
        pass
    assert err.value.path == url
    assert list(scratch.iterdir()) == []


def test_http_404_is_refused(server):
    url = f"{server[0]}/nope.zip"
    with pytest.raises(InputError, match="HTTP 404") as err, open_source(url, limits=FAST):
        pass
    assert err.value.path == url


def test_unreachable_port_is_refused_quickly():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    url = f"http://127.0.0.1:{port}/m.zip"
    start = time.monotonic()
    with pytest.raises(InputError, match="download failed") as err, open_source(url, limits=FAST):
        pass
    assert err.value.path == url
    assert time.monotonic() - start < 3


def test_server_that_never_answers_times_out():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        url = f"http://127.0.0.1:{s.getsockname()[1]}/m.zip"
        start = time.monotonic()
        with (
            pytest.raises(InputError, match="timed out") as err,
            open_source(url, limits=Limits(timeout_s=0.3)),
        ):
            pass
    assert err.value.path == url
    assert time.monotonic() - start < 3


def test_url_serving_non_archive_is_refused(server):
    base, served = server
    (served / "page.html").write_text("<html></html>")
    with (
        pytest.raises(InputError, match="not a folder or a supported archive"),
        open_source(f"{base}/page.html", limits=FAST),
    ):
        pass


# ---------------------------------------------------------------- inputs untouched


def test_input_folder_unchanged(template, tmp_path):
    root = make_project(template, tmp_path / "proj")
    before = tree_hash(root)
    with open_source(root) as src:
        assert_readable(src.model_dir)
    assert tree_hash(root) == before


@pytest.mark.parametrize("kind", ["zip", "tar"])
def test_input_archive_and_its_folder_unchanged(template, tmp_path, kind):
    proj = make_project(template, tmp_path / "proj")
    (tmp_path / "in").mkdir()
    archive = (
        zip_of(proj, tmp_path / "in" / "m.zip")
        if kind == "zip"
        else tar_of(proj, tmp_path / "in" / "m.tar.gz", "w:gz")
    )
    before = tree_hash(tmp_path / "in")
    with open_source(archive) as src:
        assert_readable(src.model_dir)
    assert tree_hash(tmp_path / "in") == before
