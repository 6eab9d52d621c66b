"""One output root on any fsspec filesystem: local disk, ``file://``, ``memory://``, ``s3://``.

Everything the writer and the commit log put under a run's root goes through :class:`Root`, so
the two guarantees resume depends on live in one place:

- ``write_bytes_atomic``: a reader sees either the old file or the complete new one, never a
  prefix. Local disk: a temp file in the same folder, fsync, ``os.replace`` (``write_many_atomic``
  writes all its temp files before the first fsync, so their writeback overlaps, and files of
  64 KiB or more then leave the page cache: a run never reads its scenes back). Object stores: one
  PUT (S3 makes an object visible only once its upload completes, multipart included).
- ``write_if_absent``: of several writers racing for one path, exactly one creates it and the
  others learn they lost. Local disk: the data goes to a temp file first, then ``os.link`` to
  the final name, which fails if the name exists (atomic on POSIX filesystems). Object stores:
  a conditional PUT (``If-None-Match: *``, fsspec's ``mode="create"``) where the filesystem
  offers one — s3fs does, and AWS S3, MinIO and moto honour it. A filesystem without it gets a
  best-effort exists-check then PUT, which two concurrent writers can both pass; a server that
  silently ignores the header behaves the same way.

Object-store calls (everything but local disk) are retried while the store is unreachable or busy
(connection refused or reset, timeouts, 500/503 SlowDown), with backoff, for up to ``retry_s``
seconds: a run's roots (``ray.storage_retry_s``, 300 s) once it has started, so that a store
restarting or a network blip mid-run no longer ends a days-long job. Below that, botocore's own
retries (5 attempts by default; ``AWS_MAX_ATTEMPTS`` or ``~/.aws/config`` set them) are the client's only
layer: s3fs's, which repeated each of botocore's timed-out attempts 5 times, are off (``store_fs``), so
an endpoint that accepts connections and never answers fails a call after ~80 s (5 × s3fs's 15 s read
timeout), not ~7 min; a long streamed read (``open_url(stream=True)``) keeps them, for blocks whose
body breaks off mid-read, which botocore does not retry. Missing files, refused credentials and the like are not
retried, and a root opened without ``retry_s`` (a command's, a run's start) is not either: a
mistyped endpoint fails at once.

Paths handed to a Root are relative, ``/``-separated, and may not escape it: absolute paths,
``..``/``.``/empty components, backslashes and NUL are refused with ``ValueError``.
"""

from __future__ import annotations

import copy
import errno
import functools
import hashlib
import inspect
import os
import re
import socket
import sys
import tempfile
import time
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import fsspec
from fsspec.implementations.local import LocalFileSystem
from fsspec.implementations.memory import MemoryFileSystem

from pipeline.config import normal_url

__all__ = [
    "Root",
    "open_root",
    "store_fs",
    "open_url",
    "one_retry_layer",
    "check_relpath",
    "call_with_retries",
    "transient_store_error",
]

_RETRY_FIRST_S, _RETRY_MAX_S = 1.0, 30.0  # backoff: 1, 2, 4, ... 30, 30 s between attempts
# errno values s3fs and the OS give a store that is busy or gone: 503 SlowDown/ServiceUnavailable
# (EBUSY), 500 InternalError (EREMOTEIO), and connections refused, reset or timed out.
_TRANSIENT_ERRNOS = {
    errno.EBUSY, errno.EREMOTEIO, errno.ETIMEDOUT, errno.ECONNRESET, errno.ECONNREFUSED, errno.ECONNABORTED,
    errno.EAGAIN, errno.EPIPE, errno.ENETUNREACH, errno.EHOSTUNREACH,
}  # fmt: skip
_TRANSIENT_NAMES = {
    "ConnectionError",  # botocore's: EndpointConnectionError, ConnectTimeoutError, ConnectionClosedError
    "HTTPClientError",  # botocore's: ReadTimeoutError, ...
    "ClientConnectionError",  # aiohttp's (gcsfs, adlfs, http): refused, reset, server disconnected
    "ClientPayloadError",
    "ServerTimeoutError",
    "FSTimeoutError",  # fsspec's
    "IncompleteRead",  # a body that broke off mid-read: http.client's, urllib3's
    "IncompleteReadError",  # botocore's
    "ResponseStreamingError",  # botocore's
}


