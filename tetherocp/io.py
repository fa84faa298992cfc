"""Files: self-describing HDF5, checked output paths, atomic writes, no pickle.

Every HDF5 file carries root attributes ``schema`` (the file kind and version, e.g.
``"tetherocp.orbit/1"``), ``tetherocp_version``, ``git_revision`` (empty outside a
checkout), ``casadi_version``, ``numpy_version``,
``created`` (UTC, ISO 8601) and ``problem`` (the problem TOML text).

This module is the one output layer of the package:

- :func:`check_output` / :func:`check_output_dir` resolve and check an output path before
  any work starts (an existing, writable folder; a regular file or nothing; not one of the
  run's inputs) and sweep up the temporary files a killed run left in that folder;
- :func:`atomic_path` (and :func:`atomic_h5`, :func:`atomic_write_bytes`,
  :func:`atomic_write_text` built on it) writes every output to a temporary name beside the
  target and renames it into place only once it is complete, so a failed or interrupted
  run never leaves a half-written file. Outputs get the permissions the umask gives a new
  file (results are meant to be shared); only the kernel cache is private.

A fault of the machine while an output is written (a full disk, a quota, an I/O error, a
rename that fails) raises :class:`OutputWriteError`, which names the output and the
cause; the temporary file is removed and the final name keeps its old contents. HDF5 files
are built in memory and written out by plain file I/O (:func:`atomic_h5`), because HDF5
cannot recover from a failed write: the library keeps the file half-closed, and the
process then crashes when it exits. Files that are appended to in place (a sweep's
results) reserve the disk space an append needs before it starts
(:func:`reserve_space`) and are released with :func:`abandon_h5` when a write fails all
the same.

Readers open files with :func:`open_h5`, which checks the schema and refuses, before any
data is read, a file that declares more data than a tetherocp file ever holds or that
pulls data from other files (external links, external or virtual datasets);
:func:`read_array` checks a member's presence, kind and shape before reading it.
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import errno
import math
import os
import re
import stat
import tempfile
import time
from collections.abc import Iterable, Iterator
from pathlib import Path

import casadi as ca
import h5py
import numpy as np

from tetherocp.provenance import versions

#: Largest dataset a reader accepts, bytes. The largest file the package writes is a long
#: n = 16 run (about 4 million samples of 64 states: 2 GiB would be 4 times that); a
#: declared shape above it is a damaged or hostile file, refused before anything is read
#: (a compressed dataset can declare terabytes in a few kilobytes).
MAX_DATASET_BYTES = 2 * 1024**3
#: Largest total of all declared datasets of one file, bytes.
MAX_FILE_BYTES = 8 * 1024**3


class FileFormatError(ValueError):
    """An HDF5 file is unreadable, of another kind, of an unsupported schema, or its
    contents do not fit what its kind requires."""


class OutputPathError(ValueError):
    """An output path cannot be used (missing or unwritable folder, not a regular file, or
    one of the run's own inputs)."""


class OutputWriteError(OSError):
    """An output could not be written: the disk is full, a quota is exceeded, the device
    failed, or the finished file could not be renamed into place.

    A failure of the machine, not of the input (the command line exits 1). ``str()`` is
    one line, ``"cannot write PATH: REASON"``.

    Parameters
    ----------
    path : str or pathlib.Path
        The output, as the caller named it.
    reason : str
        Why, in words (``"no space left on device"``).
    code : int, optional
        The ``errno`` value, when the operating system gave one.

    Attributes
    ----------
    path : pathlib.Path
        The output.
    reason : str
        Why it could not be written.
    """

    def __init__(self, path: str | Path, reason: str, code: int | None = None):
        super().__init__(code, reason, str(path))
        self.path = Path(path)
        self.reason = reason

    def __str__(self) -> str:
        return f"cannot write {self.filename}: {self.reason}"

    def __reduce__(self):
        # Picklable with its own arguments (Dask moves exceptions between processes).
        return type(self), (self.filename, self.reason, self.errno)


#: errno values that mean the machine could not store what was written (whatever the
#: file): a full disk or quota, a device error, a file-size limit, a read-only mount.
WRITE_ERRNOS = frozenset({errno.ENOSPC, errno.EDQUOT, errno.EIO, errno.EFBIG, errno.EROFS})

#: HDF5 reports the errno of a failed system call inside its message, not as an errno.
_HDF5_ERRNO = re.compile(r"errno = (\d+)")


def error_errno(exc: BaseException) -> int | None:
    """The ``errno`` behind an exception: its own, or the one an HDF5 message quotes.

    Parameters
    ----------
    exc : BaseException
        Any exception (h5py raises ``OSError`` or ``RuntimeError`` for a failed write).

    Returns
    -------
    int or None
    """
    code = getattr(exc, "errno", None)
    if isinstance(code, int) and code > 0:
        return code
    m = _HDF5_ERRNO.search(str(exc))
    return int(m[1]) if m else None


def write_error(path: str | Path, exc: BaseException, doing: str = "") -> OutputWriteError:
    """The :class:`OutputWriteError` for ``exc`` met while writing ``path``.

    Parameters
    ----------
    path : str or pathlib.Path
        The output (the final name, not a temporary one).
    exc : BaseException
        What was raised.
    doing : str
        The step that failed, when not the writing itself (``"renaming it into place"``).

    Returns
    -------
    OutputWriteError
    """
    if isinstance(exc, OutputWriteError):
        return exc
    code = error_errno(exc)
    if code is not None:
        text = os.strerror(code)
        reason = text[:1].lower() + text[1:]
    else:
        lines = str(exc).strip().splitlines()
        reason = lines[0] if lines else type(exc).__name__
    if doing:
        reason = f"{reason} ({doing})"
    return OutputWriteError(path, reason, code)


def ipopt_version() -> str:
    """Version of the IPOPT bundled with CasADi, or ``"unknown"``.

    Returns
    -------
    str
        IPOPT's version string, or ``"unknown"`` when a probe solve cannot tell.
    """
    try:
        x = ca.MX.sym("x")
        solver = ca.nlpsol("probe", "ipopt", {"x": x, "f": x**2}, {"print_time": False,
                                                                    "ipopt.print_level": 0})
        return str(solver.stats().get("version", "unknown"))
    except Exception:  # noqa: BLE001 - a version string is best effort only
        return "unknown"


# --------------------------------------------------------------------------- temporaries

#: Our temporary names: ``.<target name>.<pid>.<8 random characters>.tmp`` (tempfile's
#: random part). The pid tells a later run whether the writer is still alive.
_TMP_NAME = re.compile(r"\.(?P<target>.+)\.(?P<pid>\d+)\.[a-z0-9_]{8}\.tmp\Z")
#: The names of earlier versions (no pid): ``.<target name>.<8 random characters>.tmp``.
_OLD_TMP_NAME = re.compile(r"\.(?P<target>.+)\.[a-z0-9_]{8}\.tmp\Z")


def _process_start() -> float:
    """Start time of this process (Unix time, s): temporaries older than it cannot be
    this process's own."""
    try:
        with open("/proc/self/stat", encoding="ascii") as fh:
            # The command name (field 2) may hold spaces; fields after it are plain.
            ticks = int(fh.read().rpartition(")")[2].split()[19])
        with open("/proc/stat", encoding="ascii") as fh:
            boot = next(int(line.split()[1]) for line in fh if line.startswith("btime"))
        return boot + ticks / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError, StopIteration):
        return time.time()


