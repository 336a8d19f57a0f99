"""Reading inputs and writing outputs without ever destroying a file or leaving half of one.

Writing
-------
Every output goes through :func:`atomic_path`, which yields a temporary name beside the target
and puts the finished file in place:

- a regular file (or a new name) is replaced by a rename, so readers never see half a file;
- a symlink is written through: its target is replaced, the link stays;
- a FIFO, a character or block device (``/dev/stdout``, ``/dev/null``, ``/dev/full``) is written
  into, not replaced;
- ``-`` is standard output.

Inside :func:`output_transaction` (the command line opens one per command) the renames are
deferred to the end, so a command's outputs appear all together or not at all; directories the
transaction created are removed again when it fails. Writes that must land at once (training
checkpoints, which exist to survive a kill) pass ``immediate=True``.

Temporary files are named ``.<name>.<pid>.<random>.sinroute-tmp<suffix>``; a process that is
killed before it can clean up leaves them behind, and the next write into the same folder
removes those whose process is gone.

Folders
-------
:func:`prepare_output_dir` makes an output folder and marks it (``.sinroute``) as written by
sinroute; a folder that holds files sinroute did not write is refused unless the policy
(:func:`output_policy`, ``--force`` on the command line) allows it. :func:`protect_inputs`
registers the inputs of the running command: no output may replace one of them or land inside
an input folder, ``--force`` or not. :func:`locked_dir` keeps two processes from writing one
folder at once.
"""

from __future__ import annotations

import contextlib
import errno
import json
import os
import secrets
import shutil
import stat
import sys
import tempfile
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

from .errors import InputError

STDOUT = "-"
TMP_MARK = ".sinroute-tmp"
FOLDER_MARKER = ".sinroute"
LOCK_NAME = ".sinroute.lock"


# ---- the policy of the running command ---------------------------------------------------------


@dataclass
class _Policy:
    force: bool = False
    protected_files: list[Path] = field(default_factory=list)
    protected_dirs: list[Path] = field(default_factory=list)
    outputs: dict[str, str] = field(default_factory=dict)  # the files outputs go to: the name given for each


_POLICY = _Policy()


@contextlib.contextmanager
def output_policy(*, force: bool = False) -> Iterator[None]:
    """Within the block, folders holding foreign files may be written into when ``force``; the
    inputs registered with :func:`protect_inputs` are forgotten at its end."""
    global _POLICY
    saved, _POLICY = _POLICY, _Policy(force=force)
    try:
        yield
    finally:
        _POLICY = saved


def protect_inputs(files: Iterable = (), dirs: Iterable = ()) -> None:
    """Register inputs of the running command: no output may replace one of the ``files`` or be
    written inside one of the ``dirs`` (an InSite project folder, say)."""
    for path in files:
        if path is not None and str(path) != STDOUT and Path(path).exists():
            check_regular_input(path)
            _POLICY.protected_files.append(Path(path).resolve())
    for path in dirs:
        if path is not None and Path(path).is_dir():
            _POLICY.protected_dirs.append(Path(path).resolve())


def _check_not_input(target: Path, shown: str) -> None:
    resolved = target.resolve()
    for protected in _POLICY.protected_files:
        if resolved == protected or (target.exists() and _same_file(target, protected)):
            raise InputError("is an input of this command; sinroute never writes over its inputs "
                             "(choose another output)", source=shown)
    for folder in _POLICY.protected_dirs:
        if resolved == folder or folder in resolved.parents:
            raise InputError(f"lies inside the input folder {folder}; sinroute never writes into its inputs "
                             f"(choose an output outside it)", source=shown)


def _same_file(a: Path, b: Path) -> bool:
    try:
        return os.path.samefile(a, b)
    except OSError:
        return False


# ---- transactions ----------------------------------------------------------------------------