def call_with_retries(fn, where: str, retry_s: float):
    """fn(), retried with backoff (1, 2, 4, ... 30 s) while it fails for a transient reason
    (transient_store_error), for up to retry_s seconds in all; each retry says so on stderr (a Ray
    worker's stderr goes to its log under Ray's session folder). The last failure is raised as it came."""
    if retry_s <= 0:
        return fn()
    deadline = time.monotonic() + retry_s
    delay = _RETRY_FIRST_S
    while True:
        try:
            return fn()
        except Exception as e:
            left = deadline - time.monotonic()
            if not transient_store_error(e) or left <= 0:
                raise
            wait = min(delay, left)
            first = (str(e).strip().splitlines() or [""])[0][:200]
            print(
                f"object store {where}: {type(e).__name__}: {first}; retrying in {wait:.0f} s "
                f"(for {left:.0f} s more: ray.storage_retry_s)",
                file=sys.stderr,
                flush=True,
            )
            time.sleep(wait)
            delay = min(delay * 2, _RETRY_MAX_S)


def _protocols(fs) -> tuple[str, ...]:
    return tuple(fs.protocol) if isinstance(fs.protocol, tuple | list) else (fs.protocol,)


def _last_name(path: str) -> str:
    """The last component of a /-separated path (a trailing / ignored)."""
    return path.rstrip("/").rpartition("/")[2]


def one_retry_layer(fs):
    """fs, with s3fs's own retries of a failed request off (botocore's stay, as the user set them): each
    of s3fs's 5 attempts made botocore's 5, so a store that accepts connections and never answers held
    a call ~7 min (25 read timeouts of 15 s) before `lift3d status` could say so. Other filesystems pass
    through. An instance attribute: s3fs reads it per call and takes no `retries` option."""
    if "s3" in _protocols(fs):
        fs.retries = 1
    return fs


def store_fs(url: str, storage_options: Mapping[str, Any] | None = None):
    """(filesystem, path) of an fsspec URL or local path, as fsspec.core.url_to_fs gives them, with one
    layer of client retries (one_retry_layer): how every lift3d read and write finds its filesystem."""
    fs, path = fsspec.core.url_to_fs(url, **own_copy(storage_options))
    return one_retry_layer(fs), path


def own_copy(storage_options: Mapping[str, Any] | None) -> dict:
    """A deep copy of storage_options for a filesystem to keep: botocore rewrites a `config_kwargs.retries`
    dict in place (`max_attempts: 2` became `total_max_attempts: 3`), which then went into run.json as
    written by the user and gave the next lookup of the same options another fsspec cache key (QA)."""
    return copy.deepcopy(dict(storage_options or {}))


def open_url(url: str, storage_options: Mapping[str, Any] | None = None, mode: str = "rb", stream: bool = False):
    """The file at an fsspec URL or local path, opened (a context manager), through store_fs. stream: a
    long read (a multi-GB COCO JSON streamed by `lift3d index`) keeps s3fs's own retries, on a filesystem
    of its own: they also retry a block whose body broke off mid-read (a reset, an incomplete read),
    which botocore's do not, and one such break ended an index build of hours."""
    if stream:
        fs, path = fsspec.core.url_to_fs(url, **{**own_copy(storage_options), "skip_instance_cache": True})
        return fs.open(path, mode)
    fs, path = store_fs(url, storage_options)
    return fs.open(path, mode)


_TRANSIENT_HTTP = {408, 425, 429, 500, 502, 503, 504}
"""HTTP statuses of a server that is busy or briefly broken, not of a request that is wrong."""

STALE_TEMP_S = 600.0
"""A scene folder's temp file older than this was left by a killed writer (Root.remove_stale_temps);
a live one's lasts one write. The same span as a run's heartbeat counts it alive."""


@functools.cache
def _host_tag() -> str:
    """8 hex digits naming this machine's process space: its host name, boot and pid namespace.
    Containers that share a host name (Ray's docker default, --net=host) have pid namespaces of
    their own, where another's live pid reads as gone."""
    parts = [socket.gethostname()]
    for where, read in (
        ("/proc/sys/kernel/random/boot_id", lambda p: open(p).read().strip()),
        ("/proc/self/ns/pid", lambda p: str(os.stat(p).st_ino)),
    ):
        try:
            parts.append(read(where))
        except OSError:
            parts.append("")
    return hashlib.sha256("\0".join(parts).encode()).hexdigest()[:8]


_TEMP_TAG_RE = re.compile(r"\.([0-9a-f]{8})-(\d+)-[^.]*\.tmp$")


def _temp_writer_gone(name: str) -> bool:
    """Whether the temp file `name` was made on this host by a process that no longer runs (False
    for one of another host, an untagged one, or a live or unknowable process)."""
    m = _TEMP_TAG_RE.search(name)
    if m is None or m.group(1) != _host_tag() or int(m.group(2)) == os.getpid():
        return False
    try:
        os.kill(int(m.group(2)), 0)
    except ProcessLookupError:
        return True
    except (OSError, OverflowError):  # another user's process (EPERM), or no pid at all
        pass
    return False


