"""File primitives of the keystore: private files 0600 with O_EXCL, checked reads, locks.

Every failure becomes a one-line :class:`KeystoreError` naming the file.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import os
import stat
from collections.abc import Iterator
from pathlib import Path
from typing import Final

from skyseal.keyring.errors import (
    KeyPermissionError,
    KeystoreError,
    KeystoreExistsError,
    KeystoreNotFoundError,
)

__all__ = [
    "PRIVATE_MODE",
    "PUBLIC_MODE",
    "check_private_mode",
    "ensure_dir",
    "locked",
    "read_file",
    "read_private",
    "replace_file",
    "write_new",
]

PRIVATE_MODE: Final = 0o600
PUBLIC_MODE: Final = 0o644
DIR_MODE: Final = 0o700
_MAX_FILE: Final = 16 << 20
_O_CLOEXEC: Final = getattr(os, "O_CLOEXEC", 0)
_O_NOFOLLOW: Final = getattr(os, "O_NOFOLLOW", 0)


def _why(exc: OSError) -> str:
    return exc.strerror or type(exc).__name__


def ensure_dir(path: Path) -> Path:
    """Create ``path`` (and parents) if missing; new directories are 0700.

    Raises:
        KeystoreError: it exists and is not a directory, or cannot be created.
    """
    try:
        path.mkdir(mode=DIR_MODE, parents=True, exist_ok=True)
    except FileExistsError:
        raise KeystoreError(f"{path} exists and is not a directory") from None
    except OSError as exc:
        raise KeystoreError(f"cannot create directory {path}: {_why(exc)}") from None
    return path


def write_new(path: Path, data: bytes, *, mode: int = PUBLIC_MODE) -> Path:
    """Create ``path`` with ``mode`` (O_CREAT|O_EXCL: never overwrites) and write ``data``.

    Raises:
        KeystoreExistsError: ``path`` exists.
        KeystoreError: it cannot be written.
    """
    flags = os.O_WRONLY | os.O_CREAT | os.O_EXCL | _O_NOFOLLOW | _O_CLOEXEC
    try:
        fd = os.open(path, flags, mode)
    except FileExistsError:
        raise KeystoreExistsError(f"{path} already exists; refusing to overwrite it") from None
    except OSError as exc:
        raise KeystoreError(f"cannot create {path}: {_why(exc)}") from None
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
    except OSError as exc:
        with contextlib.suppress(OSError):
            path.unlink()
        raise KeystoreError(f"cannot write {path}: {_why(exc)}") from None
    return path


def replace_file(path: Path, data: bytes, *, mode: int = PUBLIC_MODE) -> Path:
    """Atomically replace (or create) a public file: write a new temporary file, rename.

    Raises:
        KeystoreError: it cannot be written.
    """
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    with contextlib.suppress(FileNotFoundError):
        tmp.unlink()
    write_new(tmp, data, mode=mode)
    try:
        tmp.replace(path)
    except OSError as exc:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise KeystoreError(f"cannot replace {path}: {_why(exc)}") from None
    return path


def read_file(path: Path, *, what: str = "file") -> bytes:
    """Read a public keystore file.

    Raises:
        KeystoreNotFoundError: it does not exist.
        KeystoreError: it cannot be read or is too large.
    """
    try:
        with path.open("rb") as f:
            data = f.read(_MAX_FILE + 1)
    except FileNotFoundError:
        raise KeystoreNotFoundError(f"{path}: no such {what}") from None
    except IsADirectoryError:
        raise KeystoreError(f"{path} is a directory, not a {what}") from None
    except OSError as exc:
        raise KeystoreError(f"cannot read {path}: {_why(exc)}") from None
    if len(data) > _MAX_FILE:
        raise KeystoreError(f"{path} is too large for a {what}")
    return data


def check_private_mode(path: Path, st: os.stat_result) -> None:
    """Refuse a private file that is not a regular file or is group/world accessible.

    Raises:
        KeystoreError: not a regular file.
        KeyPermissionError: any group or other permission bit is set.
    """
    if not stat.S_ISREG(st.st_mode):
        raise KeystoreError(f"{path} is not a regular file")
    if st.st_mode & 0o077:
        raise KeyPermissionError(
            f"{path} is accessible by group or others (mode {stat.S_IMODE(st.st_mode):04o}); "
            f"fix it with: chmod 600 {path}"
        )


def read_private(path: Path, *, what: str = "private key") -> bytes:
    """Read a private file, refusing symlinks and group/world-accessible files.

    The mode is checked on the open descriptor (no race between check and read).

    Raises:
        KeystoreNotFoundError: it does not exist.
        KeyPermissionError: group/world readable or writable.
        KeystoreError: a symlink, not a regular file, unreadable.
    """
    try:
        fd = os.open(path, os.O_RDONLY | _O_NOFOLLOW | _O_CLOEXEC)
    except FileNotFoundError:
        raise KeystoreNotFoundError(f"{path}: no such {what}") from None
    except OSError as exc:
        if exc.errno == errno.ELOOP:
            raise KeystoreError(
                f"{path} is a symbolic link; a {what} must be a regular file"
            ) from None
        raise KeystoreError(f"cannot read {path}: {_why(exc)}") from None
    try:
        check_private_mode(path, os.fstat(fd))
    except KeystoreError:
        os.close(fd)
        raise
    try:
        with os.fdopen(fd, "rb") as f:
            data = f.read(_MAX_FILE + 1)
    except OSError as exc:
        raise KeystoreError(f"cannot read {path}: {_why(exc)}") from None
    if len(data) > _MAX_FILE:
        raise KeystoreError(f"{path} is too large for a {what}")
    return data


@contextlib.contextmanager
def locked(path: Path) -> Iterator[None]:
    """Hold an exclusive ``flock`` on ``path`` (created 0600) for a read-modify-write.

    Raises:
        KeystoreError: the lock file cannot be opened.
    """
    try:
        fd = os.open(path, os.O_RDWR | os.O_CREAT | _O_NOFOLLOW | _O_CLOEXEC, PRIVATE_MODE)
    except OSError as exc:
        raise KeystoreError(f"cannot open lock file {path}: {_why(exc)}") from None
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        os.close(fd)  # closing releases the lock
