"""Output files: checked before the work, staged beside the target, renamed into place.

A command names its outputs first (:func:`check_outputs`), so that a path it could not write
fails before any work. Writing then goes through :func:`staged_file` / :func:`staged_dir`:
the data go to a hidden staging name on the target's own file system and are renamed into
place only when complete. An OS error while writing (no space, read-only file system,
permission denied, ...) becomes an :class:`OutputError` naming the target, and the staged
data and any folders created for them are removed. Staging names carry the writer's host and
pid; one left behind by a killed process is removed by the next write into the same folder.
"""

from __future__ import annotations

import contextlib
import errno
import hashlib
import json
import math
import os
import re
import secrets
import shutil
import socket
import stat
import zipfile
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import OutputError, ParameterError
from ..model.parameters import MAX_INPUT_BYTES

WRITE_ERRNOS = frozenset({
    errno.ENOSPC, errno.EDQUOT, errno.EFBIG, errno.EROFS, errno.EACCES, errno.EPERM,
    errno.EIO, errno.EXDEV, errno.EISDIR, errno.ENOTDIR, errno.ENAMETOOLONG, errno.ELOOP,
})
"""errno values of an OSError that mean "this output cannot be written"."""

HOST_TAG = hashlib.sha1(socket.gethostname().encode()).hexdigest()[:8]
"""Eight hex digits naming this host in staging names (pids are only unique per host)."""

RECORDING_MIN_FREE_BYTES = 1 << 20
"""Free space (bytes) a Rerun recording needs before it is started, at the least. rerun-sdk
0.41 can hang instead of failing when the disk fills while it writes (seen in
``RecordingStream.save`` writing the blueprint, its first kB, and once later), so a command
also asks for the recording's estimated size (see recording_free_bytes)."""
FILE_MIN_FREE_BYTES = 1 << 20
"""Free space (bytes) asked for, before the work, per file a command writes into a folder
(its figures, tables and reports are at most a few hundred kB each)."""

STAGING_MARKER = ".maglev-twin-staging"
"""File inside a staging folder holding "<host tag> <pid>": proof that the folder is ours."""

_STAGING_NAME = re.compile(r"^\..*\.maglev-(?P<host>[0-9a-f]{8})-(?P<pid>[0-9]+)-[0-9a-f]{8}"
                           r"(\.[^.]*)?$")
_NAME_KEEP = 120  # characters of the target name kept in a staging name (NAME_MAX is 255)
_swept: set[str] = set()  # folders this process has already cleaned of stale staging


class WriteError(OutputError):
    """Writing `path` failed (an OS error while writing, e.g. no space left)."""

    def __init__(self, path: Path, problem: str) -> None:
        super().__init__(f"{path}: cannot write: {problem}")
        self.path, self.problem = path, problem


@dataclass(frozen=True)
class OutputFile:
    """A file a command will write: the option that names it, its path, and the free space
    (bytes) its writer needs before it starts."""

    option: str
    path: Path
    min_free_bytes: int = FILE_MIN_FREE_BYTES

    @property
    def free_bytes_needed(self) -> int:
        """min_free_bytes (as OutputFolder.free_bytes_needed)."""
        return self.min_free_bytes

    @property
    def inodes_needed(self) -> int:
        """File-system entries (inodes) it takes: the file itself (staged, then renamed)."""
        return 1


@dataclass(frozen=True)
class OutputFolder:
    """A folder a command will write, with the names of the files it puts there and the free
    space (bytes) it needs before it starts (None: FILE_MIN_FREE_BYTES per file)."""

    option: str
    path: Path
    files: tuple[str, ...]
    min_free_bytes: int | None = None
    more_entries: int = 0  # files and folders it writes besides `files` (a sweep's chunks)

    @property
    def free_bytes_needed(self) -> int:
        """min_free_bytes, or FILE_MIN_FREE_BYTES for each file named."""
        return len(self.files) * FILE_MIN_FREE_BYTES if self.min_free_bytes is None \
            else self.min_free_bytes

    @property
    def inodes_needed(self) -> int:
        """File-system entries (inodes) it takes: its files, their staging folder and
        more_entries."""
        return len(self.files) + 1 + self.more_entries


# ---- checks before the work


def _nearest_existing(path: Path) -> Path:
    """`path` or its closest ancestor that exists."""
    while not os.path.lexists(path) and path != path.parent:
        path = path.parent
    return path