STORE_MODULES = ("botocore", "aiobotocore", "s3fs", "gcsfs", "adlfs", "google.auth", "azure")
"""Packages whose exceptions are object-store failures (none of them is an OSError)."""


def is_store_error(e: BaseException) -> bool:
    """Whether e, or an exception it was raised from, comes from an object-store client (STORE_MODULES)."""
    roots = {m.split(".")[0] for m in STORE_MODULES}
    x, seen = e, 0
    while x is not None and seen < 8:
        if (type(x).__module__ or "").split(".")[0] in roots:
            return True
        x, seen = x.__cause__, seen + 1
    return False


def store_error_cause(e: BaseException) -> BaseException:
    """The exception that says why a store call failed: fsspec's HTTP filesystem raises every failed
    request as FileNotFoundError(url), the real failure (a refused connection, a 503, a 404) its cause."""
    if isinstance(e, FileNotFoundError) and e.__cause__ is not None:
        return e.__cause__
    return e


_NO_SUCH_HOST = {getattr(socket, n) for n in ("EAI_NONAME", "EAI_NODATA") if hasattr(socket, n)}


def host_not_found(e: BaseException) -> bool:
    """Whether an HTTP(S) request (aiohttp, fsspec's HTTP filesystem) failed because its host name does
    not exist (DNS: no such name), as dead links in a list of per-image URLs do: the image's own fault,
    like a 404. A resolver that is down (EAI_AGAIN) is not this: that stays a transient store error."""
    chain, x = [], e
    while x is not None and len(chain) < 8:
        chain.append(x)
        x = x.__cause__ or x.__context__
    http = any((type(x).__module__ or "").startswith("aiohttp") for x in chain)
    return http and any(isinstance(x, socket.gaierror) and x.errno in _NO_SUCH_HOST for x in chain)


def transient_store_error(e: BaseException) -> bool:
    """Whether an exception of an object-store call says the store was unreachable or busy (worth
    retrying), not that the request was wrong: a missing file, a refused credential, a bucket that does
    not exist, a conditional write that lost are never transient. An HTTP(S) source's outage comes
    as a FileNotFoundError caused by a refused connection or a 5xx: transient (a 404's is not)."""
    if host_not_found(e):
        return False
    cause = store_error_cause(e)
    if cause is not e:
        return transient_store_error(cause)
    if type(e).__name__ == "ClientResponseError":  # aiohttp's, with the server's status
        return getattr(e, "status", None) in _TRANSIENT_HTTP
    if isinstance(e, (FileNotFoundError, FileExistsError, PermissionError, IsADirectoryError, NotADirectoryError)):
        return False
    if isinstance(e, (ConnectionError, TimeoutError)):  # the builtin ones: refused, reset, timed out
        return True
    if isinstance(e, OSError) and e.errno in _TRANSIENT_ERRNOS:
        return True
    return any(c.__name__ in _TRANSIENT_NAMES for c in type(e).__mro__)


def json_report_path(text: str) -> Path:
    """The local file a command's `--json` report goes to, checked before any work is done: ValueError
    for a URL (it is written with open(), which read `s3://b/r.json` as the folder `s3:`, after the
    minutes a report of a large root takes: QA), a folder, a parent that is a file or is not writable.
    Creates missing parent folders."""
    if "://" in text:
        raise ValueError(f"--json {text}: give a local file path (reports are not written to object stores)")
    path = Path(text)
    if path.is_dir():
        raise ValueError(f"--json {path} is a folder; give the report's file name")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise ValueError(f"--json {path}: cannot create its folder ({type(e).__name__}: {e})") from None
    if not os.access(path.parent, os.W_OK) or (path.exists() and not os.access(path, os.W_OK)):
        raise ValueError(f"--json {path}: not writable")
    return path


def write_json_report(path: Path, text: str) -> tuple[Path, str | None]:
    """Write a command's `--json` report (json_report_path checked the path before the work) and
    return (where it went, None), or, when that write fails after all (a full disk, a read-only
    mount that os.access passes as root), (a file in the temp folder holding it, why the path
    failed): the minutes of work behind a report are not lost to the last step (QA)."""
    try:
        path.write_text(text)
        return path, None
    except OSError as e:
        why = f"{type(e).__name__}: {e.strerror or e}"
    fd, spare = tempfile.mkstemp(prefix=f"lift3d-{path.stem}-", suffix=path.suffix or ".json")
    with os.fdopen(fd, "w") as f:
        f.write(text)
    return Path(spare), why