_PROCESS_START = _process_start()


def _alive(pid: int) -> bool:
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except OSError:  # another user's live process
        return True
    return True


def remove_stale_temporaries(directory: str | Path) -> list[Path]:
    """Delete the temporary files that killed writers left in ``directory``.

    Only regular files of this user that match the package's own temporary-name pattern,
    were last modified before this process started, and whose writer process is gone
    (for names that carry its pid) are removed; anything else is left alone.

    Parameters
    ----------
    directory : str or pathlib.Path
        The folder to clean (missing or unreadable folders are ignored).

    Returns
    -------
    list of pathlib.Path
        The files removed.
    """
    removed = []
    try:
        entries = list(os.scandir(directory))
    except OSError:
        return removed
    for entry in entries:
        m = _TMP_NAME.match(entry.name)
        if m is None and _OLD_TMP_NAME.match(entry.name) is None:
            continue
        try:
            st = entry.stat(follow_symlinks=False)
        except OSError:
            continue
        if not stat.S_ISREG(st.st_mode) or st.st_uid != os.getuid():
            continue
        if st.st_mtime >= _PROCESS_START or (m is not None and _alive(int(m["pid"]))):
            continue
        with contextlib.suppress(OSError):
            os.unlink(entry.path)
            removed.append(Path(entry.path))
    return removed


