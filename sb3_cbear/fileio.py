"""Writing files so that a crash never leaves a half-written one, with the permissions users expect."""

from __future__ import annotations

import os
import pathlib
import tempfile


def default_file_mode() -> int:
    """``0o666 & ~umask``: what ``open(path, "w")`` would give (``mkstemp`` makes 0600 files)."""
    umask = os.umask(0)
    os.umask(umask)
    return 0o666 & ~umask


def temporary_sibling(path: str | os.PathLike) -> str:
    """A new empty temp file in ``path``'s folder (same file system, so ``os.replace`` onto ``path`` is atomic),
    already given the default permissions so they survive the rename."""
    final = os.path.abspath(os.fspath(path))
    fd, tmp = tempfile.mkstemp(prefix="." + os.path.basename(final) + ".", suffix=".tmp", dir=os.path.dirname(final))
    os.close(fd)
    os.chmod(tmp, default_file_mode())
    return tmp


def atomic_write_bytes(path: str | pathlib.Path, blob: bytes) -> None:
    """Write ``blob`` to ``path`` atomically: a temporary file in the same folder, fsync, then ``os.replace``.

    Readers see either the old file or the new one, never a partial write; the file gets the usual
    ``0o666 & ~umask`` permissions.
    """
    target = pathlib.Path(path)
    tmp = temporary_sibling(target)
    try:
        with open(tmp, "wb") as handle:
            handle.write(blob)
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(tmp, target)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise
    try:  # make the rename itself durable
        dir_fd = os.open(target.parent, os.O_RDONLY)
        try:
            os.fsync(dir_fd)
        finally:
            os.close(dir_fd)
    except OSError:
        pass