def check_relpath(relpath: str) -> str:
    """Validate a root-relative path and return it normalised (no trailing ``/``).

    Refuses anything that could resolve outside the root or mean different things on different
    filesystems: absolute paths, ``..``, ``.`` or empty components (``a//b``), backslashes,
    NUL, a drive or protocol prefix (``C:``, ``s3:``). Glob characters pass: they are legal
    file-name characters.
    """
    if not isinstance(relpath, str):
        raise ValueError(f"relative path must be str, got {type(relpath).__name__}")
    if relpath == "":
        raise ValueError("relative path is empty")
    if "\x00" in relpath:
        raise ValueError(f"relative path contains NUL: {relpath!r}")
    if "\\" in relpath:
        raise ValueError(f"relative path contains a backslash: {relpath!r}")
    if relpath.startswith("/") or relpath.startswith("~"):
        raise ValueError(f"relative path is absolute: {relpath!r}")
    stripped = relpath[:-1] if relpath.endswith("/") else relpath
    parts = stripped.split("/")
    for part in parts:
        if part in ("", ".", ".."):
            raise ValueError(f"relative path has a {part or 'empty'!r} component: {relpath!r}")
    if parts[0].endswith(":") or "://" in relpath:
        raise ValueError(f"relative path starts with a drive or protocol: {relpath!r}")
    return stripped


