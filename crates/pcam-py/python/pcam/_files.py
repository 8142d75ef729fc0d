"""Whole-file writes for the pure-Python front ends (``python -m pcam register`` / ``batch``)."""

from __future__ import annotations

import os
import tempfile
from typing import Callable, Optional


def _created_file_mode() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return 0o666 & ~mask


# mkstemp makes 0600 files; results (often on shared storage) should be readable like any new file.
_FILE_MODE = _created_file_mode()


def write_text_atomic(path: str, text: str, before_rename: Optional[Callable[[], None]] = None) -> None:
    """Writes ``text`` to a temporary file beside ``path``, then renames it over ``path``: a reader
    sees the old file or the whole new one, never a part. ``before_rename`` is a test hook."""
    folder = os.path.dirname(os.path.abspath(path))
    fd, tmp = tempfile.mkstemp(prefix="." + os.path.basename(path) + ".", suffix=".tmp", dir=folder)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, _FILE_MODE)
        if before_rename is not None:
            before_rename()
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise
