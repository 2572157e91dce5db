"""The project's one way to write a file: atomically, durably, never through a planted link.

Every file the gateway and the mock write (model files, recordings, label
logs, the recording cache, the ST parse cache) goes through
:func:`atomic_write`.
"""

from __future__ import annotations

import contextlib
import errno
import os
import secrets
import stat
from collections.abc import Iterator
from pathlib import Path
from typing import BinaryIO

__all__ = ["atomic_write"]

_O_DIRECTORY = getattr(os, "O_DIRECTORY", 0)
_O_NOFOLLOW = getattr(os, "O_NOFOLLOW", 0)


@contextlib.contextmanager
def atomic_write(path: str | Path, *, own_directory: bool = False) -> Iterator[BinaryIO]:
    """Yield a binary file that replaces ``path`` only if the block succeeds.

    Readers see the old file or the new one, never a part: the data goes to
    a new temporary file in the target's directory (created with O_EXCL under
    a random name, so a file or link planted at any name is never opened),
    is fsynced, renamed over ``path``, and the directory is fsynced, so the
    rename survives a power cut. On any exception the temporary file is
    removed and ``path`` is left as it was. The file gets mode 0644 (less the
    umask): nothing written this way is a secret.

    Refused with OSError (ELOOP): a symbolic link at ``path`` (someone else
    manages that name; replacing the link would hide it and break their
    setup). With ``own_directory`` the directory is the caller's own: it is
    created when missing and refused when it is a symbolic link (a planted
    link would send the file elsewhere); otherwise the directory is the one
    the user named, links included.
    """
    path = Path(path)
    directory = path.parent
    flags = os.O_RDONLY | _O_DIRECTORY
    if own_directory:
        directory.mkdir(parents=True, exist_ok=True)
        flags |= _O_NOFOLLOW
    try:
        dir_fd = os.open(directory, flags)
    except OSError as error:
        if own_directory and error.errno in (errno.ELOOP, errno.ENOTDIR):
            raise OSError(errno.ELOOP, "directory is a symbolic link; not writing into it",
                          str(directory)) from None
        raise
    try:
        with contextlib.suppress(FileNotFoundError):
            if stat.S_ISLNK(os.lstat(path.name, dir_fd=dir_fd).st_mode):
                raise OSError(errno.ELOOP, "is a symbolic link; not replacing it", str(path))
        temporary = f".{path.name}.{secrets.token_hex(6)}.tmp"
        fd = os.open(temporary, os.O_WRONLY | os.O_CREAT | os.O_EXCL | _O_NOFOLLOW, 0o644,
                     dir_fd=dir_fd)
        try:
            with os.fdopen(fd, "wb") as handle:
                yield handle
                handle.flush()
                os.fsync(handle.fileno())
            os.replace(temporary, path.name, src_dir_fd=dir_fd, dst_dir_fd=dir_fd)
        except BaseException:
            with contextlib.suppress(OSError):
                os.unlink(temporary, dir_fd=dir_fd)
            raise
        os.fsync(dir_fd)
    finally:
        os.close(dir_fd)
