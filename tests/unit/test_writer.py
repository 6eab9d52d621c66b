"""Output root + scene writer on real local disk, fsspec memory and a real S3 server (moto)."""

from __future__ import annotations

import hashlib
import io
import json
import os
import re
import threading
import time
import uuid
from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest

from pipeline import storage
from pipeline.commits import CommitLog
from pipeline.storage import check_relpath, open_root
from pipeline.writer import (
    POINT_FILES,
    load_scene,
    read_index,
    read_run_json,
    scene_dir,
    write_index_part,
    write_run_json,
    write_scene,
)
from tests.conftest import s3_options

HOSTILE_IDS = [
    "../../etc/passwd",
    "/abs/path",
    "a/b",
    "a_b",  # sanitises like "a/b"
    "a?b",  # and so does this
    "..",
    ".",
    ".hidden",
    "...",
    "C:\\Windows\\system32",
    "s3://other-bucket/key",
    "with space and\ttab\nnewline",
    "图片/猫.jpg",
    "图片/狗.jpg",  # same length as the cat: identical after sanitising
    "é" * 50,
    "x" * 300,
    "x" * 299 + "y",  # differs only past the length cap
    "nul\x00byte",
    "~user/file",
]


# ----------------------------------------------------------------------------- fixtures
@pytest.fixture
def root(any_root):
    """The same Root API on three real backends (tests/conftest.py)."""
    return any_root


def make_scene(image_id: str, n: int = 500, seed: int = 0, h: int = 24, w: int = 32) -> dict:
    rng = np.random.default_rng(seed)
    normal = rng.normal(size=(n, 3)).astype(np.float32)
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    depth = rng.integers(0, 65536, size=(h, w), dtype=np.uint16)
    depth[0, 0], depth[-1, -1] = 0, 65535  # both ends of the uint16 range survive the PNG
    return {
        "image_id": image_id,
        "coord": rng.normal(scale=3.0, size=(n, 3)).astype(np.float32),
        "color": rng.integers(0, 256, size=(n, 3), dtype=np.uint8),
        "normal": normal,
        "segment": rng.integers(-1, 80, size=n, dtype=np.int32),
        "instance": rng.integers(-1, 12, size=n, dtype=np.int32),
        "depth_mm": depth,
        "camera": {
            "K": [[500.0, 0.0, 15.5], [0.0, 500.0, 11.5], [0.0, 0.0, 1.0]],
            "R": np.eye(3).tolist(),
            "t": [0.0, 0.0, 1.6],
            "scale": 1.25,
            "method": "mean_ratio",
            "provenance": {"metric_depth": {"backend": "fake", "model": "none"}},
        },
        "objects": [{"instance": 0, "category": "chair", "bbox_2d": [1, 2, 3, 4], "n_points": 10}],
        "summary": {"dataset": "test", "height_m": 1.6, "ok_gravity": True, "n_instances": 1},
    }


def local_tree(base: Path) -> list[str]:
    """Every file and folder under ``base``, hidden ones included, relative, sorted."""
    out = []
    for folder, dirs, files in os.walk(base):
        for name in dirs + files:
            out.append(os.path.relpath(os.path.join(folder, name), base))
    return sorted(out)


# ----------------------------------------------------------------------------- storage
@pytest.mark.parametrize(
    "bad",
    [
        "",
        "/abs",
        "../x",
        "a/../b",
        "a/..",
        ".",
        "./a",
        "a//b",
        "a/./b",
        "a\\b",
        "C:/x",
        "s3://b/k",
        "~/x",
        "a\x00b",
        "..\\x",
    ],
)
def test_relpaths_that_escape_are_refused(bad, tmp_path):
    r = open_root(tmp_path / "out")
    with pytest.raises(ValueError):
        check_relpath(bad)
    for call in (
        lambda: r.path(bad),
        lambda: r.write_bytes_atomic(bad, b"x"),
        lambda: r.write_if_absent(bad, b"x"),
        lambda: r.read_bytes(bad),
        lambda: r.exists(bad),
    ):
        with pytest.raises(ValueError):
            call()
    assert local_tree(tmp_path) == []  # nothing was created anywhere


def test_relpath_accepts_plain_nested_paths():
    assert check_relpath("scenes/ab/x-0123456789/coord.npy") == "scenes/ab/x-0123456789/coord.npy"
    assert check_relpath("index/") == "index"
    assert check_relpath("a..b/c...d") == "a..b/c...d"  # dots inside a name are harmless


