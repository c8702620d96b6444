"""Reading and creating files that a hostile user may have planted or shaped: hard limits, never a hang.

Every file hilctl reads as input (profiles, sweep files, URDFs, logs) must be a regular file: a FIFO
would block the open or the read forever, a device could be endless. Every file it creates for output
(logs) is created exclusively and never through a symbolic link: in a shared folder another user can
plant a link to a file of yours, or two runs can pick one name at once.
"""

from __future__ import annotations

import os
import stat
from pathlib import Path

NAME_MAX = 255  # bytes in one path component, on every file system hilctl runs on
PATH_MAX = 4095

_KINDS = ((stat.S_ISDIR, "a directory"), (stat.S_ISFIFO, "a FIFO"), (stat.S_ISSOCK, "a socket"),
          (stat.S_ISCHR, "a character device"), (stat.S_ISBLK, "a block device"))


def check_name(text: str) -> str | None:
    """Why `text` cannot be a path on this system (too long, a NUL byte), or None."""
    if "\0" in text:
        return "it contains a NUL character"
    raw = os.fsencode(text)
    if len(raw) > PATH_MAX:
        return f"the path is {len(raw)} bytes long; the limit is {PATH_MAX}"
    longest = max((len(part) for part in raw.split(b"/")), default=0)
    if longest > NAME_MAX:
        return f"a name in it is {longest} bytes long; the limit is {NAME_MAX}"
    return None


def kind_of(mode: int) -> str:
    return next((name for test, name in _KINDS if test(mode)), "not a regular file")


def is_regular_file(path: Path) -> bool:
    """Path.is_file() without its exceptions (a name too long, a loop of links): False."""
    try:
        return path.is_file()
    except (OSError, ValueError):
        return False


def _open_regular_fd(path: Path) -> tuple[int, os.stat_result]:
    """A blocking descriptor on a regular file and its status; OSError (strerror set) for anything else: the
    open does not block on a FIFO (O_NONBLOCK), and nothing is read from what is not a file."""
    why = check_name(str(path))
    if why is not None:
        raise OSError(0, why)
    fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | os.O_CLOEXEC)
    try:
        info = os.fstat(fd)
        if not stat.S_ISREG(info.st_mode):
            raise OSError(0, f"it is {kind_of(info.st_mode)}, not a regular file")
        os.set_blocking(fd, True)
    except BaseException:
        os.close(fd)
        raise
    return fd, info


def read_regular(path: Path, limit: int) -> bytes:
    """The bytes of a regular file of at most `limit` bytes; OSError for anything else (_open_regular_fd)."""
    fd, info = _open_regular_fd(path)
    try:
        if info.st_size > limit:
            raise OSError(0, f"it is {info.st_size:,} bytes; the limit is {limit:,}")
        with os.fdopen(fd, "rb", closefd=False) as f:
            data = f.read(limit + 1)
    finally:
        os.close(fd)
    if len(data) > limit:  # grew while being read
        raise OSError(0, f"it is over the limit of {limit:,} bytes")
    return data


def open_regular(path: Path):
    """A binary file object on a regular file of any size; OSError for anything else (_open_regular_fd)."""
    fd, _ = _open_regular_fd(path)
    try:
        return os.fdopen(fd, "rb")
    except BaseException:
        os.close(fd)
        raise


def create_exclusive(path: Path, mode: int = 0o644):
    """A new file at `path`, opened for writing: FileExistsError if anything is there already, a
    dangling symbolic link included; OSError(ELOOP) never arises since a link is never followed."""
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW | os.O_CLOEXEC, mode)
    return os.fdopen(fd, "wb")