class _Transaction:
    """Finished temporary files waiting for their rename, and directories made on the way."""

    def __init__(self):
        self.pending: list[tuple[Path, str, str]] = []  # (temporary file, target, shown name)
        self.created_dirs: list[Path] = []

    def commit(self) -> None:
        pending, self.pending = self.pending, []
        for index, (tmp, target, shown) in enumerate(pending):
            try:
                _put_in_place(tmp, target, shown)
            except BaseException:
                for later, _, _ in pending[index + 1:]:
                    _unlink_quietly(later)
                raise
        self.created_dirs = []

    def rollback(self) -> None:
        for tmp, _, _ in self.pending:
            _unlink_quietly(tmp)
        self.pending = []
        for folder in reversed(self.created_dirs):
            shutil.rmtree(folder, ignore_errors=True)  # made by this command: everything in it is ours
        self.created_dirs = []


_TRANSACTIONS: list[_Transaction] = []


@contextlib.contextmanager
def output_transaction() -> Iterator[_Transaction]:
    """All outputs written inside the block appear at its end, or (on an exception) none does."""
    transaction = _Transaction()
    _TRANSACTIONS.append(transaction)
    try:
        yield transaction
        _TRANSACTIONS.pop()
        transaction.commit()
    except BaseException:
        if _TRANSACTIONS and _TRANSACTIONS[-1] is transaction:
            _TRANSACTIONS.pop()
        transaction.rollback()
        raise


@contextlib.contextmanager
def outside_transaction() -> Iterator[None]:
    """Writes inside the block land at once, even within an :func:`output_transaction`: a task
    of a batch run in this process (the serial executor) writes its own files as it would in a
    worker process of its own."""
    saved = _TRANSACTIONS[:]
    _TRANSACTIONS.clear()
    try:
        yield
    finally:
        _TRANSACTIONS[:] = saved


def _make_dirs(folder: Path, shown: str, *, keep: bool = False) -> None:
    """``folder`` and its missing parents; the topmost one made is recorded for a rollback
    unless ``keep``."""
    missing = []
    probe = folder
    while not probe.exists():
        if probe.is_symlink():  # a dangling link: do not create where it points
            raise InputError("is a broken symbolic link", source=str(probe))
        missing.append(probe)
        probe = probe.parent
    if not probe.is_dir():
        raise InputError(f"{probe} is a file, not a folder", source=shown)
    if not missing:
        return
    folder.mkdir(parents=True, exist_ok=True)
    if _TRANSACTIONS and not keep:
        _TRANSACTIONS[-1].created_dirs.append(missing[-1])


# ---- writing ---------------------------------------------------------------------------------


def is_special(path: str | os.PathLike) -> bool:
    """Whether ``path`` (following links) exists and is not a regular file or a folder: a FIFO,
    a device such as ``/dev/null``, a socket."""
    try:
        mode = os.stat(path).st_mode
    except OSError:
        return False
    return not (stat.S_ISREG(mode) or stat.S_ISDIR(mode))


def _resolve_target(path: str | os.PathLike) -> tuple[str, str]:
    """(where the data goes, the name to show): ``-``, a special file, or the regular file a
    (possibly symlinked) path names."""
    shown = str(path)
    if shown == STDOUT:
        return STDOUT, "standard output"
    target = Path(path)
    if target.is_dir():
        raise InputError("is a folder; give a file name", source=shown)
    if is_special(target):
        return str(target), shown
    if target.is_symlink():
        if not target.exists():
            raise InputError("is a broken symbolic link", source=shown)
        target = Path(os.path.realpath(target))  # replace the link's target, keep the link
    return str(target), shown


def _put_in_place(tmp: Path, target: str, shown: str) -> None:
    """Move a finished temporary file to ``target``: a rename for regular files, a copy into
    standard output and special files."""
    try:
        if target == STDOUT:
            if sys.stdout is None:
                raise OSError(errno.EBADF, "is closed", "standard output")
            sys.stdout.flush()
            with open(tmp, "rb") as source:
                shutil.copyfileobj(source, sys.stdout.buffer)
            sys.stdout.buffer.flush()
        elif is_special(Path(target)):
            with open(tmp, "rb") as source, open(target, "wb") as sink:
                shutil.copyfileobj(source, sink)
        else:
            umask = os.umask(0)
            os.umask(umask)
            os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes 0600; outputs get the usual mode
            os.replace(tmp, target)
    except OSError as exc:
        if exc.filename is None:
            exc.filename = shown
        raise
    finally:
        _unlink_quietly(tmp)