@dataclass
class Root:
    """An output root: an fsspec filesystem plus the root's path on it.

    ``fs_root`` is in the filesystem's own form (``/abs/dir`` locally, ``bucket/prefix`` on S3,
    ``/name`` in memory), without a trailing ``/``. ``url`` is what the user gave, for logs and
    run.json. Construct with :func:`open_root`.
    """

    fs: fsspec.AbstractFileSystem
    fs_root: str
    url: str
    retry_s: float = 0.0  # object stores: how long a call is retried while the store is away
    _exclusive_put: bool = field(init=False, repr=False)

    def __post_init__(self) -> None:
        self.fs_root = self.fs_root.rstrip("/") if self.fs_root not in ("/", "") else self.fs_root
        try:
            params = inspect.signature(self.fs.pipe_file).parameters
        except (TypeError, ValueError):
            params = {}
        # fsspec >= 2024.12 has pipe_file(mode="create"); s3fs maps it to If-None-Match: *.
        self._exclusive_put = "mode" in params

    # ----------------------------------------------------------------------------- paths
    @property
    def is_local(self) -> bool:
        """True when the root is on the local filesystem (temp + rename and hard links work)."""
        return isinstance(self.fs, LocalFileSystem)

    @property
    def is_s3(self) -> bool:
        """True when the root is on S3 through s3fs (its own calls reach botocore's client)."""
        return "s3" in _protocols(self.fs) and hasattr(self.fs, "call_s3")

    def path(self, *parts: str) -> str:
        """Full filesystem path of ``parts`` joined with ``/`` under the root (validated)."""
        if not parts:
            return self.fs_root
        rel = check_relpath("/".join(parts))
        if self.fs_root in ("", "/"):
            return self.fs_root + rel
        return f"{self.fs_root}/{rel}"

    def relpath(self, full_path: str) -> str:
        """Inverse of :meth:`path` for a path this filesystem returned (find/glob)."""
        full_path = self.fs._strip_protocol(full_path) if "://" in full_path else full_path
        prefix = self.fs_root if self.fs_root in ("", "/") else self.fs_root + "/"
        if not full_path.startswith(prefix):
            raise ValueError(f"{full_path!r} is not under the root {self.fs_root!r}")
        return full_path[len(prefix) :]

    def _call(self, fn, *args, **kwargs):
        """fn(*args, **kwargs) on the filesystem, retried while the store is away (call_with_retries);
        local disk: called once."""
        if self.is_local:
            return fn(*args, **kwargs)
        return call_with_retries(functools.partial(fn, *args, **kwargs), self.url, self.retry_s)

    def _forget(self, full_path: str) -> None:
        # s3fs caches listings; another worker may have written since, so never trust them.
        if not self.is_local:
            self.fs.invalidate_cache(full_path)

    # ----------------------------------------------------------------------------- writes
    def write_bytes_atomic(self, relpath: str, data: bytes) -> int:
        """Write ``data`` to ``relpath`` so that readers never see a partial file.

        Overwrites an existing file (deterministic paths: a rerun replaces, never duplicates).
        ``data`` is bytes, or an object with ``chunks()`` (buffers written in turn to local files),
        ``__len__`` and ``__bytes__`` (for object stores), such as writer.NpyBlob. Returns the
        number of bytes written.
        """
        full = self.path(relpath)
        if self.is_local:
            self._local_replace_many({full: data})
        else:
            self._call(self.fs.pipe_file, full, bytes(data))
            self._forget(full)
        return len(data)

    def write_many_atomic(self, files: Mapping[str, bytes]) -> int:
        """:meth:`write_bytes_atomic` for several files; returns the total bytes written.

        Each file is atomic on its own (not the set). On async object stores the PUTs run
        concurrently, which matters when one scene is eight small objects.
        """
        if self.is_local:
            return self._local_replace_many({self.path(rel): data for rel, data in files.items()})
        if len(files) < 2:
            return sum(self.write_bytes_atomic(rel, data) for rel, data in files.items())
        fulls = {self.path(rel): bytes(data) for rel, data in files.items()}
        self._call(self.fs.pipe, fulls)
        for full in fulls:
            self._forget(full)
        return sum(len(d) for d in fulls.values())

    def write_if_absent(self, relpath: str, data: bytes) -> bool:
        """Create ``relpath`` with ``data`` only if nothing is there; True if this call created it.

        Local: race-free (temp file + ``os.link``), and the file appears complete. Object stores:
        conditional PUT where supported, else exists-check then PUT (best effort; see module doc).
        """
        full = self.path(relpath)
        if self.is_local:
            return self._local_create_exclusive(full, data)
        self._forget(full)
        if self._exclusive_put:
            try:
                self._call(self.fs.pipe_file, full, data, mode="create")
            except FileExistsError:
                # Ours, when a retry (the client's or _call's) followed a PUT whose answer was lost:
                # the object holds exactly these bytes (a marker names its writer and time).
                self._forget(full)
                try:
                    return self._call(self.fs.cat_file, full) == bytes(data)
                except FileNotFoundError:  # removed since (a compaction): not ours to have made
                    return False
            finally:
                self._forget(full)
            return True
        if self._call(self.fs.exists, full):
            return False
        self._call(self.fs.pipe_file, full, data)
        self._forget(full)
        return True

    def remove_stale_temps(self, reldir: str, older_than_s: float = STALE_TEMP_S) -> int:
        """Delete temp files a killed writer left in ``reldir`` (local roots only; object stores
        have none): those a process of this host made that no longer runs, and any last written
        more than ``older_than_s`` ago. A scene that no commit marker lists may be being written by
        another run on the root at this moment (a job submitted twice, maybe on another node of a
        shared file system), whose temp files live for the seconds of one write: deleting them
        failed its rename. Returns how many were removed."""
        if not self.is_local:
            return 0
        folder = self.path(check_relpath(reldir))
        try:
            names = os.listdir(folder)
        except FileNotFoundError:
            return 0
        cutoff = time.time() - older_than_s
        removed = 0
        for n in names:
            if not (n.startswith(".") and n.endswith(".tmp")):
                continue
            full = os.path.join(folder, n)
            if not _temp_writer_gone(n):
                try:
                    if os.stat(full).st_mtime > cutoff:
                        continue
                except FileNotFoundError:
                    continue
            _unlink_quietly(full)
            removed += 1
        return removed

    def _local_temp_with(self, full: str, data: bytes) -> str:
        """Write ``data`` to a hidden temp file beside ``full``, fsync'd; return its path."""
        tmp, fd = self._local_write_temp(full, data)
        try:
            _sync_and_close(fd, len(data))
        except BaseException:
            _unlink_quietly(tmp)
            raise
        return tmp

    def _local_write_temp(self, full: str, data: bytes) -> tuple[str, int]:
        """Write ``data`` to a hidden temp file beside ``full`` and start its writeback; return its
        path and its still open descriptor (for _sync_and_close)."""
        folder, name = os.path.split(full)
        os.makedirs(folder, exist_ok=True)
        # `.coord.npy.<host>-<pid>-<random>.tmp`: whose it is (_temp_writer_gone)
        fd, tmp = tempfile.mkstemp(dir=folder, prefix=f".{name}.{_host_tag()}-{os.getpid()}-", suffix=".tmp")
        try:
            # mkstemp makes 0600 files; outputs get the permissions a plain open() would give.
            os.fchmod(fd, 0o666 & ~_umask())
            with open(fd, "wb", closefd=False) as fh:
                for chunk in data.chunks() if hasattr(data, "chunks") else (data,):
                    fh.write(chunk)
            _dontneed(fd)  # starts the writeback
        except BaseException:
            os.close(fd)
            _unlink_quietly(tmp)
            raise
        return tmp, fd

    def _local_replace_many(self, files: Mapping[str, bytes]) -> int:
        """Each of ``files`` (full path → data) atomically: all written to temp files first, then each
        fsync'd and renamed into place. The writeback of every file is under way before the first
        fsync waits, so the disk's round trips overlap: 8 files of a scene cost about one, not eight."""
        temps: list[tuple[str, str]] = []  # (temp path, final path), not yet renamed
        fds: list[tuple[int, int]] = []  # (open descriptor, size), not yet fsync'd
        try:
            for full, data in files.items():
                tmp, fd = self._local_write_temp(full, data)
                temps.append((tmp, full))
                fds.append((fd, len(data)))
            while fds:
                _sync_and_close(*fds.pop(0))  # closes its descriptor whatever happens
            while temps:
                os.replace(*temps[0])
                temps.pop(0)
        except BaseException:
            for fd, _ in fds:
                os.close(fd)
            for tmp, _ in temps:
                _unlink_quietly(tmp)
            raise
        return sum(len(d) for d in files.values())

    def _local_create_exclusive(self, full: str, data: bytes) -> bool:
        tmp = self._local_temp_with(full, data)
        try:
            try:
                os.link(tmp, full)
            except FileExistsError:
                return False
            except OSError as exc:
                # Filesystems without hard links (FAT, some network mounts): O_EXCL still lets
                # exactly one writer win, but a kill mid-write can leave a short file there.
                if exc.errno not in _NO_LINK_ERRNOS:
                    raise
                return _create_excl_fallback(full, data)
        finally:
            _unlink_quietly(tmp)
        _fsync_dir(os.path.dirname(full))
        return True

    def remove_many(self, relpaths: Iterable[str]) -> None:
        """Delete files; ones already gone are fine (another process may have removed them)."""
        fulls = [self.path(r) for r in relpaths]
        if self.is_local:
            for full in fulls:
                _unlink_quietly(full)
            return
        if not fulls:
            return
        try:
            self._call(self.fs.rm, fulls)  # s3fs batches these into DeleteObjects calls
        except FileNotFoundError:
            for full in fulls:  # some filesystems refuse a batch naming a missing file
                try:
                    self._call(self.fs.rm_file, full)
                except FileNotFoundError:
                    pass
        for full in fulls:
            self._forget(full)

    # ----------------------------------------------------------------------------- reads
    def exists(self, relpath: str) -> bool:
        """True if a file (or folder) exists at ``relpath``."""
        full = self.path(relpath)
        self._forget(full)
        return bool(self._call(self.fs.exists, full))

    def read_bytes(self, relpath: str) -> bytes:
        """The bytes of ``relpath``; ``FileNotFoundError`` when absent."""
        full = self.path(relpath)
        self._forget(full)
        return self._call(self.fs.cat_file, full)

    def read_many(self, relpaths: Iterable[str]) -> dict[str, bytes]:
        """Bytes of several files, fetched concurrently on async filesystems (s3fs)."""
        rels = list(relpaths)
        if not rels:
            return {}
        fulls = [self.path(r) for r in rels]
        if self.is_local:
            return {r: Path(f).read_bytes() for r, f in zip(rels, fulls, strict=True)}
        got = self._call(self.fs.cat, fulls, on_error="raise")
        by_full = {self.fs._strip_protocol(k): v for k, v in got.items()}
        return {r: by_full[self.fs._strip_protocol(f)] for r, f in zip(rels, fulls, strict=True)}

    def list(self, prefix: str = "") -> list[str]:
        """Sorted root-relative paths of all files under the folder ``prefix`` ('' = the root).

        A missing folder lists as empty.
        """
        full = self.path(prefix) if prefix else self.path()
        self._forget(full)
        try:
            found = self._call(self.fs.find, full, withdirs=False)
        except FileNotFoundError:
            return []
        return sorted(self.relpath(p) for p in found)

    def top_names(self, limit: int = 100) -> list[str] | None:
        """Names directly under the root (files and folders, no trailing '/'), at most `limit` of them
        from a bounded listing; [] when nothing is there. None where the filesystem offers no bounded
        listing (an object store other than S3: a prefix holding millions of objects would be listed
        whole). Local disk lists the folder; S3 asks for one page of `limit` keys with a delimiter."""
        full = self.path()
        if self.is_local or isinstance(self.fs, MemoryFileSystem):
            try:
                return sorted(_last_name(p) for p in self.fs.ls(full, detail=False))[:limit]
            except (FileNotFoundError, NotADirectoryError):
                return []
        if not self.is_s3:
            return None
        bucket, _, key = full.partition("/")
        prefix = key.rstrip("/") + "/" if key.strip("/") else ""
        try:
            page = self._call(
                self.fs.call_s3, "list_objects_v2", Bucket=bucket, Prefix=prefix, Delimiter="/", MaxKeys=limit
            )
        except FileNotFoundError:  # no such bucket: nothing there (the first write says why it fails)
            return []
        names = [c["Prefix"][len(prefix) :].rstrip("/") for c in page.get("CommonPrefixes", [])]
        names += [c["Key"][len(prefix) :] for c in page.get("Contents", [])]
        return sorted(n for n in names if n)[:limit]

    def glob(self, pattern: str) -> list[str]:
        """Sorted root-relative paths matching the fsspec glob ``pattern`` (e.g. ``index/*.parquet``)."""
        full = self.path(pattern)
        self._forget(self.path())
        return sorted(self.relpath(p) for p in self._call(self.fs.glob, full))

    def __str__(self) -> str:
        return self.url


