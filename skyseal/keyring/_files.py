"""File primitives of the keystore: private files 0600 with O_EXCL, checked reads, locks.

One permission rule for every file and directory a command reads (docs/keystore.md §3):

- a **private file** (a key, a token record, a passphrase file) is a regular file,
  not a symbolic link, with no group or other permission bit (0600 or 0400);
- a **public file** (a certificate, policy, CRL, a configuration file) is a
  regular file, not a symbolic link, not writable by group or others (0644);
- a **private directory** (``authority/``, ``nodes/<name>/``, ``tokens/``,
  ``mavlink/``) is a real directory, not a symbolic link, with no group or other
  permission bit (0700); **any other directory** read (the keystore root,
  ``nodes/``, ``peers/``, ``issued/``) is a real directory not writable by group
  or others.

Files are checked on the open descriptor (``O_NOFOLLOW``, ``fstat``), so there is
no race between the check and the read; directories are opened with
``O_DIRECTORY|O_NOFOLLOW`` and checked with ``fstat``. Every failure becomes a
one-line :class:`KeystoreError` naming the file and, for a mode, the ``chmod``
that fixes it; the same fault has the same wording wherever it is found.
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
    PassphraseError,
)

__all__ = [
    "DIR_MODE",
    "PRIVATE_MODE",
    "PUBLIC_MODE",
    "check_dir",
    "check_private_mode",
    "check_public_mode",
    "ensure_dir",
    "locked",
    "read_passphrase",
    "read_private",
    "read_public",
    "replace_file",
    "write_new",
]

PRIVATE_MODE: Final = 0o600
PUBLIC_MODE: Final = 0o644
DIR_MODE: Final = 0o700
_MAX_FILE: Final = 16 << 20
_O_CLOEXEC: Final = getattr(os, "O_CLOEXEC", 0)
_O_NOFOLLOW: Final = getattr(os, "O_NOFOLLOW", 0)
# a FIFO must not block the open; the descriptor is refused as not a regular file
_O_NONBLOCK: Final = getattr(os, "O_NONBLOCK", 0)
_O_DIRECTORY: Final = getattr(os, "O_DIRECTORY", 0)
_GROUP_OTHER: Final = 0o077
_GROUP_OTHER_WRITE: Final = stat.S_IWGRP | stat.S_IWOTH


def _why(exc: OSError) -> str:
    return exc.strerror or type(exc).__name__


def _mode_error(path: Path, st: os.stat_result, *, writable: bool, fix: int) -> KeyPermissionError:
    """The one wording of a mode fault: what is wrong, the mode, the ``chmod`` that fixes it."""
    who = "writable" if writable else "accessible"
    return KeyPermissionError(
        f"{path} is {who} by group or others (mode {stat.S_IMODE(st.st_mode):04o}); "
        f"fix it with: chmod {fix:o} {path}"
    )


def check_dir_mode(path: Path, st: os.stat_result, *, private: bool) -> None:
    """Refuse a directory that is not one, or that group or others may write (any bit if private).

    Raises:
        KeystoreError: not a directory.
        KeyPermissionError: group or others may write it (``private``: have any permission).
    """
    if not stat.S_ISDIR(st.st_mode):
        raise KeystoreError(f"{path} is not a directory")
    if st.st_mode & (_GROUP_OTHER if private else _GROUP_OTHER_WRITE):
        raise _mode_error(path, st, writable=not private, fix=DIR_MODE)


def check_dir(path: Path, *, private: bool = False, what: str = "directory") -> None:
    """Check a directory the keystore reads: a real directory (not a symlink), safe mode.

    It is opened with ``O_DIRECTORY|O_NOFOLLOW`` and checked on that descriptor.

    Args:
        path: the directory.
        private: it holds private files: no group or other bit at all (0700);
            else only group and other write are refused.
        what: what it is, for the messages.

    Raises:
        KeystoreNotFoundError: it does not exist.
        KeyPermissionError: its mode breaks the rule.
        KeystoreError: a symbolic link, not a directory, cannot be opened.
    """
    try:
        fd = os.open(path, os.O_RDONLY | _O_DIRECTORY | _O_NOFOLLOW | _O_CLOEXEC)
    except FileNotFoundError:
        raise KeystoreNotFoundError(f"{path}: no such {what}") from None
    except OSError as exc:
        # Linux answers ENOTDIR for a symlink opened O_DIRECTORY|O_NOFOLLOW
        if exc.errno in (errno.ELOOP, errno.ENOTDIR) and path.is_symlink():
            raise KeystoreError(
                f"{path} is a symbolic link; a {what} must be a real directory"
            ) from None
        if exc.errno == errno.ENOTDIR:
            raise KeystoreError(f"{path} is not a directory") from None
        raise KeystoreError(f"cannot open directory {path}: {_why(exc)}") from None
    try:
        st = os.fstat(fd)
    finally:
        os.close(fd)
    check_dir_mode(path, st, private=private)


def ensure_dir(path: Path, *, private: bool = False) -> Path:
    """Create ``path`` (and parents) if missing, then check it (:func:`check_dir`).

    New directories are 0700. An existing one is kept only if it passes the rule,
    so nothing is written through a symlinked or group-writable directory.

    Raises:
        KeystoreError: it exists and is not a (real, safe) directory, or cannot be created.
    """
    try:
        path.mkdir(mode=DIR_MODE, parents=True, exist_ok=True)
    except FileExistsError:
        if path.is_symlink():
            raise KeystoreError(
                f"{path} is a symbolic link; a directory must be a real directory"
            ) from None
        raise KeystoreError(f"{path} exists and is not a directory") from None
    except OSError as exc:
        raise KeystoreError(f"cannot create directory {path}: {_why(exc)}") from None
    check_dir(path, private=private)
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


def _open_checked(path: Path, what: str) -> int:
    """Open for reading without following a final symlink or blocking on a FIFO."""
    try:
        return os.open(path, os.O_RDONLY | _O_NOFOLLOW | _O_NONBLOCK | _O_CLOEXEC)
    except FileNotFoundError:
        raise KeystoreNotFoundError(f"{path}: no such {what}") from None
    except OSError as exc:
        if exc.errno == errno.ELOOP:
            raise KeystoreError(
                f"{path} is a symbolic link; a {what} must be a regular file"
            ) from None
        raise KeystoreError(f"cannot read {path}: {_why(exc)}") from None


def _read_fd(fd: int, path: Path, what: str) -> bytes:
    try:
        with os.fdopen(fd, "rb") as f:
            data = f.read(_MAX_FILE + 1)
    except OSError as exc:
        raise KeystoreError(f"cannot read {path}: {_why(exc)}") from None
    if len(data) > _MAX_FILE:
        raise KeystoreError(f"{path} is too large for a {what}")
    return data


def _regular(path: Path, st: os.stat_result, what: str) -> None:
    if not stat.S_ISREG(st.st_mode):
        kind = " (a directory)" if stat.S_ISDIR(st.st_mode) else ""
        raise KeystoreError(f"{path} is not a regular file{kind}; a {what} must be one")


def check_public_mode(path: Path, st: os.stat_result, *, what: str = "file") -> None:
    """Refuse a public file that is not a regular file or that group or others may write.

    Raises:
        KeystoreError: not a regular file.
        KeyPermissionError: group or other write bit set.
    """
    _regular(path, st, what)
    if st.st_mode & _GROUP_OTHER_WRITE:
        raise _mode_error(path, st, writable=True, fix=PUBLIC_MODE)


def read_public(path: Path, *, what: str = "file") -> bytes:
    """Read a public file (certificate, policy, CRL, configuration) under the file rule.

    Refused when it is a symbolic link, not a regular file, or writable by group
    or others; checked on the open descriptor.

    Raises:
        KeystoreNotFoundError: it does not exist.
        KeyPermissionError: group or others may write it.
        KeystoreError: a symlink, not a regular file, unreadable or too large.
    """
    fd = _open_checked(path, what)
    try:
        check_public_mode(path, os.fstat(fd), what=what)
    except KeystoreError:
        os.close(fd)
        raise
    return _read_fd(fd, path, what)


def check_private_mode(path: Path, st: os.stat_result, *, what: str = "private key") -> None:
    """Refuse a private file that is not a regular file or is group/world accessible.

    Raises:
        KeystoreError: not a regular file.
        KeyPermissionError: any group or other permission bit is set.
    """
    _regular(path, st, what)
    if st.st_mode & _GROUP_OTHER:
        raise _mode_error(path, st, writable=False, fix=PRIVATE_MODE)


def read_private(path: Path, *, what: str = "private key") -> bytes:
    """Read a private file, refusing symlinks and group/world-accessible files.

    The mode is checked on the open descriptor (no race between check and read).

    Raises:
        KeystoreNotFoundError: it does not exist.
        KeyPermissionError: group/world readable or writable.
        KeystoreError: a symlink, not a regular file, unreadable.
    """
    fd = _open_checked(path, what)
    try:
        check_private_mode(path, os.fstat(fd), what=what)
    except KeystoreError:
        os.close(fd)
        raise
    return _read_fd(fd, path, what)


def read_passphrase(path: str | os.PathLike[str]) -> bytes:
    """The passphrase in a passphrase file: every command reads one through this.

    The file is a private file (:func:`read_private`: regular, not a symlink,
    no group or other permission bit). One trailing newline (LF or CR LF) is
    stripped; everything else, spaces included, is the passphrase.

    Raises:
        KeystoreNotFoundError: it does not exist.
        KeyPermissionError: group or others have any permission on it.
        KeystoreError: a symlink, not a regular file, unreadable.
        PassphraseError: it is empty.
    """
    p = Path(path)
    data = read_private(p, what="passphrase file")
    if data.endswith(b"\r\n"):
        data = data[:-2]
    elif data.endswith(b"\n"):
        data = data[:-1]
    if not data:
        raise PassphraseError(f"passphrase file {p} is empty")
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
