"""Atomic file writes: a reader never sees a half-written file, and a crash leaves the old one."""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path
from typing import Any

__all__ = ["write_bytes_atomic", "write_text_atomic", "write_json_atomic", "default_file_mode", "OutputError",
           "check_output_dir", "check_output_file"]


class OutputError(ValueError):
    """An output path that cannot be written (a ``ValueError``: the CLI prints one line, exit 2)."""


def _os_error(path, e: OSError, field: str | None = None) -> OutputError:
    what = f"{field}: " if field else ""
    return OutputError(f"{what}cannot write {path}: {e.strerror or e}")


def check_output_dir(path: str | Path, field: str) -> Path:
    """Make sure ``path`` is (or can be made) a writable folder; raises :class:`OutputError` naming
    ``field`` otherwise. Call it before long work, so a bad ``--out`` fails at once."""
    p = Path(path)
    try:
        p.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=".tdcr-write-check.", dir=p)
        os.close(fd)
        os.unlink(tmp)
    except OSError as e:
        raise _os_error(p, e, field) from None
    return p


def check_output_file(path: str | Path, field: str) -> Path:
    """:func:`check_output_dir` for the folder of a file to be written; ``path`` must not be a folder."""
    p = Path(path)
    if p.is_dir():
        raise OutputError(f"{field}: {p} is a folder, expected a file path")
    check_output_dir(p.parent, field)
    return p


def default_file_mode() -> int:
    """``0o666`` minus the process umask: the mode ``open()`` would give a new file
    (``mkstemp`` creates ``0o600`` files)."""
    um = os.umask(0)
    os.umask(um)
    return 0o666 & ~um


def write_bytes_atomic(path: str | Path, data: bytes) -> None:
    """Write ``data`` to ``path`` via a temporary file in the same folder, fsync, then rename
    (the file gets the mode a plain ``open`` would give it)."""
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    except OSError as e:
        raise _os_error(path, e) from None
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, default_file_mode())
        os.replace(tmp, path)
    except BaseException as e:
        if os.path.exists(tmp):
            os.unlink(tmp)
        if isinstance(e, OSError):
            raise _os_error(path, e) from None
        raise


def write_text_atomic(path: str | Path, text: str) -> None:
    """UTF-8 text, written like :func:`write_bytes_atomic`."""
    write_bytes_atomic(path, text.encode("utf-8"))


def write_json_atomic(path: str | Path, obj: Any) -> str:
    """Serialize ``obj`` as indented JSON, write it atomically, and return the text."""
    text = json.dumps(obj, indent=2)
    write_text_atomic(path, text + "\n")
    return text
