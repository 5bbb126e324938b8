"""Atomic file writes: the one rule for every file kipode writes (private).

A file is written under a temporary name in its own folder and renamed over the target with
``os.replace`` (atomic on POSIX and Windows within one file system), so an interrupted write
(a killed training run, a full disk) leaves the previous file intact and never a half-written
one that looks complete. The temporary name keeps the target's suffix, because some writers
(``cv2.imwrite``, ``Figure.savefig``) choose the format from it.

Example:
    >>> import tempfile, pathlib
    >>> d = pathlib.Path(tempfile.mkdtemp())
    >>> atomic_write_text(d / "a.txt", "hello")
    >>> (d / "a.txt").read_text(), sorted(p.name for p in d.iterdir())
    ('hello', ['a.txt'])
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path

__all__ = ["atomic_path", "atomic_write_text", "atomic_write_bytes", "display_path"]


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike, *, fsync: bool = False) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; on success rename it over ``path``.

    The caller writes the temporary file in any way it likes. On an exception the temporary
    file is removed and ``path`` is untouched. The parent folder is created when missing.

    Args:
        path: the file to write.
        fsync: flush the file's data to disk before the rename (checkpoints: survives a power
            cut, not only a killed process).

    Yields:
        The temporary path, in ``path``'s folder, with ``path``'s suffix.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, name = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=f".tmp{path.suffix}", dir=path.parent)
    os.close(fd)
    tmp = Path(name)
    try:
        yield tmp
        if fsync:
            with open(tmp, "rb+") as f:
                os.fsync(f.fileno())
        # mkstemp makes the file private (0600); give it the permissions a plain open() would.
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def atomic_write_text(path: str | os.PathLike, text: str, *, encoding: str = "utf-8") -> None:
    """Write ``text`` to ``path`` atomically (see :func:`atomic_path`)."""
    with atomic_path(path) as tmp:
        tmp.write_text(text, encoding=encoding)


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically (see :func:`atomic_path`)."""
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)


def display_path(path: str | os.PathLike) -> str:
    """``path`` as a line a user reads: a path under the home folder as ``~/...``, so that a log or a
    notebook's output names the cache (``~/.cache/kipode/...``), not the account of the machine it ran on.

    Example:
        >>> display_path(Path.home() / ".cache" / "kipode" / "set")
        '~/.cache/kipode/set'
        >>> display_path("data/models/default.pt")
        'data/models/default.pt'
    """
    path = Path(path)
    try:
        return "~/" + path.relative_to(Path.home()).as_posix()
    except ValueError:
        return str(path)