def _umask() -> int:
    """The process umask, read without changing it where the kernel allows."""
    try:
        with open("/proc/self/status", encoding="ascii") as fh:
            for line in fh:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError):
        pass
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def _is_write_failure(exc: BaseException, tmp: str) -> bool:
    """Whether ``exc``, raised while the temporary file ``tmp`` was written, is the machine
    failing to store it (rather than the writer's own error)."""
    if not isinstance(exc, OSError) or isinstance(exc, OutputWriteError):
        return False
    if exc.filename is not None and os.fspath(exc.filename) == tmp:
        return True
    return exc.filename is None and error_errno(exc) in WRITE_ERRNOS


def _fsync(path: str) -> None:
    # Some file systems (NFS, quotas, copy-on-write ones) report a full disk only when the
    # data reaches it: the file must be on disk before it gets the final name.
    fd = os.open(path, os.O_RDONLY | os.O_CLOEXEC)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _temporary(path: Path) -> str:
    """Create the empty temporary file beside ``path``; return its name."""
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.{os.getpid()}.", suffix=".tmp",
                                   dir=path.parent)
        os.close(fd)
    except OSError as exc:
        raise write_error(path, exc) from None
    return tmp


def _finish(tmp: str, path: Path) -> None:
    """Force the written temporary to disk and give it a new file's mode."""
    try:
        _fsync(tmp)
        # mkstemp creates the file 0o600; results are meant to be shared, so they get the
        # mode any new file would (the kernel cache, which must stay private, has its own).
        os.chmod(tmp, 0o666 & ~_umask())
    except OSError as exc:
        raise write_error(path, exc) from None


def _install(tmp: str, path: Path) -> None:
    """Rename the finished temporary to its final name."""
    try:
        os.replace(tmp, path)
    except OSError as exc:
        raise write_error(path, exc, "renaming the finished file into place") from None


def _discard(tmp: str) -> None:
    with contextlib.suppress(OSError):
        os.unlink(tmp)


@contextlib.contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """A temporary path beside ``path`` that is renamed to ``path`` when the block ends.

    The one atomic-write helper of the package: every output goes through it. If the block
    raises (or the process is killed), ``path`` keeps its old contents; the temporary file
    is deleted, or, after a kill, swept up by the next :func:`check_output` in that folder.
    The finished file is forced to disk, gets mode 0o666 minus the umask, like any new
    file, and is renamed into place.

    Parameters
    ----------
    path : str or pathlib.Path
        Final location; its folder is created if needed.

    Yields
    ------
    pathlib.Path
        The temporary file (created empty) to write.

    Raises
    ------
    OutputWriteError
        If the temporary file cannot be created, written (an ``OSError`` of the block that
        concerns it, or a full disk, quota or I/O error), forced to disk or renamed.
    """
    path = Path(path)
    tmp = _temporary(path)
    try:
        try:
            yield Path(tmp)
        except OSError as exc:
            if _is_write_failure(exc, tmp):
                raise write_error(path, exc) from None
            raise
        _finish(tmp, path)
        _install(tmp, path)
    except BaseException:
        _discard(tmp)
        raise