def _unlink_quietly(path: Path) -> None:
    with contextlib.suppress(FileNotFoundError):
        os.unlink(path)


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def remove_stale_temporaries(folder: str | os.PathLike) -> int:
    """Delete temporary files in ``folder`` left by sinroute processes that no longer run."""
    removed = 0
    try:
        entries = list(os.scandir(folder))
    except OSError:
        return 0
    for entry in entries:
        name = entry.name
        if not (name.startswith(".") and TMP_MARK in name):
            continue
        parts = name[: name.index(TMP_MARK)].rsplit(".", 2)
        if len(parts) != 3 or not parts[1].isdigit():
            continue
        if not _pid_alive(int(parts[1])):
            with contextlib.suppress(OSError):
                os.unlink(entry.path)
                removed += 1
    return removed


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike, *, immediate: bool = False, suffix: str | None = None) -> Iterator[Path]:
    """Yield a temporary path to write the output ``path`` to; put it in place on success.

    The temporary file keeps the suffix of ``path`` (or ``suffix``, for ``-`` and special files,
    which have none) so that writers which choose the format from the suffix (numpy) still do. ``path`` may be ``-`` (standard output), a
    symlink (written through) or a special file (written into); see the module docstring. Inside
    an :func:`output_transaction` the file is put in place when the transaction ends, unless
    ``immediate``.
    """
    target, shown = _resolve_target(path)
    if target == STDOUT:
        folder = Path(tempfile.gettempdir())
    else:
        _check_not_input(Path(target), shown)
        _same_output_twice(target, shown)
        folder = Path(target).parent
        suffix = Path(target).suffix if suffix is None else suffix
        if is_special(Path(target)):
            folder = Path(tempfile.gettempdir())  # /dev is not ours to write temporaries into
        else:
            _make_dirs(folder, shown)
    remove_stale_temporaries(folder)
    name = Path(target).name if target != STDOUT else "stdout"
    fd, tmp = tempfile.mkstemp(prefix=f".{name}.{os.getpid()}.{secrets.token_hex(3)}",
                               suffix=f"{TMP_MARK}{suffix or ''}", dir=folder)
    os.close(fd)
    tmp_path = Path(tmp)
    try:
        yield tmp_path
    except BaseException:
        _unlink_quietly(tmp_path)
        raise
    if _TRANSACTIONS and not immediate:
        _TRANSACTIONS[-1].pending.append((tmp_path, target, shown))
    else:
        _put_in_place(tmp_path, target, shown)


def _same_output_twice(target: str, shown: str) -> None:
    """Refuse a second output of the running command to one regular file (two names for it, one
    a symlink to the other): one would silently replace the other."""
    if target == STDOUT or is_special(Path(target)):
        return
    target = os.path.realpath(target)
    for _, other, other_shown in (_TRANSACTIONS[-1].pending if _TRANSACTIONS else ()):
        if os.path.realpath(other) == target and other_shown != shown:
            raise InputError(f"is the same file as the output {other_shown} of this command; give each output a "
                             f"file of its own", source=shown)
    checked = _POLICY.outputs.setdefault(target, shown)
    if checked != shown:
        raise InputError(f"is the same file as the output {checked} of this command; give each output a file of "
                         f"its own", source=shown)


def check_output(path: str | os.PathLike) -> None:
    """Refuse an output path before any work is done: a folder, a path under a file, a broken
    link, or an input of the command (see :func:`protect_inputs`)."""
    target, shown = _resolve_target(path)
    if target == STDOUT:
        return
    _check_not_input(Path(target), shown)
    _same_output_twice(target, shown)
    probe = Path(target).parent
    while not probe.exists():
        probe = probe.parent
    if not probe.is_dir():
        raise InputError(f"{probe} is a file, not a folder", source=shown)


