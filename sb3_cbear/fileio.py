"""Writing files so that a crash never leaves a half-written one, with the permissions users expect."""

from __future__ import annotations

import contextlib
import os
import pathlib
import tempfile
from typing import Iterator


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


def _fsync_path(path: str, strict: bool) -> None:
    """Flush a file, or a folder (which makes a rename in it durable), to disk.

    :param strict: raise the ``OSError`` (a file whose data may not have reached the disk must not replace the old
        one); else ignore it (a file system that cannot sync folders)
    """
    try:
        fd = os.open(path, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
    except OSError:
        if strict:
            raise


@contextlib.contextmanager
def replacing(path: str | os.PathLike) -> Iterator[str]:
    """Write ``path`` atomically through a writer that needs a file name (``torch.jit.save``, an exporter).

    Yields a temporary file in ``path``'s folder; when the block ends without an error it is flushed to disk and
    renamed onto ``path`` (``os.replace``), else it is removed and ``path`` is left as it was. Readers see the
    old file or the new one, never a partial write; the file gets the usual ``0o666 & ~umask`` permissions.

    :param path: the file to write
    """
    target = os.path.abspath(os.fspath(path))
    tmp = temporary_sibling(target)
    try:
        yield tmp
        _fsync_path(tmp, strict=True)
        os.replace(tmp, target)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise
    _fsync_path(os.path.dirname(target), strict=False)


def atomic_write_bytes(path: str | pathlib.Path, blob: bytes) -> None:
    """Write ``blob`` to ``path`` atomically: a temporary file in the same folder, fsync, then ``os.replace``
    (see :func:`replacing`).

    :param path: the file to write
    :param blob: its new content
    """
    with replacing(path) as tmp:
        with open(tmp, "wb") as handle:
            handle.write(blob)


def atomic_write_text(path: str | pathlib.Path, text: str, encoding: str = "utf-8") -> None:
    """Write ``text`` to ``path`` atomically (see :func:`replacing`): the results files (JSON, CSV, YAML) that a
    second Ctrl-C or a crash must never leave half written.

    :param path: the file to write
    :param text: its new content
    :param encoding: the text encoding
    """
    atomic_write_bytes(path, text.encode(encoding))