def open_root(
    url_or_path: str | os.PathLike[str] | Root,
    storage_options: Mapping[str, Any] | None = None,
    retry_s: float | None = None,
) -> Root:
    """Open an output root.

    ``url_or_path``: a local path (relative paths are made absolute), ``file://…``,
    ``memory://name`` or any fsspec URL such as ``s3://bucket/prefix``. ``storage_options`` go to
    the filesystem, e.g. ``{"client_kwargs": {"endpoint_url": "http://127.0.0.1:9000"},
    "key": ..., "secret": ...}`` for an S3-compatible server. ``retry_s``: how long object-store
    calls are retried while the store is unreachable or busy (None: not at all). A :class:`Root`
    passes through.
    """
    if isinstance(url_or_path, Root):
        return url_or_path
    root = _open_root(url_or_path, storage_options)
    root.retry_s = 0.0 if retry_s is None else float(retry_s)
    return root


def url_problem(url: str) -> str | None:
    """Why a root's URL names no store lift3d can open, found without reaching it: a protocol fsspec does
    not know (`nosuchproto://`), or whose package is not installed (gcs:// without gcsfs). None otherwise.
    `lift3d validate --strict` passed such an output, and `run` said only "Protocol not known: x" (QA)."""
    proto = url.partition("://")[0]
    for name in proto.split("::"):
        try:
            fsspec.get_filesystem_class(name)
        except ValueError:
            return f"no filesystem is known for {name}:// (fsspec's protocols: s3://, gs://, file://, ...)"
        except ImportError as e:
            return f"{name}:// needs a package that is not installed here ({e})"
    return None