def _cannot_write_reason(folder: Path) -> str | None:
    """Why nothing can be created in the existing `folder`, or None if it can."""
    if not folder.is_dir():
        return "not a folder"
    if os.access(folder, os.W_OK | os.X_OK):
        return None
    with contextlib.suppress(OSError):
        if os.statvfs(folder).f_flag & os.ST_RDONLY:
            return "read-only file system"
    return "permission denied"


def _check_creatable(option: str, folder: Path) -> None:
    """`folder` exists and is writable, or can be created under a writable ancestor."""
    base = _nearest_existing(folder)
    reason = _cannot_write_reason(base)
    if reason == "not a folder":
        raise OutputError(f"{option}: {base} is not a folder")
    if reason is not None:
        raise OutputError(f"{option}: cannot write in {base}: {reason}")


def _fs_stats(path: Path) -> os.statvfs_result | None:
    """statvfs of the file system holding the existing `path`, or None where it cannot be
    told."""
    try:
        return os.statvfs(path)
    except OSError:
        return None


def _free_bytes(st: os.statvfs_result) -> int:
    """Bytes this user can still write on the file system `st` describes."""
    return (st.f_bfree if os.geteuid() == 0 else st.f_bavail) * st.f_frsize


def _check_free(option: str, folder: Path, min_free_bytes: int, inodes: int) -> None:
    """At least `min_free_bytes` and `inodes` file-system entries free where `folder` is (or
    will be); no check where the file system does not say."""
    if min_free_bytes <= 0 and inodes <= 0:
        return
    home = _nearest_existing(folder)
    st = _fs_stats(home)
    if st is None:
        return
    free = _free_bytes(st)
    free_inodes = st.f_ffree if os.geteuid() == 0 else st.f_favail
    lacks_inodes = st.f_files > 0 and free_inodes < inodes  # f_files 0: not counted (btrfs)
    if free >= min_free_bytes and not lacks_inodes:
        return
    if st.f_blocks == 0:
        raise OutputError(f"{option}: {home} is on a file system with no storage (such as /proc"
                          " or /sys): files cannot be written there")
    if lacks_inodes:
        raise OutputError(f"{option}: {os.strerror(errno.ENOSPC)} in {home}: {free_inodes} "
                          f"file entries (inodes) free, {inodes} needed")
    whole = st.f_blocks * st.f_frsize
    beyond = (f", more than the whole file system holds ({whole / 2**20:.3g} MiB)"
              if min_free_bytes > whole else "")
    raise OutputError(f"{option}: {os.strerror(errno.ENOSPC)} in {home}: "
                      f"{free / 2**20:.3g} MiB free, {min_free_bytes / 2**20:.3g} MiB needed"
                      f"{beyond}")


def recording_free_bytes(series_bytes: int, rrd: Path, others: tuple[Path, ...] = ()) -> int:
    """Free space (bytes) to ask for before writing a recording of time series holding
    `series_bytes` bytes to `rrd`: that much (a recording is smaller than its arrays: 0.67-0.83
    of them, measured), as much again for each of `others` (written next from the same
    arrays) on the same file system, and RECORDING_MIN_FREE_BYTES at the least."""
    shared = sum(same_file_system(rrd, other) for other in others)
    return max(RECORDING_MIN_FREE_BYTES, series_bytes * (1 + shared))


def _device(path: Path) -> int | None:
    """The file system (st_dev) that `path`, existing or to be created, lies on: a symlink at
    `path` itself counts where it stands (a staged write replaces the link, dangling or not);
    None where that cannot be told (a dangling link above it, which check_outputs refuses)."""
    near = _nearest_existing(path)
    try:
        return (os.lstat(near) if near == path else os.stat(near)).st_dev
    except OSError:
        return None


def same_file_system(a: Path, b: Path) -> bool:
    """Whether paths `a` and `b` (existing or to be created) lie on one known file system."""
    device = _device(a)
    return device is not None and device == _device(b)


_SPECIAL_KINDS = ((stat.S_ISCHR, "a character device"), (stat.S_ISBLK, "a block device"),
                  (stat.S_ISFIFO, "a FIFO"), (stat.S_ISSOCK, "a socket"))


