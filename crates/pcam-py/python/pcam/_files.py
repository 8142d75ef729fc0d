"""Whole-file writes for the Python batch (``python -m pcam batch``): the core's atomic writer."""

from __future__ import annotations

from typing import Callable, Optional

from ._pcam import _write_text_atomic


def write_text_atomic(path: str, text: str, before_rename: Optional[Callable[[], None]] = None) -> None:
    """Writes ``text`` to a temporary file beside ``path`` (synced, mode 0644), then renames it over
    ``path``: a reader sees the old file or the whole new one, never a part (the writer of every
    file pcam writes, ``pcam_core::io::atomic``). ``before_rename`` is a test hook."""
    _write_text_atomic(path, text, before_rename)