def test_open_root_forms(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    rel = open_root("out")
    assert rel.is_local and rel.fs_root == str(tmp_path / "out")
    url = open_root(f"file://{tmp_path}/out2/")
    assert url.is_local and url.fs_root == str(tmp_path / "out2")
    assert open_root(rel) is rel
    mem = open_root("memory://x/y")
    assert not mem.is_local and mem.path("a", "b.txt").endswith("/x/y/a/b.txt")
    assert open_root("memory://").path("a") == "/a"
    with pytest.raises(ValueError, match="names no bucket"):
        open_root("s3://", {"anon": True})
    with pytest.raises(ValueError):
        open_root("")


def test_a_root_spelled_with_doubled_slashes_or_an_upper_case_scheme_is_the_same_root(s3_endpoint):
    """`s3://bucket//out` wrote its commits where a listing of it never found them again (every
    resume re-planned the whole source as done by another run, `status` said 0 done), and `S3://`
    was 'Protocol not known' (QA)."""
    import s3fs

    from tests.conftest import s3_options

    opts = s3_options(s3_endpoint)
    s3fs.S3FileSystem(**opts).mkdir("doubled")
    spelled = open_root("S3://doubled//out//run", opts)
    assert spelled.url == "s3://doubled/out/run" and spelled.fs_root == "doubled/out/run"
    spelled.write_bytes_atomic("_commits/a.parquet", b"x")
    assert spelled.list("_commits") == ["_commits/a.parquet"]
    assert open_root("s3://doubled/out/run", opts).list("_commits") == ["_commits/a.parquet"]
    assert open_root("memory://m//n").fs_root == "/m/n" and open_root("file:///tmp//x").fs_root == "/tmp/x"
    # Only object-store paths: a chained URL, a query string, http and local paths stay as written (review).
    from pipeline.config import RunConfig, normal_url

    for kept in ("zip://a.json::memory://b/arch.zip", "https://h/x?u=http://y//z", "s3://b/o?x=a//b", "/a//b"):
        assert normal_url(kept) == kept
    cfg = RunConfig.model_validate(
        {
            "source": {"type": "folder", "path": "imgs"},
            "stages": {"intrinsics": {"backend": "default_fov"}, "metric_depth": {"backend": "fake"}},
            "output": "S3://b//out",
        }
    )
    assert cfg.output == "s3://b/out"  # one spelling for the folder source's check and submit's notes too


def test_write_read_list_glob(root):
    assert root.list() == [] and not root.exists("a/b.bin")
    assert root.write_bytes_atomic("a/b.bin", b"one") == 3
    assert root.write_bytes_atomic("a/b.bin", b"two!") == 4  # overwrite, deterministic path
    root.write_bytes_atomic("a/c/d.txt", b"d")
    root.write_bytes_atomic("e.txt", b"e")
    assert root.read_bytes("a/b.bin") == b"two!"
    assert root.exists("a/b.bin") and root.exists("a")
    assert root.list() == ["a/b.bin", "a/c/d.txt", "e.txt"]
    assert root.list("a") == ["a/b.bin", "a/c/d.txt"]
    assert root.list("nothing/here") == []
    assert root.glob("a/*.bin") == ["a/b.bin"]
    assert root.read_many(["e.txt", "a/c/d.txt"]) == {"e.txt": b"e", "a/c/d.txt": b"d"}
    with pytest.raises(FileNotFoundError):
        root.read_bytes("a/missing.bin")


def test_a_streamed_read_keeps_s3fs_s_own_retries(s3_endpoint):
    """A long read (a COCO JSON streamed by `lift3d index`) keeps s3fs's retries, which also retry a block
    whose body broke off mid-read (botocore's do not), on a filesystem of its own; other reads have one
    layer, botocore's (test_a_store_that_never_answers_is_asked_once_per_botocore_attempt)."""
    import s3fs

    bucket = f"lift3d-{uuid.uuid4().hex[:12]}"
    r = open_root(f"s3://{bucket}/x", s3_options(s3_endpoint))
    r.fs.mkdir(bucket)
    r.write_bytes_atomic("big.json", b'{"images": []}')
    with storage.open_url(f"s3://{bucket}/x/big.json", s3_options(s3_endpoint), stream=True) as f:
        assert f.read() == b'{"images": []}' and f.fs.retries == s3fs.S3FileSystem.retries > 1
    with storage.open_url(f"s3://{bucket}/x/big.json", s3_options(s3_endpoint)) as f:
        assert f.read() == b'{"images": []}' and f.fs.retries == 1


def test_the_options_a_store_is_opened_with_stay_as_written(s3_endpoint):
    """botocore rewrote a `config_kwargs.retries` dict in place (`max_attempts: 2` became
    `total_max_attempts: 3, mode: legacy`), and run.json recorded that instead of the user's options (QA)."""
    bucket = f"lift3d-{uuid.uuid4().hex[:12]}"
    opts = {**s3_options(s3_endpoint), "config_kwargs": {"retries": {"max_attempts": 2}}}
    written = json.loads(json.dumps(opts))
    r = open_root(f"s3://{bucket}/x", opts)
    r.fs.mkdir(bucket)
    r.write_bytes_atomic("a.json", b"{}")  # the client exists (botocore read its config) once a call went out
    with storage.open_url(f"s3://{bucket}/x/a.json", opts, stream=True) as f:
        assert f.read() == b"{}"
    assert opts == written


def test_top_names_are_the_roots_first_level_bounded(root):
    assert root.top_names() == []
    for rel in ("b.txt", "a/x.npy", "a/y/z.npy", "c/d.json", ".hidden"):
        root.write_bytes_atomic(rel, b"1")
    assert root.top_names() == [".hidden", "a", "b.txt", "c"]
    assert root.top_names(limit=2) == [".hidden", "a"]


def test_listing_stays_inside_a_root_with_a_sibling_prefix(root):
    # "run" and "run2" share a string prefix; a naive prefix listing would mix them.
    sibling = open_root(root.url + "2", getattr(root.fs, "storage_options", None))
    sibling.write_bytes_atomic("x.txt", b"other run")
    root.write_bytes_atomic("y.txt", b"this run")
    assert root.list() == ["y.txt"]
    assert root.glob("*") == ["y.txt"]
    assert sibling.list() == ["x.txt"]


def test_write_if_absent_first_writer_wins(root):
    assert root.write_if_absent("m/k.parquet", b"first") is True
    assert root.write_if_absent("m/k.parquet", b"second") is False
    assert root.read_bytes("m/k.parquet") == b"first"


def test_s3_uses_a_conditional_put_not_an_exists_check(s3_endpoint, monkeypatch):
    bucket = f"lift3d-{uuid.uuid4().hex[:12]}"
    r = open_root(f"s3://{bucket}/run", s3_options(s3_endpoint))
    r.fs.mkdir(bucket)
    assert r.write_if_absent("k", b"first")
    # If the decision rested on exists(), blinding it would let the second write through.
    monkeypatch.setattr(r.fs, "exists", lambda *a, **k: False)
    assert r.write_if_absent("k", b"second") is False
    assert r.read_bytes("k") == b"first"


def _silent_server():
    """A loopback server that accepts every connection and never answers: (url, connections accepted)."""
    import socket

    listener = socket.create_server(("127.0.0.1", 0))
    accepted = []

    def accept():
        while True:
            try:
                accepted.append(listener.accept()[0])
            except OSError:
                return

    threading.Thread(target=accept, daemon=True).start()
    return f"http://127.0.0.1:{listener.getsockname()[1]}", accepted, listener


def test_a_store_that_never_answers_is_asked_once_per_botocore_attempt(monkeypatch):
    # s3fs repeated each of botocore's timed-out attempts 5 times: `lift3d status` against such an
    # endpoint took ~7 min (5 x 5 read timeouts of 15 s) to say what was wrong.
    from pipeline import sources

    url, accepted, listener = _silent_server()
    monkeypatch.setenv("AWS_MAX_ATTEMPTS", "2")
    opts = {"client_kwargs": {"endpoint_url": url}, "key": "k", "secret": "s", "config_kwargs": {"read_timeout": 0.3}}
    try:
        r = open_root(f"s3://lift3d-silent-{uuid.uuid4().hex[:8]}/run", opts)
        with pytest.raises(Exception) as e:
            r.read_bytes("run.json")
        assert storage.transient_store_error(e.value), e.value  # a run's own retries still take it
        assert len(accepted) == 2, len(accepted)  # botocore's 2 attempts, each once
        # A source's images and an index's files are read through the same single layer (new
        # instances: fsspec would hand back the root's own).
        fresh = {**opts, "skip_instance_cache": True}
        assert sources._fs_path("s3://b/a.jpg", fresh)[0].retries == 1
        assert storage.store_fs("s3://b/a.json", fresh)[0].retries == 1
    finally:
        listener.close()
        for c in accepted:
            c.close()


def test_a_root_in_a_bucket_that_is_not_there_says_so(s3_endpoint):
    from pipeline.writer import no_run_json

    gone = open_root(f"s3://lift3d-none-{uuid.uuid4().hex[:8]}/x", s3_options(s3_endpoint))
    assert "no such bucket 'lift3d-none-" in no_run_json(gone)  # QA: "holds no lift3d run (no run.json)"
    bucket = f"lift3d-{uuid.uuid4().hex[:12]}"
    there = open_root(f"s3://{bucket}/x", s3_options(s3_endpoint))
    there.fs.mkdir(bucket)
    assert no_run_json(there).endswith("holds no lift3d run (no run.json)")


def test_write_if_absent_race_local_exactly_one_wins(tmp_path):
    r = open_root(tmp_path / "out")
    n_threads, n_trials = 8, 40
    for trial in range(n_trials):
        results: dict[int, bool] = {}
        barrier = threading.Barrier(n_threads)

        def contend(i: int, trial=trial, results=results, barrier=barrier) -> None:
            barrier.wait()
            results[i] = r.write_if_absent(f"_commits/{trial}.parquet", f"writer {i}".encode() * 1000)

        threads = [threading.Thread(target=contend, args=(i,)) for i in range(n_threads)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        winners = [i for i, won in results.items() if won]
        assert len(winners) == 1, (trial, results)
        # The file is the winner's bytes, complete.
        assert r.read_bytes(f"_commits/{trial}.parquet") == f"writer {winners[0]}".encode() * 1000
    assert local_tree(tmp_path / "out" / "_commits") == sorted(f"{t}.parquet" for t in range(n_trials))


def test_atomic_write_leaves_no_temp_files_and_old_content_on_failure(tmp_path, monkeypatch):
    r = open_root(tmp_path / "out")
    r.write_bytes_atomic("d/f.bin", b"old")
    r.write_if_absent("d/g.bin", b"g")
    assert local_tree(tmp_path / "out") == ["d", "d/f.bin", "d/g.bin"]  # no .tmp left behind

    def broken_fsync(fd):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(storage.os, "fsync", broken_fsync)
    with pytest.raises(OSError, match="No space"):
        r.write_bytes_atomic("d/f.bin", b"new" * 10_000)
    with pytest.raises(OSError, match="No space"):
        r.write_if_absent("d/h.bin", b"h")
    assert r.read_bytes("d/f.bin") == b"old"  # a failed write never leaves a prefix
    assert local_tree(tmp_path / "out") == ["d", "d/f.bin", "d/g.bin"]


def test_a_scene_s_files_are_all_fsynced_before_any_is_renamed(tmp_path, monkeypatch):
    # write_many_atomic writes every temp file, then fsyncs each, then renames them (the disk's round
    # trips overlap): a failure before the renames leaves every old file and no temp file.
    r = open_root(tmp_path / "out")
    old = {f"d/{n}.bin": n.encode() for n in "abc"}
    r.write_many_atomic(old)
    real_fsync, calls = os.fsync, []

    def fsync_fails_second(fd):
        calls.append(fd)
        if len(calls) == 2:
            raise OSError(5, "Input/output error")
        real_fsync(fd)

    monkeypatch.setattr(storage.os, "fsync", fsync_fails_second)
    with pytest.raises(OSError, match="Input/output"):
        r.write_many_atomic({rel: b"new" * 30_000 for rel in old})
    assert {rel: r.read_bytes(rel) for rel in old} == old
    assert local_tree(tmp_path / "out") == ["d", "d/a.bin", "d/b.bin", "d/c.bin"]

    class Broken:  # a blob that fails while its bytes are written (the second file of three)
        def __len__(self):
            return 3

        def chunks(self):
            raise OSError(28, "No space left on device")

    monkeypatch.setattr(storage.os, "fsync", real_fsync)
    with pytest.raises(OSError, match="No space"):
        r.write_many_atomic({"d/a.bin": b"new", "d/b.bin": Broken(), "d/c.bin": b"new"})
    assert {rel: r.read_bytes(rel) for rel in old} == old
    assert local_tree(tmp_path / "out") == ["d", "d/a.bin", "d/b.bin", "d/c.bin"]
    new = {rel: rel.encode() * 1000 for rel in old}
    assert r.write_many_atomic(new) == sum(map(len, new.values()))
    assert {rel: r.read_bytes(rel) for rel in old} == new


def test_local_files_get_normal_permissions(tmp_path):
    r = open_root(tmp_path / "out")
    r.write_bytes_atomic("f", b"x")
    r.write_if_absent("g", b"x")
    want = 0o666 & ~storage._umask()
    assert (tmp_path / "out" / "f").stat().st_mode & 0o777 == want  # not mkstemp's 0600
    assert (tmp_path / "out" / "g").stat().st_mode & 0o777 == want


def _cached_fraction(path: Path) -> float:
    """The fraction of path's pages in the page cache (mincore over a read-only map, no page touched)."""
    import ctypes
    import mmap

    size = path.stat().st_size
    libc = ctypes.CDLL(None, use_errno=True)
    libc.mmap.restype = ctypes.c_void_p
    libc.mmap.argtypes = [ctypes.c_void_p, ctypes.c_size_t, ctypes.c_int, ctypes.c_int, ctypes.c_int, ctypes.c_long]
    libc.munmap.argtypes = [ctypes.c_void_p, ctypes.c_size_t]
    libc.mincore.argtypes = [ctypes.c_void_p, ctypes.c_size_t, ctypes.c_char_p]
    pages = -(-size // mmap.PAGESIZE)
    vec = ctypes.create_string_buffer(pages)
    with open(path, "rb") as fh:
        addr = libc.mmap(None, size, mmap.PROT_READ, mmap.MAP_SHARED, fh.fileno(), 0)
        assert addr not in (None, ctypes.c_void_p(-1).value), os.strerror(ctypes.get_errno())
        try:
            assert libc.mincore(addr, size, vec) == 0, os.strerror(ctypes.get_errno())
        finally:
            libc.munmap(addr, size)
    return sum(b & 1 for b in vec.raw) / pages


def test_large_local_files_leave_the_page_cache_once_fsynced(tmp_path, monkeypatch):
    # A run never reads its scene arrays back: kept cached they would grow the page cache by ~10 MB
    # an image (storage._sync_and_close). Small files (JSON, markers) stay cached.
    if not hasattr(os, "posix_fadvise"):
        pytest.skip("no posix_fadvise on this platform")
    data = np.random.default_rng(0).integers(0, 256, 4 << 20, dtype=np.uint8).tobytes()
    r = open_root(tmp_path / "out")
    monkeypatch.setenv("LIFT3D_KEEP_PAGE_CACHE", "1")  # the switch: the same write, its pages kept
    r.write_bytes_atomic("kept.bin", data)
    kept = _cached_fraction(tmp_path / "out" / "kept.bin")
    with open(tmp_path / "out" / "kept.bin", "rb") as fh:  # does this filesystem drop pages at all?
        os.posix_fadvise(fh.fileno(), 0, 0, os.POSIX_FADV_DONTNEED)
    if kept < 0.9 or _cached_fraction(tmp_path / "out" / "kept.bin") > 0.1:
        pytest.skip("this filesystem does not keep written pages cached, or ignores DONTNEED (tmpfs)")
    monkeypatch.delenv("LIFT3D_KEEP_PAGE_CACHE")
    r.write_bytes_atomic("big.bin", data)
    assert r.write_if_absent("big2.bin", data)
    r.write_bytes_atomic("small.json", b"{}" * 100)
    assert _cached_fraction(tmp_path / "out" / "big.bin") < 0.1
    assert _cached_fraction(tmp_path / "out" / "big2.bin") < 0.1
    assert _cached_fraction(tmp_path / "out" / "small.json") == 1.0
    assert r.read_bytes("big.bin") == data == r.read_bytes("big2.bin")  # dropped from the cache, not lost


# ----------------------------------------------------------------------------- scene paths
def test_scene_dir_is_safe_and_distinct_for_hostile_ids():
    dirs = [scene_dir(i) for i in HOSTILE_IDS]
    pattern = re.compile(r"scenes/[0-9a-f]{2}/[A-Za-z0-9_][A-Za-z0-9._-]{0,95}-[0-9a-f]{20}")
    for image_id, d in zip(HOSTILE_IDS, dirs, strict=True):
        assert pattern.fullmatch(d), d
        assert check_relpath(d) == d  # no '..', '.', empty, absolute or backslash parts
        digest = hashlib.sha1(image_id.encode("utf-8")).hexdigest()
        assert d.split("/")[1] == digest[:2] and d.endswith("-" + digest[:20])
        assert scene_dir(image_id) == d  # deterministic
    assert len(set(dirs)) == len(dirs)
    # Sanitising alone would merge these; the hash suffix keeps them apart.
    assert scene_dir("a/b").rsplit("-", 1)[0].endswith("a_b")
    assert scene_dir("a_b").rsplit("-", 1)[0].endswith("a_b")
    assert len(scene_dir("x" * 300).split("/")[-1]) == 96 + 21
    # Ids that sanitise alike and whose sha1s share their first 10 hex shared a folder (QA): one scene overwrote
    # the other. Their 20-hex names differ.
    a, b = "dataset/" + "p" * 100 + "/img_34850.jpg", "dataset/" + "p" * 100 + "/img_321135.jpg"
    assert hashlib.sha1(a.encode()).hexdigest()[:10] == hashlib.sha1(b.encode()).hexdigest()[:10]
    assert scene_dir(a) != scene_dir(b)
    assert scene_dir("-rf").split("/")[-1].startswith("_rf-")  # no name a shell reads as an option (QA)
    assert scene_dir("coco/000000139.jpg").startswith("scenes/") and "coco_000000139.jpg-" in scene_dir(
        "coco/000000139.jpg"
    )


@pytest.mark.parametrize("bad", ["", None, 7, b"bytes"])
def test_scene_dir_refuses_non_text_ids(bad):
    with pytest.raises(ValueError):
        scene_dir(bad)


# ----------------------------------------------------------------------------- scenes
def test_a_scene_s_depth_png_reads_back_whichever_decoder_takes_it(root):
    """load_scene reads depth.png through operators/stages/png.py; a file that decoder leaves (written
    by another tool, a text chunk) comes through OpenCV, and a damaged one is refused in a line."""
    import zlib

    scene = make_scene("coco/000000140.jpg")
    write_scene(root, scene)
    path = f"{scene_dir(scene['image_id'])}/depth.png"
    ours = root.read_bytes(path)
    text = b"tEXt" + b"Software\x00other"
    chunk = len(text[4:]).to_bytes(4, "big") + text + zlib.crc32(text).to_bytes(4, "big")
    with_text = ours[:33] + chunk + ours[33:]  # after the signature and IHDR
    root.write_bytes_atomic(path, with_text)
    np.testing.assert_array_equal(load_scene(root, scene["image_id"])["depth_mm"], scene["depth_mm"])
    root.write_bytes_atomic(path, ours[:60])
    with pytest.raises(ValueError, match="depth.png is not a readable PNG"):
        load_scene(root, scene["image_id"])


def test_scene_round_trip_exact(root):
    scene = make_scene("coco/000000139.jpg")
    row = write_scene(root, scene)
    folder = scene_dir(scene["image_id"])
    names = sorted(p.rsplit("/", 1)[1] for p in root.list(folder))
    assert names == sorted([f"{n}.npy" for n in POINT_FILES] + ["depth.png", "camera.json", "objects.json"])
    back = load_scene(root, scene["image_id"])
    for name, (dtype, _) in POINT_FILES.items():
        assert back[name].dtype == dtype
        np.testing.assert_array_equal(back[name], scene[name])
    assert back["depth_mm"].dtype == np.uint16
    np.testing.assert_array_equal(back["depth_mm"], scene["depth_mm"])
    assert back["camera"] == scene["camera"]
    assert back["objects"] == scene["objects"]
    # camera.json names its image, so a scene folder is self-describing.
    assert json.loads(root.read_bytes(f"{folder}/camera.json"))["image_id"] == scene["image_id"]
    sizes = sum(len(b) for b in root.read_many(root.list(folder)).values())
    assert row == {
        "image_id": scene["image_id"],
        "scene_dir": folder,
        "n_points": 500,
        "n_objects": 1,
        "bytes_written": sizes,
        **scene["summary"],
    }


def test_pointcept_reads_the_npy_files_as_plain_arrays(tmp_path):
    r = open_root(tmp_path / "out")
    scene = make_scene("img", n=7)
    write_scene(r, scene)
    folder = tmp_path / "out" / scene_dir("img")
    # What Pointcept's DefaultDataset does: np.load each asset by name, no pickle.
    data = {n: np.load(folder / f"{n}.npy", allow_pickle=False) for n in POINT_FILES}
    assert data["coord"].shape == (7, 3) and data["coord"].dtype == np.float32
    assert data["color"].dtype == np.uint8 and data["segment"].dtype == np.int32
    assert int(data["segment"].min()) >= -1 and int(data["instance"].min()) >= -1


def test_hostile_ids_write_nothing_outside_the_root(tmp_path):
    base = tmp_path / "sandbox"
    r = open_root(base / "out")
    for k, image_id in enumerate(HOSTILE_IDS):
        write_scene(r, make_scene(image_id, n=5, seed=k, h=3, w=4))
    tree = local_tree(base)
    assert all(p == "out" or p.startswith("out/scenes") for p in tree), tree
    assert not any(p.startswith("..") or "/." in p for p in tree)  # no hidden or temp files
    n_scene_dirs = len({p.split("/")[3] for p in tree if p.count("/") >= 3})
    assert n_scene_dirs == len(HOSTILE_IDS)
    for k, image_id in enumerate(HOSTILE_IDS):
        back = load_scene(r, image_id)
        np.testing.assert_array_equal(back["coord"], make_scene(image_id, n=5, seed=k, h=3, w=4)["coord"])


def test_unicode_and_numpy_values_in_json(root):
    scene = make_scene("ünï/cødé 1.jpg", n=3)
    K = np.array([[1.5, 0, 1], [0, 1.5, 1], [0, 0, 1]], np.float32)
    scene["camera"] = {"K": K, "scale": np.float64(2.0), "note": "ok — ✓"}
    scene["objects"] = [{"category": "椅子", "n_points": np.int64(3)}]
    write_scene(root, scene)
    back = load_scene(root, scene["image_id"])
    assert back["camera"] == {"K": [[1.5, 0, 1], [0, 1.5, 1], [0, 0, 1]], "scale": 2.0, "note": "ok — ✓"}
    assert back["objects"] == [{"category": "椅子", "n_points": 3}]


def test_lossless_casts_are_accepted():
    scene = make_scene("cast", n=4)
    scene["segment"] = scene["segment"].astype(np.int16)
    scene["coord"] = scene["coord"].astype(np.float16)
    r = open_root(f"memory://lift3d-test-{uuid.uuid4().hex}")
    write_scene(r, scene)
    back = load_scene(r, "cast")
    assert back["segment"].dtype == np.int32 and back["coord"].dtype == np.float32
    np.testing.assert_array_equal(back["segment"], scene["segment"])
    np.testing.assert_array_equal(back["coord"], scene["coord"].astype(np.float32))


@pytest.mark.parametrize(
    "mutate, message",
    [
        (lambda s: s.update(coord=s["coord"].astype(np.float64)), "coord.*float64"),
        (lambda s: s.update(segment=s["segment"].astype(np.int64)), "segment.*int64"),
        (lambda s: s.update(color=s["color"][:, :2]), r"color.*shape"),
        (lambda s: s.update(normal=s["normal"][:-1]), "normal.*points"),
        (lambda s: s["coord"].__setitem__((0, 0), np.nan), "coord.*non-finite"),
        (lambda s: s.update(depth_mm=s["depth_mm"].astype(np.float32)), "depth_mm.*uint16"),
        (lambda s: s.update(depth_mm=np.zeros((0, 4), np.uint16)), "depth_mm"),
        (lambda s: s.pop("instance"), "missing 'instance'"),
        (lambda s: s["camera"].update(scale=float("nan")), "camera.*JSON"),
        (lambda s: s["camera"].update(image_id="someone else"), "image_id"),
        (lambda s: s["objects"].append({"blob": object()}), "objects.*JSON"),
        (lambda s: s["summary"].update(n_points=3), "reserved"),
        (lambda s: s["summary"].update(nested={"a": 1}), "flat scalar"),
        (lambda s: s.update(image_id=""), "empty"),
    ],
)
def test_contract_violations_raise_and_write_nothing(mutate, message, tmp_path):
    r = open_root(tmp_path / "out")
    scene = make_scene("bad", n=6)
    mutate(scene)
    with pytest.raises(ValueError, match=message):
        write_scene(r, scene)
    assert local_tree(tmp_path) == []


def test_load_scene_detects_a_folder_of_another_image(tmp_path):
    r = open_root(tmp_path / "out")
    write_scene(r, make_scene("mine", n=3))
    folder = scene_dir("mine")
    cam = json.loads(r.read_bytes(f"{folder}/camera.json"))
    cam["image_id"] = "theirs"
    r.write_bytes_atomic(f"{folder}/camera.json", json.dumps(cam).encode())
    with pytest.raises(ValueError, match="theirs"):
        load_scene(r, "mine")
    with pytest.raises(FileNotFoundError):
        load_scene(r, "never written")


def test_rewrite_overwrites_in_place(tmp_path):
    r = open_root(tmp_path / "out")
    write_scene(r, make_scene("again", n=10, seed=1))
    before = local_tree(tmp_path / "out")
    write_scene(r, make_scene("again", n=20, seed=2))
    assert local_tree(tmp_path / "out") == before  # same files, no duplicates
    assert load_scene(r, "again")["coord"].shape == (20, 3)


# ----------------------------------------------------------------------------- index
def test_index_parts_only_committed_ones_are_read(root):
    rows_a = [write_scene(root, make_scene(f"a{i}", n=4, seed=i)) for i in range(3)]
    rows_b = [write_scene(root, make_scene(f"b{i}", n=4, seed=i)) for i in range(2)]
    rows_b[0]["extra_metric"] = 0.5  # parts may carry different summary columns
    assert write_index_part(root, rows_a, "keyA") == "index/part-keyA.parquet"
    write_index_part(root, rows_b, "keyB")
    assert write_index_part(root, [], "keyC") is None and not root.exists("index/part-keyC.parquet")
    log = CommitLog(root)
    log.commit("keyA", [{"image_id": r["image_id"], "status": "ok"} for r in rows_a])
    committed = read_index(root)
    assert sorted(committed.column("image_id").to_pylist()) == ["a0", "a1", "a2"]
    assert committed.column("n_points").to_pylist() == [4, 4, 4]
    everything = read_index(root, committed_only=False)
    assert everything.num_rows == 5
    extra = dict(
        zip(
            everything.column("image_id").to_pylist(),
            everything.column("extra_metric").to_pylist(),
            strict=True,
        )
    )
    assert extra["b0"] == 0.5 and extra["a0"] is None
    with pytest.raises(ValueError):
        write_index_part(root, rows_a, "../escape")


def test_compacting_the_index_keeps_its_rows_and_leaves_uncommitted_parts(root):
    from pipeline.writer import compact_index

    log = CommitLog(root)
    for k in range(4):
        rows = [write_scene(root, make_scene(f"s{k}-{i}", n=4, seed=i)) for i in range(2)]
        if k == 1:
            rows[0]["extra_metric"] = 0.5
        write_index_part(root, rows, f"key{k}")
        if k < 3:  # key3: a task killed before its marker
            log.commit(f"key{k}", [{"image_id": r["image_id"], "status": "ok"} for r in rows])
    before = read_index(root).sort_by("image_id")
    out = compact_index(root)
    assert out["files_in"] == 3 and out["rows"] == 6
    assert sorted(root.list("index")) == sorted([out["compacted"], "index/part-key3.parquet"])
    after = read_index(root).sort_by("image_id")
    assert after.to_pylist() == before.to_pylist()
    # Killed after writing the compacted file, before removing its inputs: one row per image still.
    rows = [write_scene(root, make_scene("late", n=4, seed=9))]
    write_index_part(root, rows, "key4")
    log.commit("key4", [{"image_id": "late", "status": "ok"}])
    copy = out["compacted"].replace("compacted-", "compacted-0")
    root.write_bytes_atomic(copy, root.read_bytes(out["compacted"]))
    assert read_index(root).num_rows == 7
    second = compact_index(root)  # folds both compacted files and the new part, not key3
    assert second["files_in"] == 3 and second["rows"] == 7
    assert sorted(root.list("index")) == sorted([second["compacted"], "index/part-key3.parquet"])
    assert read_index(root, committed_only=False).num_rows == 9


def test_index_part_rejects_mixed_column_types(tmp_path):
    r = open_root(tmp_path / "out")
    with pytest.raises(ValueError, match="'x' mixes types"):
        write_index_part(r, [{"image_id": "a", "x": 1}, {"image_id": "b", "x": "one"}], "k")


def test_read_index_of_an_empty_root(tmp_path):
    t = read_index(open_root(tmp_path / "out"))
    assert t.num_rows == 0 and "image_id" in t.column_names and isinstance(t, pa.Table)


# ----------------------------------------------------------------------------- run.json
def test_run_json_is_created_once(root):
    assert read_run_json(root) is None
    first = write_run_json(root, {"stages": {"metric_depth": "fake"}}, "hash-1", {"lift3d": "0.1.0"})
    assert first["config_hash"] == "hash-1" and first["config"] == {"stages": {"metric_depth": "fake"}}
    assert first["versions"] == {"lift3d": "0.1.0"} and "created_at" in first
    second = write_run_json(root, {"stages": {}}, "hash-2", {"lift3d": "0.2.0"})
    assert second == first  # what is there wins; the caller compares hashes
    assert read_run_json(root) == first


def test_run_json_not_ours_is_an_error(tmp_path):
    r = open_root(tmp_path / "out")
    r.write_bytes_atomic("run.json", b"{not json")
    with pytest.raises(ValueError, match="not valid JSON"):
        read_run_json(r)
    r.write_bytes_atomic("run.json", b"[]")
    with pytest.raises(ValueError, match="config_hash"):
        read_run_json(r)
    with pytest.raises(ValueError, match="strict JSON"):
        write_run_json(open_root(tmp_path / "o2"), {"x": float("inf")}, "h", {})


@pytest.mark.parametrize(
    "arr",
    [
        np.arange(12, dtype=np.float32).reshape(4, 3),
        np.zeros((0, 3), np.float32),
        np.array([1, -1, 7], np.int32),
        np.arange(24, dtype=np.uint8).reshape(8, 3),
        np.asfortranarray(np.ones((5, 3), np.float64)),
    ],
)
def test_npy_blob_is_byte_for_byte_np_save(arr, tmp_path):
    from pipeline.writer import NpyBlob

    buf = io.BytesIO()
    np.save(buf, np.ascontiguousarray(arr), allow_pickle=False)
    blob = NpyBlob(arr)
    assert bytes(blob) == buf.getvalue() and len(blob) == len(buf.getvalue())
    assert b"".join(bytes(c) for c in blob.chunks()) == buf.getvalue()
    root = open_root(str(tmp_path))
    assert root.write_bytes_atomic("a/x.npy", blob) == len(blob)
    assert (tmp_path / "a" / "x.npy").read_bytes() == buf.getvalue()


def test_a_scene_file_that_is_no_npy_array_is_named(root):
    """A coord.npy overwritten with other bytes, or cut short: export listed it with numpy's
    'This file contains pickled (object) data. If you trust the file you can load it unsafely'
    (QA), advice that does not fit a broken scene file. The error names the file."""
    scene = make_scene("coco/broken.jpg")
    write_scene(root, scene)
    folder = scene_dir(scene["image_id"])
    root.write_bytes_atomic(f"{folder}/coord.npy", b"junk\n")
    with pytest.raises(ValueError, match=r"coord\.npy is not a readable \.npy array \(no \.npy header\)$"):
        load_scene(root, scene["image_id"])
    good = io.BytesIO()
    np.save(good, scene["coord"])
    root.write_bytes_atomic(f"{folder}/coord.npy", good.getvalue()[:-40])  # truncated
    with pytest.raises(ValueError, match=r"coord\.npy is not a readable \.npy array \("):
        load_scene(root, scene["image_id"])


def test_stale_temps_are_those_of_dead_writers_or_old_never_a_live_run_s(tmp_path):
    """A scene's rewrite clears the temp files a killed writer left, but not those of another run
    writing the same scene at this moment (a job submitted twice): deleting them failed its rename
    (`write: unexpected FileNotFoundError: ... .coord.npy.<rand>.tmp -> .../coord.npy`). Temps are
    tagged with their host and pid; a dead pid of this host's, or an age past STALE_TEMP_S, is stale."""
    import subprocess
    import sys

    root = open_root(str(tmp_path))
    folder = tmp_path / "scenes" / "d" / "a"
    folder.mkdir(parents=True)
    root.write_bytes_atomic("scenes/d/a/coord.npy", b"x")
    assert [p.name for p in folder.iterdir()] == ["coord.npy"]  # the writer's own temp is renamed away
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    host = storage._host_tag()
    names = {
        "dead": f".coord.npy.{host}-{int(dead.stdout)}-abc.tmp",  # a killed writer of this host
        "live": f".coord.npy.{host}-{os.getppid()}-abc.tmp",  # a running process's
        "mine": f".coord.npy.{host}-{os.getpid()}-abc.tmp",
        "other_host": f".coord.npy.0000ffff-{int(dead.stdout)}-abc.tmp",  # pid unknowable there
        "untagged": ".coord.npy.k2j3h4.tmp",  # an older lift3d's
        "old_live": f".normal.npy.{host}-{os.getppid()}-abc.tmp",
        "old_untagged": ".normal.npy.zz.tmp",
    }
    for key, name in names.items():
        (folder / name).write_bytes(b"half")
        if key.startswith("old_"):
            old = time.time() - storage.STALE_TEMP_S - 5
            os.utime(folder / name, (old, old))
    assert root.remove_stale_temps("scenes/d/a") == 3
    left = {p.name for p in folder.iterdir()}
    assert left == {"coord.npy", *(names[k] for k in ("live", "mine", "other_host", "untagged"))}


def test_a_scene_of_an_older_root_is_found_by_its_10_hex_name(tmp_path):
    """Roots written before 20-hex folder names keep their scenes where they are: load_scene finds one by
    the older name, or where the index says it is."""
    from pipeline.writer import _scene_dir

    root = open_root(tmp_path / "out")
    scene = make_scene("old/1")
    write_scene(root, scene)
    new, old = scene_dir("old/1"), _scene_dir("old/1", 10)
    os.makedirs(os.path.dirname(root.path(old)), exist_ok=True)
    os.rename(root.path(new), root.path(old))
    assert load_scene(root, "old/1")["depth_mm"].shape == scene["depth_mm"].shape
    assert load_scene(root, "old/1", old)["camera"] == load_scene(root, "old/1")["camera"]
    with pytest.raises(FileNotFoundError):
        load_scene(root, "old/2")