def _check_not_special(option: str, path: Path) -> None:
    """Refuse an existing `path` (followed if a symlink) that is not a regular file or folder:
    the staged rename would replace a device node, FIFO or socket with a file."""
    try:
        mode = os.stat(path).st_mode
    except OSError:
        return  # absent (or a dangling symlink): a new file is created
    for test, kind in _SPECIAL_KINDS:
        if test(mode):
            raise OutputError(f"{option}: {path} is {kind}, not a regular file")


def _check_file(out: OutputFile) -> None:
    if out.path.is_dir():
        raise OutputError(f"{out.option}: {out.path} is a folder, expected a file name")
    _check_not_special(out.option, out.path)
    _check_creatable(out.option, out.path.parent)
    _check_free(out.option, out.path.parent, out.min_free_bytes, out.inodes_needed)


def _check_folder(out: OutputFolder) -> None:
    if os.path.lexists(out.path) and not out.path.is_dir():
        raise OutputError(f"{out.option}: {out.path} exists and is not a folder")
    _check_creatable(out.option, out.path if out.path.is_dir() else out.path.parent)
    for name in out.files:
        if (out.path / name).is_dir():
            raise OutputError(f"{out.option}: {out.path / name} is a folder, and this command "
                              "writes a file of that name")
        _check_not_special(out.option, out.path / name)
    _check_free(out.option, out.path, out.free_bytes_needed, out.inodes_needed)


def check_outputs(*outputs: OutputFile | OutputFolder) -> None:
    """Refuse, with an OutputError, any output the command could not write (call it before the
    work): a folder where a file goes or the reverse, a device, FIFO or socket where a file
    goes, an unwritable or read-only place, a path below a file, or two outputs of the command
    at one path."""
    files: list[tuple[Path, str, Path]] = []  # (resolved, option, path as given)
    folders: list[tuple[Path, str, Path]] = []
    for out in outputs:
        if isinstance(out, OutputFile):
            _check_file(out)
            files.append((Path(os.path.realpath(out.path)), out.option, out.path))
        else:
            _check_folder(out)
            folder = Path(os.path.realpath(out.path))
            folders.append((folder, out.option, out.path))
            files += [(folder / name, out.option, out.path / name) for name in out.files]
    for n, (resolved, option, path) in enumerate(files):
        for other, other_option, other_path in files[:n]:
            if resolved == other:
                raise OutputError(f"{option}: {path} is also written by {other_option} "
                                  f"({other_path})")
        for folder, folder_option, folder_path in folders:
            if resolved == folder:
                raise OutputError(f"{option}: {path} is the {folder_option} folder "
                                  f"({folder_path})")
    for resolved, option, path in files:
        for target, target_option, target_path in folders + files:
            if resolved in target.parents:
                raise OutputError(f"{target_option}: {target_path} lies below {path}, a file "
                                  f"this command writes ({option})")
    _check_free_together(outputs)


def _check_free_together(outputs: tuple[OutputFile | OutputFolder, ...]) -> None:
    """The outputs that share a file system need their free space together (each was checked
    alone): refused naming the first of them."""
    shared: dict[int, list[tuple[OutputFile | OutputFolder, Path]]] = {}
    for out in outputs:
        home = out.path.parent if isinstance(out, OutputFile) else out.path
        device = _device(home)
        if device is not None:
            shared.setdefault(device, []).append((out, home))
    for group in shared.values():
        need = sum(out.free_bytes_needed for out, _ in group)
        inodes = sum(out.inodes_needed for out, _ in group)
        if len(group) > 1:
            _check_free(" and ".join(out.option for out, _ in group), group[0][1], need, inodes)


# ---- staging