def write_bytes_atomic(path: str | os.PathLike, data: bytes, *, immediate: bool = False) -> None:
    """Write ``data`` to ``path`` through a temporary file (see :func:`atomic_path`)."""
    with atomic_path(path, immediate=immediate) as tmp:
        tmp.write_bytes(data)


def write_text_atomic(path: str | os.PathLike, text: str, *, immediate: bool = False) -> None:
    """Write ``text`` (UTF-8) to ``path`` through a temporary file (see :func:`atomic_path`)."""
    write_bytes_atomic(path, text.encode("utf-8"), immediate=immediate)


def json_safe(value):
    """``value`` with every non-finite float (NaN, +-inf) replaced by None, ready for
    ``json.dumps(..., allow_nan=False)``; tuples become lists, numpy scalars plain numbers."""
    import math

    import numpy as np

    if isinstance(value, dict):
        return {str(k): json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_safe(v) for v in value]
    if isinstance(value, np.ndarray):
        return json_safe(value.tolist())
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        return float(value) if math.isfinite(value) else None
    if isinstance(value, os.PathLike):
        return str(value)
    return value


def json_text(value, indent: int | None = 2) -> str:
    """JSON of ``value`` with null for non-finite numbers (JSON has no NaN or Infinity)."""
    return json.dumps(json_safe(value), indent=indent, allow_nan=False)


def write_json_atomic(path: str | os.PathLike, value, *, immediate: bool = False) -> None:
    """``value`` as JSON (non-finite numbers as null) to ``path``, atomically."""
    write_text_atomic(path, json_text(value) + "\n", immediate=immediate)


# ---- output folders --------------------------------------------------------------------------


def prepare_output_dir(path: str | os.PathLike, *, what: str = "output folder", keep: bool = False) -> Path:
    """Make the output folder ``path`` (or accept an existing one) and mark it as sinroute's.

    An existing folder is accepted when it is empty, already marked (sinroute wrote it), or the
    policy says ``force``; one that holds files sinroute did not write is refused, so that no
    real data (an InSite project's outputs, say) is ever mixed with or replaced by ours. A new
    folder is removed again if the command fails, unless ``keep`` (a training run, whose
    checkpoints exist to be resumed).
    """
    folder = Path(path)
    shown = str(path)
    if str(path) == STDOUT:
        raise InputError(f"an {what} cannot be standard output", source=shown)
    if folder.exists() and not folder.is_dir():
        raise InputError(f"is a file; the {what} must be a folder", source=shown)
    _check_not_input(folder, shown)
    resolved = folder.resolve()
    for protected in _POLICY.protected_files:
        if resolved in protected.parents:
            raise InputError(f"holds {protected}, an input of this command; sinroute never writes an output folder "
                             f"around its inputs (choose another folder)", source=shown)
    if folder.is_dir():
        marker = folder / FOLDER_MARKER
        entries = [e for e in os.listdir(folder) if TMP_MARK not in e and e != LOCK_NAME]
        if entries and not marker.is_file() and not _POLICY.force:
            example = sorted(entries)[0]
            raise InputError(f"holds files sinroute did not write (e.g. {example!r}); choose a new or empty "
                             f"folder, or pass --force to write into it anyway", source=shown)
        if marker.is_file():
            return folder
    else:
        _make_dirs(folder, shown, keep=keep)
    write_text_atomic(folder / FOLDER_MARKER, json.dumps({"written_by": "sinroute"}) + "\n", immediate=True)
    return folder


def is_sinroute_dir(path: str | os.PathLike) -> bool:
    """Whether ``path`` is a folder sinroute made (it holds the marker file)."""
    return (Path(path) / FOLDER_MARKER).is_file()