def root_url_problem(url: str) -> str | None:
    """Why open_root would refuse a root URL, judged by the URL alone (no store reached, for `lift3d
    validate`): url_problem's, or a store URL that names no bucket/folder (`s3://`; a local or memory
    filesystem's root is a root)."""
    if problem := url_problem(url):
        return problem
    proto, _, rest = url.partition("://")
    if proto.split("::")[-1] not in ("file", "local", "memory") and not rest.strip("/"):
        return "names no bucket/folder"
    return None


def _open_root(url_or_path: str | os.PathLike[str], storage_options: Mapping[str, Any] | None) -> Root:
    opts = dict(storage_options or {})
    text = os.fspath(url_or_path)
    if not isinstance(text, str):
        raise ValueError(f"output root must be a str path or URL, got {type(text).__name__}")
    if text == "":
        raise ValueError("output root is empty")
    if "://" not in text:
        local = os.path.abspath(os.path.expanduser(text))
        _check_local_folder(local)
        return Root(fs=LocalFileSystem(), fs_root=local, url=local)
    text = normal_url(text)
    if problem := url_problem(text):
        raise ValueError(f"output root {text!r}: {problem}")
    fs, fs_root = store_fs(text, opts)
    if isinstance(fs, LocalFileSystem):
        fs_root = os.path.abspath(fs_root)
        _check_local_folder(fs_root)
    if isinstance(fs, MemoryFileSystem) and fs_root.strip("/") == "":
        fs_root = "/"  # memory paths are absolute; its root strips to ''
    if fs_root.strip("/") == "" and not isinstance(fs, LocalFileSystem | MemoryFileSystem):
        raise ValueError(f"output root {text!r} names no bucket/folder")
    return Root(fs=fs, fs_root=fs_root, url=text)