def atomic_write_bytes(path: str | Path, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically (see :func:`atomic_path`).

    Parameters
    ----------
    path : str or pathlib.Path
        The file to write (replaced when it exists).
    data : bytes
        Its complete contents.

    Returns
    -------
    pathlib.Path
        ``path``.

    Raises
    ------
    OutputWriteError
        If the disk is full, a quota is exceeded, the device fails or the rename fails.
    """
    with atomic_path(path) as tmp, open(tmp, "wb") as fh:
        fh.write(data)
    return Path(path)


def atomic_write_text(path: str | Path, text: str) -> Path:
    """Write ``text`` (UTF-8) to ``path`` atomically (see :func:`atomic_path`).

    Parameters
    ----------
    path : str or pathlib.Path
        The file to write (replaced when it exists).
    text : str
        Its complete contents.

    Returns
    -------
    pathlib.Path
        ``path``.
    """
    return atomic_write_bytes(path, text.encode("utf-8"))


def atomic_write_files(texts: dict) -> list[Path]:
    """Write several text files (UTF-8) so that either all of them are replaced or none.

    Each file is written to its temporary name and forced to disk as :func:`atomic_path`
    does; only when all of them are complete are they renamed into place, in order. A
    full disk, a quota or an I/O error leaves every target as it was; a rename that fails
    (rare: the data are on disk by then) leaves the files renamed before it.

    Parameters
    ----------
    texts : dict of (str or pathlib.Path) to str
        Each target's contents, in the order they are written.

    Returns
    -------
    list of pathlib.Path
        The files written, in that order.

    Raises
    ------
    OutputWriteError
        Naming the file that could not be written or renamed.
    """
    staged: list[tuple[str, Path]] = []
    try:
        for target, text in texts.items():
            path = Path(target)
            staged.append((_temporary(path), path))
            tmp = staged[-1][0]
            try:
                with open(tmp, "wb") as fh:
                    fh.write(text.encode("utf-8"))
            except OSError as exc:
                raise write_error(path, exc) from None
            _finish(tmp, path)
        while staged:
            _install(*staged[0])
            staged.pop(0)
    finally:
        for tmp, _ in staged:
            _discard(tmp)
    return [Path(p) for p in texts]


#: Growth step of an HDF5 file built in memory, bytes (HDF5's default, 64 KiB, would
#: reallocate a run file of a few hundred megabytes thousands of times).
_CORE_BLOCK_BYTES = 1 << 20


@contextlib.contextmanager
def atomic_h5(path: str | Path, schema: str, problem_text: str = "") -> Iterator[h5py.File]:
    """Open a new HDF5 file for writing that appears at ``path`` only when complete.

    The file is built in memory (HDF5's core driver, no backing store) and its image is
    written to disk with plain file I/O once the block has finished. HDF5 itself then never
    meets a full disk: a write it cannot complete leaves the library with a file it can
    neither flush nor close, and the process crashes when it exits. The cost is memory:
    about twice the file's size (the file in memory and the copy of its image written
    out), on top of the arrays written.

    Parameters
    ----------
    path : str or pathlib.Path
        Final location; its folder is created if needed.
    schema : str
        Kind and version of the file, e.g. ``"tetherocp.orbit/1"``.
    problem_text : str
        The problem TOML the contents were computed from.

    Yields
    ------
    h5py.File
        The file, with the standard root attributes already set.

    Raises
    ------
    OutputWriteError
        If the file cannot be stored (see :func:`atomic_path`).
    """
    with atomic_path(path) as tmp:
        # Named after the temporary file only so that two files built at once never share
        # a name inside HDF5; nothing is read from or written to that name by HDF5.
        f = h5py.File(tmp, "w", driver="core", backing_store=False,
                      block_size=_CORE_BLOCK_BYTES)
        try:
            f.attrs["schema"] = schema
            for key, value in versions().items():
                f.attrs[key] = value
            f.attrs["created"] = _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds")
            f.attrs["problem"] = problem_text
            yield f
        except BaseException:
            with contextlib.suppress(Exception):
                f.close()
            raise
        # h5py reports a failed flush or close as OSError or RuntimeError, the errno (if
        # any) inside the message; either way the output was not produced.
        try:
            f.flush()
            image = f.id.get_file_image()
        except (OSError, RuntimeError) as exc:
            with contextlib.suppress(Exception):
                f.close()
            raise write_error(path, exc) from None
        try:
            f.close()
        except (OSError, RuntimeError) as exc:
            raise write_error(path, exc) from None
        with open(tmp, "wb") as fh:
            fh.write(image)
        del image


# --------------------------------------------------------------------------- in place


def reserve_space(fd: int, offset: int, nbytes: int, path: str | Path) -> None:
    """Allocate ``nbytes`` of disk space from ``offset`` in the file open as ``fd``.

    Used before a file is changed in place (a sweep appends its finished runs): when the
    space is not there, nothing of the file has been touched yet. The file may grow by up
    to ``nbytes`` (zeros past its end; see :func:`release_space`).

    Parameters
    ----------
    fd : int
        A descriptor of the file open for writing.
    offset : int
        Where the writes will start (the current end of the file's contents), bytes.
    nbytes : int
        How much they may need, bytes.
    path : str or pathlib.Path
        The file (for messages).

    Raises
    ------
    OutputWriteError
        If the space cannot be allocated (full disk, quota, I/O error, size limit).
    """
    try:
        os.posix_fallocate(fd, offset, nbytes)
    except OSError as exc:
        if exc.errno in WRITE_ERRNOS:
            raise write_error(path, exc) from None
        # EINVAL, EOPNOTSUPP: the file system cannot reserve; write without a reservation.


def release_space(fd: int, end: int) -> None:
    """Cut the file open as ``fd`` back to ``end`` bytes if a reservation left it longer.

    Parameters
    ----------
    fd : int
        A descriptor of the file open for writing.
    end : int
        The end of the file's contents, bytes (HDF5: ``f.id.get_filesize()`` after a
        flush, which covers everything HDF5 has written and allocated).
    """
    with contextlib.suppress(OSError):
        if os.fstat(fd).st_size > end:
            os.ftruncate(fd, end)


def abandon_h5(f: h5py.File) -> None:
    """Close an HDF5 file whose write or flush failed, without writing to it again.

    HDF5 cannot close a file whose flush fails: it keeps it open and half-closed, and the
    process crashes at exit when the library tries once more. Pointing the file's
    descriptor at ``/dev/null`` first lets every pending write succeed into nothing, so
    the file and all its objects close. What reached the disk before the failure stays;
    the file may be incomplete.

    Parameters
    ----------
    f : h5py.File
        A file opened with HDF5's default (sec2) driver.
    """
    if not f.id.valid:
        return
    with contextlib.suppress(Exception):
        fd = f.id.get_vfd_handle()
        null = os.open(os.devnull, os.O_RDWR | os.O_CLOEXEC)
        try:
            os.dup2(null, fd)
        finally:
            os.close(null)
    with contextlib.suppress(Exception):
        f.close()


# --------------------------------------------------------------------------- output paths


def _same_file(a: Path, b: Path) -> bool:
    try:
        return os.path.samefile(a, b)
    except OSError:
        return os.path.realpath(a) == os.path.realpath(b)


def _labelled(inputs) -> list[tuple[str, Path]]:
    out = []
    for item in inputs or ():
        label, p = item if isinstance(item, tuple) else ("input", item)
        if p is not None:
            out.append((label, Path(p)))
    return out


def _writable_dir(directory: Path, shown: Path) -> None:
    if not directory.exists():
        raise OutputPathError(f"{shown}: folder {directory} does not exist")
    if not directory.is_dir():
        raise OutputPathError(f"{shown}: {directory} is not a folder")
    if not os.access(directory, os.W_OK | os.X_OK):
        raise OutputPathError(f"{shown}: folder {directory} is not writable")


def check_output(path: str | Path, inputs: Iterable = (), allow_existing: bool = True) -> Path:
    """Check an output file before the work that produces it starts.

    Parameters
    ----------
    path : str or pathlib.Path
        The output file.
    inputs : iterable of path or (label, path)
        The run's inputs (problem or scenario file, reference orbit, guess, sweep base
        files …); the output may be none of them.
    allow_existing : bool
        Whether an existing regular file may be replaced.

    Returns
    -------
    pathlib.Path
        ``path``.

    Raises
    ------
    OutputPathError
        If the folder does not exist or is not writable, the path names a folder, a device,
        a FIFO or a socket (a rename would replace it), an existing file when
        ``allow_existing`` is false, or one of ``inputs``.
    """
    p = Path(path).expanduser()
    if p.name in ("", ".", ".."):
        raise OutputPathError(f"{path}: not a file name")
    _writable_dir(p.parent if str(p.parent) else Path("."), p)
    try:
        st = os.stat(p)
    except FileNotFoundError:
        st = None
    except OSError as exc:
        raise OutputPathError(f"{p}: cannot use as output ({exc.strerror})") from None
    if st is not None:
        if stat.S_ISDIR(st.st_mode):
            raise OutputPathError(f"{p}: is a folder; give a file name")
        if not stat.S_ISREG(st.st_mode):
            raise OutputPathError(f"{p}: is not a regular file (a device, FIFO or socket); "
                                  "refusing to replace it")
        if not allow_existing:
            raise OutputPathError(f"{p}: exists")
        for label, other in _labelled(inputs):
            if other.exists() and _same_file(p, other):
                raise OutputPathError(f"{p}: is the {label} of this run; writing it would "
                                      "destroy it (give another output file)")
    remove_stale_temporaries(p.parent if str(p.parent) else Path("."))
    return p


def check_output_dir(path: str | Path, names: Iterable[str] = (), inputs: Iterable = ()) -> Path:
    """Check an output folder before the work that fills it starts.

    The folder may be missing (it is created later) if its parent exists and is writable;
    an existing one must be a writable folder in which each of ``names`` is a regular file
    or nothing, and none of them one of ``inputs``.

    Parameters
    ----------
    path : str or pathlib.Path
        The output folder.
    names : iterable of str
        The files that will be written into it.
    inputs : iterable of path or (label, path)
        The run's inputs.

    Returns
    -------
    pathlib.Path
        ``path``.

    Raises
    ------
    OutputPathError
        As :func:`check_output`, for the folder and each file in it.
    """
    d = Path(path).expanduser()
    if d.exists():
        _writable_dir(d, d)
        for name in names:
            check_output(d / name, inputs)
    else:
        parent = d.parent
        while not parent.exists() and parent != parent.parent:
            parent = parent.parent
        _writable_dir(parent, d)
    return d


# --------------------------------------------------------------------------- reading


def _check_contents(f: h5py.File, path: Path) -> None:
    """Refuse, before reading data, files that declare too much or point outside."""
    total = 0
    problems: list[str] = []

    def visit(name, link):
        nonlocal total
        if problems:
            return
        if isinstance(link, h5py.ExternalLink):
            problems.append(f"{name} is an external link to {link.filename}")
            return
        if isinstance(link, h5py.SoftLink):
            return
        try:
            obj = f[name]
        except (KeyError, OSError, ValueError) as exc:
            problems.append(f"{name} cannot be opened ({exc})")
            return
        if isinstance(obj, h5py.Dataset):
            if obj.is_virtual or obj.external:
                problems.append(f"{name} reads data from other files")
                return
            shape = obj.shape or ()
            nbytes = math.prod(shape) * max(1, obj.dtype.itemsize)
            if nbytes > MAX_DATASET_BYTES:
                problems.append(f"{name} declares shape {shape} ({nbytes / 1024**3:.3g} GiB)")
            total += nbytes

    try:
        f.visititems_links(visit)
    except (OSError, RuntimeError, ValueError) as exc:
        problems.append(f"cannot list its contents ({exc})")
    if problems:
        raise FileFormatError(f"{path}: refused: {problems[0]}")
    if total > MAX_FILE_BYTES:
        raise FileFormatError(f"{path}: refused: declares {total / 1024**3:.3g} GiB of data")


def check_h5(f: h5py.File, path: str | Path, schema_prefix: str | None = None) -> str:
    """Check an open file's schema and declared contents; return its schema.

    Parameters
    ----------
    f : h5py.File
        The open file.
    path : str or pathlib.Path
        Its path (for messages).
    schema_prefix : str, optional
        The kind expected (``"tetherocp.orbit"``); any tetherocp schema when None.

    Returns
    -------
    str
        The file's ``schema`` attribute.

    Raises
    ------
    FileFormatError
        As :func:`open_h5`.
    """
    path = Path(path)
    schema = f.attrs.get("schema")
    if isinstance(schema, bytes):
        schema = schema.decode("utf-8", "replace")
    if not isinstance(schema, str) or not schema.startswith("tetherocp."):
        raise FileFormatError(f"{path}: not a tetherocp file (no 'schema' attribute)")
    if schema_prefix and not schema.startswith(schema_prefix):
        raise FileFormatError(f"{path}: is a {schema!r} file; expected {schema_prefix}*")
    _check_contents(f, path)
    return schema


def open_h5(path: str | Path, schema_prefix: str | None = None) -> h5py.File:
    """Open a tetherocp HDF5 file for reading, checking its schema and declared sizes.

    Parameters
    ----------
    path : str or pathlib.Path
        The file.
    schema_prefix : str, optional
        The kind expected (``"tetherocp.orbit"``); any tetherocp schema when None.

    Returns
    -------
    h5py.File
        Open read-only; the caller closes it (a ``with`` block).

    Raises
    ------
    FileFormatError
        If the file is missing, not HDF5, not a tetherocp file, of another kind, declares
        datasets larger than :data:`MAX_DATASET_BYTES` (or :data:`MAX_FILE_BYTES` in
        all), or links to data in other files.
    """
    path = Path(path)
    if path.exists() and not path.is_file():
        raise FileFormatError(f"{path}: not a regular file")
    try:
        f = h5py.File(path, "r")
    except (OSError, ValueError) as exc:
        raise FileFormatError(f"{path}: cannot open as HDF5 ({exc})") from None
    try:
        check_h5(f, path, schema_prefix)
    except BaseException:
        f.close()
        raise
    return f


def read_array(group, name: str, path: str | Path, shape: tuple | None = None,
               kinds: str = "fiu", finite: bool = False) -> np.ndarray:
    """Read one dataset after checking that it exists and has the expected kind and shape.

    Parameters
    ----------
    group : h5py.Group
        Where the dataset lives.
    name : str
        Its name in ``group``.
    path : str or pathlib.Path
        The file (for messages).
    shape : tuple of (int or None), optional
        Expected shape; None entries match any length.
    kinds : str
        Allowed NumPy dtype kinds (``"f"`` float, ``"i"``/``"u"`` integer, ``"c"``
        complex).
    finite : bool
        Also require every element to be finite.

    Returns
    -------
    numpy.ndarray
        The dataset's values (a NumPy scalar for a scalar dataset).

    Raises
    ------
    FileFormatError
        Naming the member and what was expected.
    """
    where = f"{path}: {group.name.rstrip('/')}/{name}"
    obj = group.get(name)
    if not isinstance(obj, h5py.Dataset):
        raise FileFormatError(f"{where}: missing dataset")
    if obj.dtype.kind not in kinds:
        raise FileFormatError(f"{where}: has dtype {obj.dtype}; expected numbers")
    if shape is not None:
        actual = obj.shape or ()
        if len(actual) != len(shape) or any(s is not None and s != a
                                            for s, a in zip(shape, actual, strict=True)):
            want = "(" + ", ".join("any" if s is None else str(s) for s in shape) + ")"
            raise FileFormatError(f"{where}: has shape {actual}; expected {want}")
    data = obj[()]
    if finite and not np.all(np.isfinite(data)):
        raise FileFormatError(f"{where}: holds non-finite values (NaN or inf)")
    return data