def _alive(pid: int) -> bool:
    """Whether process `pid` exists on this host (a process of another user counts)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _stale(entry: os.DirEntry[str]) -> bool:
    """A staging file or folder of ours whose writer, on this host, is dead."""
    match = _STAGING_NAME.match(entry.name)
    if match is None or match["host"] != HOST_TAG:
        return False
    pid = int(match["pid"])
    if pid == os.getpid() or _alive(pid):
        return False
    if entry.is_dir(follow_symlinks=False):
        try:
            marker = Path(entry.path, STAGING_MARKER).read_text().split()
        except OSError:
            return False
        return marker == [HOST_TAG, str(pid)]
    return entry.is_file(follow_symlinks=False)


def remove_stale_staging(folder: Path) -> list[Path]:
    """Remove staging left in `folder` by killed writers (once per folder and process);
    returns what was removed."""
    key = os.path.realpath(folder)
    if key in _swept:
        return []
    _swept.add(key)
    removed = []
    with contextlib.suppress(OSError), os.scandir(folder) as entries:
        for entry in entries:
            if _stale(entry):
                if entry.is_dir(follow_symlinks=False):
                    shutil.rmtree(entry.path, ignore_errors=True)
                else:
                    with contextlib.suppress(OSError):
                        os.unlink(entry.path)
                removed.append(Path(entry.path))
    return removed


def _staging_name(target: Path) -> str:
    name = Path(os.path.abspath(target)).name[:_NAME_KEEP] or "output"
    suffix = target.suffix if target.suffix and len(target.suffix) < 16 else ""
    return f".{name}.maglev-{HOST_TAG}-{os.getpid()}-{secrets.token_hex(4)}{suffix}"


def _make_folders(folder: Path, created: list[Path]) -> None:
    """mkdir -p `folder`, appending each folder it creates to `created` (outermost first)."""
    missing = []
    while not os.path.lexists(folder) and folder != folder.parent:
        missing.append(folder)
        folder = folder.parent
    for path in reversed(missing):
        os.mkdir(path)
        created.append(path)


def _remove_folders(created: list[Path]) -> None:
    for path in reversed(created):
        with contextlib.suppress(OSError):
            os.rmdir(path)


def _no_space_left(folder: Path) -> bool:
    """True if the file system holding `folder` has no free block left for this user."""
    st = _fs_stats(_nearest_existing(folder))
    return st is not None and _free_bytes(st) == 0


def _restated(path: Path, problem: str, tmp: Path | None, target: Path) -> WriteError:
    """A WriteError about `path`; a path inside the staging `tmp` is restated for `target`."""
    if tmp is not None and path.is_relative_to(tmp):
        path = target.joinpath(path.relative_to(tmp))
    return WriteError(path, problem)


def _failure(exc: BaseException, target: Path, folder: Path, tmp: Path | None
             ) -> BaseException:
    """What to raise for `exc`, raised while writing `target` staged as `tmp` in `folder`: a
    WriteError for a file-system problem, else `exc` itself. A library that reports a full
    disk with its own exception type is recognised by the file system having no free block
    left (so call this before the staged data are removed)."""
    if isinstance(exc, WriteError):
        return _restated(exc.path, exc.problem, tmp, target)
    if isinstance(exc, OutputError) or not isinstance(exc, Exception):
        return exc
    if isinstance(exc, OSError) and exc.errno in WRITE_ERRNOS:
        where = Path(exc.filename) if isinstance(exc.filename, str) else target
        return _restated(where, os.strerror(exc.errno), tmp, target)
    if _no_space_left(folder):
        return WriteError(target, os.strerror(errno.ENOSPC))
    return exc


@contextlib.contextmanager
def staged_file(path: str | Path, min_free_bytes: int = 0) -> Iterator[Path]:
    """Yield a staging path beside `path` (same folder, hence same file system); on success it
    is renamed to `path`; on failure it and any folder made for it are removed, and OS errors
    are raised as OutputError. Less than `min_free_bytes` free there is such an error."""
    path = Path(path)
    created: list[Path] = []
    tmp: Path | None = None
    try:
        _check_free(str(path), path.parent, min_free_bytes, 1)
        _make_folders(path.parent, created)
        remove_stale_staging(path.parent)
        tmp = path.parent / _staging_name(path)
        os.close(os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666))
        yield tmp
        os.replace(tmp, path)
    except BaseException as exc:
        error = _failure(exc, path, path.parent, tmp)
        if tmp is not None:
            with contextlib.suppress(OSError):
                os.unlink(tmp)
        _remove_folders(created)
        if error is exc:
            raise
        raise error from exc


def _commit_folder(tmp: Path, path: Path, outputs: tuple[str, ...]) -> None:
    """Move the staged folder's content to `path`: one rename if `path` does not exist, else
    file by file (the staging folder then sits inside `path`, or beside it), removing each of
    `outputs` that `path` holds and the staged folder does not."""
    os.unlink(tmp / STAGING_MARKER)
    for name in outputs:
        if not (tmp / name).exists() and (path / name).is_file():
            os.unlink(path / name)
    if not os.path.lexists(path):
        try:
            os.rename(tmp, path)
            return
        except OSError as exc:  # created meanwhile (e.g. by a file staged into it)
            if exc.errno not in (errno.EEXIST, errno.ENOTEMPTY):
                raise
    for item in tmp.iterdir():
        os.replace(item, path / item.name)
    os.rmdir(tmp)


@contextlib.contextmanager
def staged_dir(path: str | Path, outputs: tuple[str, ...] = ()) -> Iterator[Path]:
    """Yield a staging folder on the target's file system (inside `path` if it exists, else
    beside it); on success its files move into `path`; on failure it and any folder made for
    it are removed, and OS errors are raised as OutputError. `outputs`: every file name the
    command can write there; one of them left by an earlier run and not written this time is
    removed on success (an earlier channel's figure). Other files in `path` stay."""
    path = Path(path)
    home = path if path.is_dir() else path.parent
    created: list[Path] = []
    tmp: Path | None = None
    try:
        _make_folders(home, created)
        remove_stale_staging(path.parent)
        if home == path:
            remove_stale_staging(path)
        tmp = home / _staging_name(path)
        os.mkdir(tmp)
        (tmp / STAGING_MARKER).write_text(f"{HOST_TAG} {os.getpid()}\n")
        yield tmp
        _commit_folder(tmp, path, outputs)
    except BaseException as exc:
        error = _failure(exc, path, home, tmp)
        if tmp is not None:
            shutil.rmtree(tmp, ignore_errors=True)
        _remove_folders(created)
        if error is exc:
            raise
        raise error from exc


def atomic_write_bytes(path: str | Path, data: bytes) -> Path:
    """Write `data` to `path` through a staging file in the same folder, then rename."""
    with staged_file(path) as tmp:
        tmp.write_bytes(data)
    return Path(path)


def atomic_write_text(path: str | Path, text: str) -> Path:
    """Text version of :func:`atomic_write_bytes` (UTF-8)."""
    return atomic_write_bytes(path, text.encode("utf-8"))


LABEL_ARRAYS = ("channels", "pose_names")
"""The text arrays of a run's timeseries.npz (and of identify's frequency data): column
labels; every other array of an .npz the tool reads holds numbers."""

NPZ_MAX_BYTES = MAX_INPUT_BYTES
"""Most bytes (2 GiB) the arrays of one .npz may declare together, checked in the members'
headers before any is read: as much as the largest input file read (np.savez stores arrays
uncompressed, so no file the tool accepts holds more), and as much as a run's timeseries.npz
holds under simulation.memory_limit_mb's default of 2048 MB (twin.ROW_BYTES per logged row
covers every array of a row). A compressed member may declare far more than its file size."""


def _size(nbytes: int) -> str:
    """`nbytes` in GiB, MiB or kiB, three digits."""
    for unit, scale in (("GiB", 2**30), ("MiB", 2**20)):
        if nbytes >= scale:
            return f"{nbytes / scale:.3g} {unit}"
    return f"{nbytes / 2**10:.3g} kiB"


def _npy_header(path: Path, archive: zipfile.ZipFile, info: zipfile.ZipInfo, name: str
                ) -> tuple[tuple[int, ...], np.dtype]:
    """(shape, dtype) from the .npy header of member `info` (named `name`) of the npz at
    `path`; a ParameterError saying why the member is no readable .npy array."""
    def refused(why: str) -> ParameterError:
        return ParameterError(f"{path}: not a readable .npz file (member {name!r}: {why})")

    try:
        with archive.open(info) as member:
            try:
                version = np.lib.format.read_magic(member)
            except ValueError:
                raise refused("not a .npy array") from None
            readers = {(1, 0): np.lib.format.read_array_header_1_0,
                       (2, 0): np.lib.format.read_array_header_2_0}
            if version not in readers:
                raise refused(f".npy format version {version[0]}.{version[1]}, expected 1.0 "
                              "or 2.0")
            try:
                shape, _, dtype = readers[version](member)
            except (ValueError, SyntaxError, TypeError):  # numpy quotes the bad header's AST
                raise refused("its .npy header is malformed") from None
    except (OSError, EOFError, zipfile.BadZipFile) as exc:
        raise refused(str(exc)) from None
    return shape, dtype


def _check_npz_headers(path: Path, archive: zipfile.ZipFile, max_bytes: int) -> None:
    """Read the .npy header of every member of the npz `archive` (at `path`) and refuse, with
    a ParameterError naming the file and member, one that is not a .npy array, holds Python
    objects, or brings the bytes the arrays declare (shape x item size) beyond `max_bytes`;
    no array data are read."""
    total = 0
    seen: set[str] = set()
    for info in archive.infolist():
        name = info.filename.removesuffix(".npy")
        if name in seen:  # numpy would keep the last, unseen by this check
            raise ParameterError(f"{path}: not a readable .npz file (member {name!r} is "
                                 "there twice)")
        seen.add(name)
        shape, dtype = _npy_header(path, archive, info, name)
        if dtype.hasobject:
            raise ParameterError(f"{path}: {name}: expected numbers, got an array of Python "
                                 f"objects ({dtype}: pickled data, which is not read)")
        nbytes = math.prod(shape) * dtype.itemsize
        total += max(nbytes, 0)
        if total > max_bytes:
            which = "" if total == nbytes else f" (with the arrays before it, {_size(total)})"
            raise ParameterError(f"{path}: {name}: declares shape {shape} of {dtype}, "
                                 f"{_size(nbytes)}{which}: more than the {_size(max_bytes)} "
                                 "of arrays this file may hold")


def load_npz(path: Path, max_bytes: int = NPZ_MAX_BYTES) -> dict[str, np.ndarray]:
    """Every array of the .npz file at `path` (no pickles), or a ParameterError "<path>: not a
    readable .npz file (<why>)" for one that is empty, truncated, not an npz archive (a bare
    .npy array, say) or holding a member that is not an array, "<path>: <name>: expected
    numbers" for an array of anything but numbers or booleans, LABEL_ARRAYS apart, or
    "<path>: <name>: declares shape ..." where the arrays' headers declare more than
    `max_bytes` bytes together (checked before any array is read)."""
    try:
        with open(path, "rb") as f:
            magic = f.read(6)
        data = np.load(path, allow_pickle=False) if magic.startswith((b"PK", b"\x93NUMPY")) \
            else None
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as exc:
        raise ParameterError(f"{path}: not a readable .npz file ({exc})") from None
    if data is None:  # numpy takes anything else for a pickle
        raise ParameterError(f"{path}: not a readable .npz file (not a zip archive)")
    if not isinstance(data, np.lib.npyio.NpzFile):
        raise ParameterError(f"{path}: not a readable .npz file (a single array, not an npz "
                             "archive of named arrays)")
    with data:
        _check_npz_headers(path, data.zip, max_bytes)
        try:
            arrays = {k: data[k] for k in data.files}
        except (OSError, ValueError, EOFError, zipfile.BadZipFile) as exc:
            raise ParameterError(f"{path}: not a readable .npz file ({exc})") from None
    for name, value in arrays.items():
        if not isinstance(value, np.ndarray):
            raise ParameterError(f"{path}: not a readable .npz file (member {name!r}: not a "
                                 ".npy array)")
        if name not in LABEL_ARRAYS and value.dtype.kind not in "biufc":
            raise ParameterError(f"{path}: {name}: expected numbers, got an array of "
                                 f"{value.dtype}")
    return arrays


def json_safe(obj: Any) -> Any:
    """`obj` as strict JSON takes it: NaN -> None, ±inf -> "inf"/"-inf", numpy scalars and
    arrays -> Python numbers and lists, tuples -> lists, keys -> str."""
    if isinstance(obj, dict):
        return {str(k): json_safe(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [json_safe(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return json_safe(obj.tolist())
    if isinstance(obj, np.generic):
        obj = obj.item()
    if isinstance(obj, float) and not math.isfinite(obj):
        return None if math.isnan(obj) else ("inf" if obj > 0 else "-inf")
    return obj


def json_text(obj: Any, indent: int | None = None) -> str:
    """Strict JSON of :func:`json_safe` (obj) (no NaN or Infinity tokens)."""
    return json.dumps(json_safe(obj), indent=indent, allow_nan=False)


def atomic_write_json(path: str | Path, obj: Any) -> Path:
    """JSON with two-space indent (:func:`json_text`), atomically."""
    return atomic_write_text(path, json_text(obj, indent=2) + "\n")
