"""The output guard every command calls once its inputs and outputs are known.

No command may write over one of its own inputs (``identify rec.csv -o rec.csv`` used to replace
the record with a model file), whether the output names the input, reaches it through a symbolic
link, or is a hard link to it. A name the file system would refuse, a missing or unwritable folder,
and an output that is a folder are refused before any work is done. ``output_folder_lock`` keeps
a second ``pipeline`` or ``autotune`` out of a folder another one is writing, and a second ``run``
or ``experiment`` off a log another one is writing.
"""

from __future__ import annotations

import errno
import fcntl
import os
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

from servotune.kernel.errors import InputError
from servotune.kernel.jsonfile import NAME_MAX_BYTES, name_max_bytes

PathLike = str | os.PathLike


def _same_file(a: Path, b: Path) -> bool:
    try:
        return os.path.samefile(a, b)  # same device and inode: symlinks and hard links included
    except OSError:
        return False


def guard_outputs(inputs: Iterable[PathLike | None], files: Iterable[PathLike | None] = (),
                  folders: Iterable[tuple[PathLike, Iterable[str]]] = ()) -> None:
    """Refuse outputs that would destroy an input or that cannot be written.

    Parameters
    ----------
    inputs : iterable of path-like or None
        Every file the command reads (None entries are skipped).
    files : iterable of path-like or None
        Every file the command writes.
    folders : iterable of (path-like, names)
        Output folders and the file names the command writes into each.

    Raises
    ------
    InputError
        An output is, or links to, an input; its name is too long; its folder is missing or not
        writable; a file output is a folder.
    """
    sources = [Path(p) for p in inputs if p is not None]
    file_targets = [Path(p) for p in files if p is not None]
    targets = list(file_targets)
    for folder, names in folders:
        folder = Path(folder)
        _check_name(folder)
        for source in sources:
            if _same_file(folder, source):
                raise InputError(f"{folder}: the output folder is the input {source}; choose another folder")
        targets += [folder / name for name in names]
    seen: dict[str, Path] = {}
    for target in targets:
        key = os.path.abspath(target)
        if key in seen:
            raise InputError(f"{target}: given for two outputs; each output needs its own file")
        seen[key] = target
        for source in sources:
            if _same_file(target, source):
                how = "is" if os.path.abspath(target) == os.path.abspath(source) else "is a link to"
                raise InputError(f"{target}: the output {how} the input {source}; writing it would destroy "
                                 "the input: choose another output name")
    for target in file_targets:
        _check_file_target(target)


def _check_name(path: Path) -> None:
    folder = path.parent if path.parent.is_dir() else Path(".")
    limit = name_max_bytes(folder)
    if len(os.fsencode(path.name)) > limit:
        raise InputError(f"{str(path)[:60]}…: file name longer than {limit} bytes; choose a shorter name")


def _check_file_target(path: Path) -> None:
    _check_name(path)
    if path.is_dir():
        raise InputError(f"{path}: is a folder; give a file name for the output")
    if path.exists() and not path.is_file():
        # A device, pipe or socket (/dev/null, /dev/stdout): the atomic rename would replace the
        # device node itself with a regular file.
        raise InputError(f"{path}: is not a regular file (a device, a pipe or a socket); give a file name "
                         "(use --json to print the result)")
    folder = path.parent if str(path.parent) else Path(".")
    if not folder.is_dir():
        raise InputError(f"cannot write {path}: folder {folder} does not exist")
    if not os.access(folder, os.W_OK | os.X_OK):
        raise InputError(f"cannot write {path}: folder {folder} is not writable")


@dataclass
class FolderLock:
    """An exclusive lock on an output folder, held until ``release`` (or process exit)."""

    path: Path
    fd: int

    def release(self) -> None:
        """Remove the lock file and let the next writer in (idempotent)."""
        if self.fd < 0:
            return
        try:
            os.unlink(self.path)
        except FileNotFoundError:
            pass
        os.close(self.fd)
        self.fd = -1


def output_folder_lock(folder: PathLike, what: str = "folder") -> FolderLock:
    """Lock ``folder`` (which need not exist yet) for one writer; a second gets ``InputError``.

    ``what`` names it in the message (``"log"`` when a run locks its log file the same way).

    The lock is a hidden file next to the folder, held with ``flock``: the kernel drops it when
    the holder dies, so a killed run never leaves the folder locked (its stale lock file is taken
    over by the next run).
    """
    folder = Path(folder)
    parent = folder.resolve().parent
    name = os.fsencode(folder.resolve().name)[:NAME_MAX_BYTES - 7].decode("utf-8", errors="ignore")
    lock_path = parent / f".{name}.lock"
    for _ in range(3):
        try:
            fd = os.open(lock_path, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as exc:
            raise InputError(f"cannot lock {folder}: {exc.strerror} ({lock_path})") from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as exc:
            os.close(fd)
            if exc.errno in (errno.EWOULDBLOCK, errno.EAGAIN):
                raise InputError(f"{folder}: another servotune run is writing this {what} (lock {lock_path}); "
                                 "wait for it to finish or choose another output") from None
            raise InputError(f"cannot lock {folder}: {exc.strerror}") from None
        # The holder before us may have removed the file between our open and our flock: then we
        # hold a lock nobody else can see. Only a lock on the file now at lock_path counts.
        try:
            if os.stat(lock_path).st_ino == os.fstat(fd).st_ino:
                return FolderLock(lock_path, fd)
        except FileNotFoundError:
            pass
        os.close(fd)
    raise InputError(f"cannot lock {folder}: its lock file {lock_path} keeps changing; another run is starting")
