"""The kernel cache: one verified shared library per content hash, built once, loaded safely.

Layout (one entry per content hash; ``<stem>`` is ``<name>-<hash16>``)::

    <cache_dir>/<stem>.c        generated source (0o600)
    <cache_dir>/<stem>.cpp      its lane kernels, when it has any (:mod:`.lanes`)
    <cache_dir>/<stem>.so       shared library (0o600: dlopen needs only read access)
    <cache_dir>/<stem>.sha256   sha256 of the .so, written after it (sha256sum format)
    <cache_dir>/<stem>.lock     flock target that serialises builds of this entry

The key (:func:`entry_key`) covers the generated source, the compiler command and flags,
the compiler's version line, the CasADi version and the build recipe's version, so
changing any of them yields a new entry instead of a stale library. A build happens in a
private temporary directory inside the cache and is promoted with :func:`os.replace`, so
readers see either no file or a complete one, and concurrent builders of the same entry
both succeed (:func:`fetch`). A library whose sha256 does not match its sidecar is
rebuilt, never loaded, and what is loaded is a private copy of the very bytes that were
checked (:func:`load`).

POSIX only (``fcntl``, ``.so``), which is what the project targets.
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import os
import shutil
import stat
import tempfile
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from contextlib import contextmanager
from pathlib import Path

import casadi as ca

from tetherocp import progress
from tetherocp.codegen.compiler import CodegenError, build_library
from tetherocp.io import write_error

__all__ = ["CacheError", "cache_dir", "entry_key", "fetch", "load"]

#: Bumped whenever the way a library is built changes (command layout, options of the
#: code generator, file naming), so entries built by an older recipe are not reused.
_RECIPE_VERSION = "3"


class CacheError(CodegenError):
    """The cache directory is unusable or unsafe (not ours, or writable by others)."""


def cache_dir() -> Path:
    """Directory of the compiled-kernel cache, created (mode 0o700) if missing.

    Returns
    -------
    pathlib.Path
        ``$TETHEROCP_CACHE`` if set, else ``$XDG_CACHE_HOME/tetherocp``, else
        ``~/.cache/tetherocp``.

    Raises
    ------
    CacheError
        If the directory is not owned by the current user or is writable by group or
        others: shared libraries found there are loaded into the process, so anyone who can
        write to it could run code as this user.
    """
    env = os.environ.get("TETHEROCP_CACHE")
    if env:
        path = Path(env).expanduser()
    else:
        xdg = os.environ.get("XDG_CACHE_HOME")
        base = Path(xdg).expanduser() if xdg else Path.home() / ".cache"
        path = base / "tetherocp"
    # makedirs applies ``mode`` to the leaf only (parents get the umask default), which is
    # what we want: the parents are the user's, the leaf is private.
    path.mkdir(mode=0o700, parents=True, exist_ok=True)
    st = path.stat()
    if st.st_uid != os.getuid():
        raise CacheError(f"cache directory {path} is owned by uid {st.st_uid}, not by this user")
    if st.st_mode & (stat.S_IWGRP | stat.S_IWOTH):
        raise CacheError(
            f"cache directory {path} is writable by group or others (mode "
            f"{stat.S_IMODE(st.st_mode):o}); refusing to load shared libraries from it. "
            f"Run `chmod 700 {path}` or point TETHEROCP_CACHE elsewhere."
        )
    return path


def entry_key(source: str, command: Sequence[str], flags: Sequence[str], version: str,
              lanes_source: str = "", build: Sequence[str] = ()) -> str:
    """The cache key of a library: sha256 over everything its bytes depend on.

    Parameters
    ----------
    source : str
        The generated C source.
    command : sequence of str
        The compiler command.
    flags : sequence of str
        The compiler flags.
    version : str
        The compiler's version line (:func:`~tetherocp.codegen.compiler.compiler_version`).
    lanes_source : str, optional
        The C++ of the lane kernels, when the library has any.
    build : sequence of str, optional
        What the build adds (:meth:`~tetherocp.codegen.target.Build.key_fields`): its kind,
        lanes, libmvec functions, the resolved ``-march=native`` and the machine, so that
        a cache is never shared across processors.

    Returns
    -------
    str
        The sha256 in hex (64 characters); entry file names carry its first 16.
    """
    h = hashlib.sha256()
    # Length-prefixed fields so that no two different inputs concatenate to the same bytes.
    fields = [
        f"tetherocp-codegen-recipe={_RECIPE_VERSION}",
        f"casadi={ca.__version__}",
        "command=" + "\0".join(command),
        "flags=" + "\0".join(flags),
        f"compiler-version={version}",
        source,
        "lanes=" + lanes_source,
        *build,
    ]
    for field in fields:
        data = field.encode()
        h.update(len(data).to_bytes(8, "little"))
        h.update(data)
    return h.hexdigest()


def _sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _read_entry(path: Path) -> bytes | None:
    """The bytes of a cache entry, or None when it is missing or not to be trusted.

    An entry is trusted only if it is a regular file (not a symlink: O_NOFOLLOW), owned by
    this user and not writable by group or others; checked on the open descriptor, so the
    checks and the read concern the same file.
    """
    flags = os.O_RDONLY | os.O_NOFOLLOW | os.O_CLOEXEC | os.O_NONBLOCK
    try:
        fd = os.open(path, flags)
    except OSError:  # missing, or a symlink (ELOOP)
        return None
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode) or st.st_uid != os.getuid() or \
                st.st_mode & (stat.S_IWGRP | stat.S_IWOTH):
            return None
        with os.fdopen(os.dup(fd), "rb") as fh:
            return fh.read()
    except OSError:
        return None
    finally:
        os.close(fd)


def _verified(so_path: Path, sidecar: Path) -> bytes | None:
    """The library's bytes when they are trusted entries and their sha256 equals the one
    recorded in ``sidecar``; None otherwise."""
    record = _read_entry(sidecar)
    data = _read_entry(so_path)
    if record is None or data is None:
        return None
    fields = record.decode("ascii", "replace").split()
    if not fields or hashlib.sha256(data).hexdigest() != fields[0]:
        return None
    return data


def _write_private(path: Path, data: bytes, durable: bool = True) -> None:
    """Write ``data`` to a new file readable and writable by its owner only.

    ``durable`` forces it to disk before returning: cache entries must survive a crash,
    the throw-away copy a load makes need not (the fsync cost ~8 ms a library).
    """
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "wb") as fh:
        fh.write(data)
        if durable:
            fh.flush()
            os.fsync(fh.fileno())


@contextmanager
def _locked(lock_path: Path):
    """Exclusive flock on ``lock_path`` for the duration of the block."""
    fd = os.open(lock_path, os.O_RDWR | os.O_CREAT, 0o600)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        # Closing releases the lock. The lock file itself stays: unlinking it would let a
        # waiter lock an unlinked inode while a newcomer locks a fresh one.
        os.close(fd)


def _build(command: Sequence[str], flags: Sequence[str], files: Mapping[str, str],
           directory: Path, stem: str, libraries: Sequence[str]) -> float:
    """Build entry ``stem`` from ``files`` (suffix to text); return the compiler's seconds.

    Everything is produced in a private temporary directory and moved into place with
    os.replace in the order of ``files`` (.c, then .cpp), .so, .sha256, so no reader sees a
    partial file and an interrupted build leaves at worst a library without a sidecar
    (which is rebuilt).
    """
    # Leftovers of builds that were killed: safe to remove because we hold this entry's
    # lock, so no live process is building it.
    for stale in directory.glob(f".build-{stem}-*"):
        shutil.rmtree(stale, ignore_errors=True)
    work = Path(tempfile.mkdtemp(prefix=f".build-{stem}-", dir=directory))
    try:
        so_name = f"{stem}.so"
        for suffix, text in files.items():
            _write_private(work / f"{stem}{suffix}", text.encode())
        seconds = build_library(command, flags, [f"{stem}{suffix}" for suffix in files], so_name,
                                work, directory / so_name, libraries)
        so_tmp = work / so_name
        os.chmod(so_tmp, 0o600)
        digest = _sha256_file(so_tmp)
        _write_private(work / f"{stem}.sha256", f"{digest}  {so_name}\n".encode())
        for suffix in (*files, ".so", ".sha256"):
            os.replace(work / f"{stem}{suffix}", directory / f"{stem}{suffix}")
        return seconds
    finally:
        shutil.rmtree(work, ignore_errors=True)


def _drop(path: Path) -> None:
    """Remove an untrusted or stale cache entry (a symlink itself, never its target)."""
    try:
        path.unlink(missing_ok=True)
    except OSError as err:
        raise CacheError(f"cache entry {path} is not a regular file and cannot be removed "
                         f"({err.strerror}); remove it by hand") from None


def _building_text(what: str, files: Mapping[str, str], directory: Path) -> str:
    """What a build is about to do, for the progress line: a build of a large kernel takes
    the compiler tens of seconds, and happens once per kernel and machine."""
    lines = sum(text.count("\n") for text in files.values())
    size = f"{lines / 1000:.0f}k lines of C" if lines >= 1000 else f"{lines} lines of C"
    home = Path.home()
    where = f"~/{directory.relative_to(home)}" if directory.is_relative_to(home) else directory
    return f"compiling {what}, {size} (first run only; cached in {where})"


def fetch(directory: Path, stem: str, command: Sequence[str], flags: Sequence[str],
          files: Mapping[str, str], what: str,
          libraries: Sequence[str] = ()) -> tuple[bytes, float | None]:
    """The verified bytes of entry ``stem``, built first when it is missing or untrusted.

    Parameters
    ----------
    directory : pathlib.Path
        The cache directory (:func:`cache_dir`).
    stem : str
        The entry's file stem, ``<name>-<first 16 hex digits of its key>``.
    command : sequence of str
        The compiler command, used only when the entry has to be built.
    flags : sequence of str
        The compiler flags (the ones the key was made with).
    files : mapping of str to str
        The sources by file suffix, ``{".c": source}`` plus ``".cpp"`` for lane kernels,
        kept beside the library.
    what : str
        What is being compiled, for the progress line (``"3 kernels"``).
    libraries : sequence of str, optional
        Libraries to link besides libm (``-lmvec``; part of the key through the build).

    Returns
    -------
    data : bytes
        The shared library, checked against its sha256 sidecar.
    build_seconds : float or None
        Wall time of the compiler run in seconds; None when the entry was in the cache.

    Raises
    ------
    CacheError
        The entry cannot be trusted or removed, or changed right after it was built.
    tetherocp.io.OutputWriteError
        The cache cannot take the library (full disk, quota, I/O error, failed rename);
        nothing partial is left in it.
    tetherocp.codegen.compiler.CompilerError
        The compiler failed; nothing is left in the cache.
    """
    so_path = directory / f"{stem}.so"
    sidecar = directory / f"{stem}.sha256"
    data = _verified(so_path, sidecar)
    if data is not None:
        return data, None
    try:
        with _locked(directory / f"{stem}.lock"):
            # Another process may have finished the build while we waited for the lock.
            data = _verified(so_path, sidecar)
            if data is not None:
                return data, None
            # A library that fails verification (or is a symlink, or not ours) is never
            # loaded: drop it with its sidecar so a failed rebuild cannot leave it looking
            # current.
            for stale in (sidecar, so_path):
                _drop(stale)
            with progress.task(_building_text(what, files, directory), delay=0.0):
                seconds = _build(command, flags, files, directory, stem, libraries)
            data = _verified(so_path, sidecar)
            if data is None:
                raise CacheError(f"cache entry {so_path} changed right after it was built")
            return data, seconds
    except OSError as exc:
        # Writing the entry failed (full disk, quota, I/O error, a failed rename); the
        # build's temporary folder is gone and no partial entry is visible.
        raise write_error(so_path, exc) from None


def load(directory: Path, so_name: str, data: bytes, names: Iterable[str],
         after_load: Callable[[Path], None] | None = None) -> dict[str, ca.Function]:
    """Load the Functions ``names`` from a private copy of exactly the bytes that were checked.

    dlopen takes a path, so loading the cache entry itself would leave a window between
    the hash check and the load in which the file could be replaced. Instead the checked
    bytes are written to a fresh directory only this process knows (mkdtemp: 0o700, random
    name), loaded from there and removed; the loaded library stays mapped. The copy has
    the entry's file name, under a unique directory, so the dynamic loader never mistakes
    it for another library it already holds.

    Parameters
    ----------
    directory : pathlib.Path
        The cache directory; the private copy is made inside it.
    so_name : str
        The entry's file name (``<stem>.so``).
    data : bytes
        The library's bytes, as :func:`fetch` returned them.
    names : iterable of str
        The Functions to load from it.
    after_load : callable, optional
        Called with the private copy's path once the Functions are loaded, before the copy
        is removed (e.g. :func:`tetherocp.codegen.lapack.attach`).

    Returns
    -------
    dict of str to casadi.Function
        Each name's Function, loaded with :func:`casadi.external`.

    Raises
    ------
    tetherocp.io.OutputWriteError
        The cache directory cannot take the private copy.
    """
    for stale in directory.glob(".load-*"):
        # Copies of processes killed while loading (a load takes milliseconds).
        with contextlib.suppress(OSError):
            if time.time() - stale.lstat().st_mtime > 3600:
                shutil.rmtree(stale, ignore_errors=True)
    try:
        work = Path(tempfile.mkdtemp(prefix=".load-", dir=directory))
        try:
            copy = work / so_name
            _write_private(copy, data, durable=False)
            functions = {fname: ca.external(fname, str(copy)) for fname in names}
            if after_load is not None:
                after_load(copy)  # the same path: the library just loaded
            return functions
        finally:
            shutil.rmtree(work, ignore_errors=True)
    except OSError as exc:
        raise write_error(directory, exc, "loading a kernel writes a private copy of it "
                          "there") from None