@contextlib.contextmanager
def locked_dir(path: str | os.PathLike, *, what: str = "folder") -> Iterator[None]:
    """Hold an exclusive lock on the folder ``path`` for the block; another process that wants
    it at the same time gets an InputError instead of writing into it too."""
    import fcntl

    lock_file = Path(path) / LOCK_NAME
    handle = open(lock_file, "a+")
    try:
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as exc:
            if exc.errno in (errno.EAGAIN, errno.EACCES):
                raise InputError(f"another sinroute process is writing this {what} right now; wait for it "
                                 f"or choose another", source=str(path)) from None
            raise
        yield
    finally:
        handle.close()


# ---- reading ---------------------------------------------------------------------------------


#: Most bytes of a text input (JSON, TOML, CSV, XML, an InSite file) that sinroute reads into
#: memory; larger files are refused before they are read.
MAX_TEXT_INPUT_BYTES = 1 << 30


def _special_kind(mode: int) -> str | None:
    if stat.S_ISFIFO(mode):
        return "a FIFO (named pipe)"
    if stat.S_ISCHR(mode) or stat.S_ISBLK(mode):
        return "a device"
    if stat.S_ISSOCK(mode):
        return "a socket"
    return None


def check_regular_input(path: str | os.PathLike, *, label: str | None = None) -> None:
    """Refuse an input that exists but is a FIFO, a device or a socket: reading one may never end
    (a FIFO waits for a writer, ``/dev/zero`` never ends), so sinroute reads inputs from regular
    files only."""
    try:
        mode = os.stat(path).st_mode
    except (OSError, ValueError):
        return  # missing or unreadable: the reader says so
    kind = _special_kind(mode)
    if kind is not None:
        raise InputError(f"is {kind}, not a regular file; sinroute reads its inputs from regular files "
                         f"(copy the data into a file first)", source=label or str(path))


def require_file(path: str | os.PathLike, *, label: str | None = None) -> Path:
    """``path`` as a Path if it is a readable, non-empty regular file; else the
    :class:`InputError` users see."""
    path = Path(path)
    source = label or str(path)
    try:
        info = path.stat()
    except (FileNotFoundError, NotADirectoryError):
        raise InputError("no such file", source=source) from None
    except (OSError, ValueError) as exc:  # a folder on the way that may not be entered, a NUL in the name
        raise InputError(f"cannot read the file ({getattr(exc, 'strerror', None) or exc})", source=source) from None
    if stat.S_ISDIR(info.st_mode):
        raise InputError("is a folder, not a file", source=source)
    check_regular_input(path, label=source)
    if info.st_size == 0:
        raise InputError("the file is empty", source=source)
    if not os.access(path, os.R_OK):
        raise InputError("cannot read the file (permission denied)", source=source)
    return path


def read_bytes(path: str | os.PathLike, *, label: str | None = None, max_bytes: int = MAX_TEXT_INPUT_BYTES) -> bytes:
    """The bytes of a file :func:`require_file` accepts, at most ``max_bytes`` of them (a larger
    file is refused before it is read); a read that fails anyway is an InputError too."""
    path = require_file(path, label=label)
    source = label or str(path)
    try:
        with path.open("rb") as handle:
            size = os.fstat(handle.fileno()).st_size
            if size > max_bytes:
                raise InputError(f"is {size / 2 ** 20:.0f} MiB; sinroute reads files of this kind up to "
                                 f"{max_bytes / 2 ** 20:.0f} MiB", source=source)
            data = handle.read(max_bytes + 1)
    except OSError as exc:
        raise InputError(f"cannot read the file ({exc.strerror or exc})", source=source) from None
    if len(data) > max_bytes:  # grew while being read
        raise InputError(f"holds more than {max_bytes / 2 ** 20:.0f} MiB", source=source)
    return data


