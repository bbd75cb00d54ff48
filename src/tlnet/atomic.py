"""One way to write a file: completely or not at all.

Everything tlnet writes (checkpoints, configs, CSV logs, result and label files, plots,
pictures, reports, synthetic datasets) goes through :func:`atomic_path`: the content is
written to a temporary file in the destination's own folder (so the rename never crosses
a file system), flushed to disk, and renamed over the destination. A crash, a full disk
or an exception while writing leaves the earlier file as it was and removes the
temporary one; a reader never sees half a file.

    with atomic_path("runs/a/plot.png") as tmp:   # for libraries that write to a path
        fig.savefig(tmp, format="png")
    atomic_write_text("runs/a/config.json", text)
    atomic_write_bytes("runs/a/blob.bin", data)
"""

from __future__ import annotations

import os
from contextlib import contextmanager
from pathlib import Path

__all__ = ["atomic_path", "atomic_write_bytes", "atomic_write_text"]


@contextmanager
def atomic_path(path):
    """Yield a temporary path next to ``path``; on success it is flushed and renamed to
    ``path``, on any exception it is removed and ``path`` is left untouched.

    The temporary name keeps the destination's suffix (``.plot.png.tmp123.png``) so that
    libraries which pick a format from the file name (PIL, matplotlib) still do; pass the
    format explicitly where a library allows it. Parent folders are created.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}{path.suffix}")
    # atomic, not durable against power loss: the folder is not fsynced after the rename, so a
    # crash may bring back the previous file (never half of one); resume copes with that
    try:
        yield tmp
        # the bytes reach the disk before the rename makes them the file (read-write: Windows
        # cannot flush a file opened read-only)
        fd = os.open(tmp, os.O_RDWR | getattr(os, "O_BINARY", 0))
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
        os.replace(tmp, path)
    except BaseException:
        try:
            tmp.unlink()
        except FileNotFoundError:
            pass
        raise


def atomic_write_bytes(path, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically (see :func:`atomic_path`)."""
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as fh:
            fh.write(data)


def atomic_write_text(path, text: str) -> None:
    """Write ``text`` (UTF-8) to ``path`` atomically (see :func:`atomic_path`)."""
    atomic_write_bytes(path, text.encode("utf-8"))
