"""Atomic file output shared by every writer: temp file beside the target, then rename.

On any failure no output is left behind and an existing file is untouched
(the house rule "writes are atomic").
"""
from __future__ import annotations

import contextlib
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path


def permission_bits(mode: int = 0o666) -> int:
    """``mode`` less the process umask: what a plain ``open()`` would give a new file (0o777 for a folder).

    ``tempfile`` creates files 0600 and folders 0700; outputs moved into place
    from there are given these bits so the rest of a pipeline can read them.
    """
    umask = os.umask(0)
    os.umask(umask)
    return mode & ~umask


@contextlib.contextmanager
def atomic_output(path: str | os.PathLike) -> Iterator[Path]:
    """A temporary path beside ``path`` to write to; it replaces ``path`` on success and is removed on failure."""
    path = Path(path)
    handle, temp_name = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=path.suffix, dir=path.parent)
    os.close(handle)
    try:
        yield Path(temp_name)
        os.chmod(temp_name, permission_bits())
        os.replace(temp_name, path)
    except BaseException:
        Path(temp_name).unlink(missing_ok=True)
        raise


@contextlib.contextmanager
def removed_on_failure(paths: list) -> Iterator[None]:
    """Remove the files in ``paths`` if the block fails: no half of a multi-file output.

    ``paths`` is read when the block fails, so a list the block appends each
    written file to is cleaned up to wherever the block got.
    """
    try:
        yield
    except BaseException:
        for path in paths:
            Path(path).unlink(missing_ok=True)
        raise