def available_memory_bytes() -> float:
    """Memory this process can take now [bytes]: MemAvailable of /proc/meminfo (else the
    physical memory), and no more than the address-space limit (``ulimit -v``) leaves."""
    have = None
    try:
        with open("/proc/meminfo") as handle:
            for line in handle:
                if line.startswith("MemAvailable:"):
                    have = float(line.split()[1]) * 1024.0
                    break
    except OSError:
        pass
    if have is None:
        have = float(os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES"))
    try:
        import resource

        soft, _ = resource.getrlimit(resource.RLIMIT_AS)
        if soft != resource.RLIM_INFINITY:
            with open("/proc/self/statm") as handle:
                used = float(handle.read().split()[0]) * os.sysconf("SC_PAGE_SIZE")
            have = min(have, max(0.0, soft - used))
    except (OSError, ValueError, ImportError):
        pass
    return have


def read_npz(path: str | os.PathLike, check_header=None, *, what: str = "archive",
             max_members: int = 64) -> dict:
    """The arrays of an ``.npz`` file, read without ever unpickling and without trusting it.

    Before any array is read, every member's ``.npy`` header is read and checked: a member that
    is not ``<name>.npy``, holds objects (pickles), or declares more data than the archive
    says it holds is refused; ``check_header(headers)`` (``{name: (shape, dtype)}``) may refuse
    shapes that disagree with each other; and the total the headers declare must fit in
    memory (:func:`available_memory_bytes`). Only then are the arrays read, each at most its
    declared size (a zip member cannot inflate past its recorded size). Every failure is an
    InputError naming the file."""
    import zipfile
    import zlib

    import numpy as np

    path = require_file(path)
    source = str(path)

    def refuse(why: str):
        return InputError(f"not a {what} ({why})", source=source)

    try:
        archive = zipfile.ZipFile(path)
    except zipfile.BadZipFile as exc:
        raise refuse(f"not a zip archive: {exc}; a plain .npy holds one array, a channel map is an .npz") from None
    except (OSError, ValueError, EOFError, NotImplementedError) as exc:  # a damaged central directory
        raise refuse(f"unreadable zip archive: {exc}") from None
    with archive:
        infos = archive.infolist()
        if len(infos) > max_members:
            raise refuse(f"{len(infos)} members; at most {max_members}")
        headers, total = {}, 0
        for info in infos:
            name = info.filename
            if not name.endswith(".npy") or "/" in name or name[:-4] in headers:
                raise refuse(f"member {name!r} is not one <name>.npy array")
            try:
                with archive.open(info) as member:
                    version = np.lib.format.read_magic(member)
                    if version == (1, 0):
                        shape, fortran, dtype = np.lib.format.read_array_header_1_0(member)
                    elif version in ((2, 0), (3, 0)):
                        shape, fortran, dtype = np.lib.format.read_array_header_2_0(member)
                    else:
                        raise ValueError(f"npy format {version}")
            except (ValueError, OSError, EOFError, zipfile.BadZipFile, zlib.error, NotImplementedError,
                    RuntimeError, SyntaxError, OverflowError) as exc:
                raise refuse(f"member {name!r} has no valid .npy header: {' '.join(str(exc).split())[:160]}") from None
            if dtype.hasobject or dtype.kind not in "biufU":
                raise refuse(f"member {name!r} holds {dtype} data; sinroute reads numbers and text, never objects")
            count = 1
            for n in shape:
                count *= int(n)
            nbytes = count * dtype.itemsize
            if nbytes > info.file_size:
                raise refuse(f"member {name!r} declares {shape} of {dtype} ({nbytes} bytes) but holds "
                             f"{info.file_size} bytes")
            headers[name[:-4]] = (tuple(int(n) for n in shape), dtype)
            total += nbytes
        if check_header is not None:
            try:
                check_header(headers)
            except InputError as exc:
                raise InputError(str(exc), source=source) from None
        have = available_memory_bytes()
        if total > 0.8 * have:
            raise refuse(f"its arrays need {total / 1e9:.2f} GB and {have / 1e9:.2f} GB of memory are available")
        arrays = {}
        try:
            for info in infos:
                with archive.open(info) as member:
                    arrays[info.filename[:-4]] = np.lib.format.read_array(member, allow_pickle=False)
        except (ValueError, OSError, EOFError, zipfile.BadZipFile, zlib.error, NotImplementedError) as exc:
            raise refuse(f"damaged: {' '.join(str(exc).split())[:160]}") from None
    return arrays