SECRET_WORDS = ("key", "secret", "token", "password", "passwd", "credential", "connection_string", "sas", "signature")
"""An fsspec option whose name holds one of these (any case, at any depth: `client_kwargs`) is a
credential: s3fs `key`/`secret`/`token`, botocore `aws_secret_access_key`, adlfs `account_key`,
`sas_token`, `connection_string`, gcsfs `token`. Endpoints, regions and profile names are not."""


def _is_secret(name: object) -> bool:
    return isinstance(name, str) and any(w in name.lower() for w in SECRET_WORDS)


def without_secrets(options: Mapping[str, Any] | None, mask: str | None = None) -> dict:
    """storage_options with every credential left out (mask=None: what a root keeps in run.json,
    which travels with the dataset to whoever reads it) or replaced by `mask` (for printing).
    Readers of the root bring their own credentials (environment, instance role, a config)."""

    def clean(v):
        if isinstance(v, list):
            return [clean(x) for x in v]
        if not isinstance(v, Mapping):
            return v
        out = {}
        for k, x in v.items():
            if not _is_secret(k):
                out[k] = clean(x)
            elif mask is not None:
                out[k] = mask
        return out

    return clean(dict(options or {}))


# ----------------------------------------------------------------------------- local helpers
def _check_local_folder(path: str) -> None:
    """ValueError when a local root is, or lies under, something that is not a folder (a file):
    every later read or write there would fail with NotADirectoryError."""
    p = path
    while not os.path.lexists(p) and os.path.dirname(p) != p:
        p = os.path.dirname(p)
    if os.path.lexists(p) and not os.path.isdir(p):
        where = "is" if p == path else f"lies under {p}, which is"
        raise ValueError(f"root {path} {where} a file, not a folder")


_NO_LINK_ERRNOS = {errno.EPERM, errno.ENOTSUP, errno.EOPNOTSUPP, errno.EXDEV, errno.EMLINK}


@functools.cache
def _umask() -> int:
    """The process umask, read without changing it (os.umask would, racing other threads)."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("Umask:"):
                return int(line.split()[1], 8)
    except (OSError, ValueError):
        pass
    return 0o022


def _unlink_quietly(path: str) -> None:
    try:
        os.unlink(path)
    except FileNotFoundError:
        pass


_UNCACHE_BYTES = 1 << 16
"""Local files of at least this size leave the page cache once fsync'd (_sync_and_close)."""
_FADVISE = getattr(os, "posix_fadvise", None)


def _dontneed(fd: int) -> None:
    """POSIX_FADV_DONTNEED on a whole file: Linux starts writing its dirty pages back without waiting
    and drops its clean ones from the page cache. Right after a write that starts the writeback (no
    page is clean yet); after fsync it drops them all. A no-op without the call."""
    if _FADVISE is not None:
        try:
            _FADVISE(fd, 0, 0, os.POSIX_FADV_DONTNEED)
        except OSError:
            pass


def _sync_and_close(fd: int, size: int) -> None:
    """fsync and close fd; a file of at least _UNCACHE_BYTES then leaves the page cache.

    A run writes ~10 MB of scene arrays per image and never reads them back; kept cached, they
    grow the page cache by gigabytes an hour, which evicts the inputs and model files, and every
    new page of the next write has to be taken from free memory or reclaimed. Dropped, the next
    scene's pages come from the ones just freed: on this project's 2-vCPU VM a 10.7 MB fsync'd
    write of a new file cost 19-23 ms of system time with the cache growing and 3.5-4.7 ms with its
    pages dropped (docs/benchmarks.md, eleventh session). The pages are clean after fsync, so
    nothing is lost; a later read comes from disk. LIFT3D_KEEP_PAGE_CACHE=1 keeps them.
    """
    try:
        os.fsync(fd)
        if size >= _UNCACHE_BYTES and os.environ.get("LIFT3D_KEEP_PAGE_CACHE") != "1":
            _dontneed(fd)  # the pages are clean now: this drops them
    finally:
        os.close(fd)


def _fsync_dir(folder: str) -> None:
    """Make a new directory entry durable (POSIX); a no-op where folders cannot be opened."""
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass  # some filesystems refuse fsync on directories; the entry is then as durable as it gets
    finally:
        os.close(fd)


def _create_excl_fallback(full: str, data: bytes) -> bool:
    try:
        fd = os.open(full, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
    except FileExistsError:
        return False
    with os.fdopen(fd, "wb") as fh:
        fh.write(data)
        fh.flush()
        os.fsync(fh.fileno())
    _fsync_dir(os.path.dirname(full))
    return True
