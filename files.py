"""files.py — writing files so that nothing is lost: every demo file, checkpoint, replay buffer, weights file,
calibration and result JSON of the project goes through `atomic_write`.

A reader of the path sees either the old file or the whole new one, never a half-written one: the bytes go to a
temporary file in the same directory, are flushed to disk, and the temporary file is renamed over the path
(os.replace is atomic on POSIX and Windows). A failed write leaves the old file and no temporary behind.
"""
from __future__ import annotations

import contextlib
import json
import os
import tempfile
from typing import Any, Callable


@contextlib.contextmanager
def atomic_path(path: str, suffix: str = ".tmp"):
    """Yield a temporary path beside `path`; when the block ends without an exception, rename it to `path`.

    For writers that want a file name rather than a file object (imageio's ffmpeg video writer); `suffix` is the
    temporary file's ending, for writers that pick the format from the name (".tmp.mp4")."""
    d = os.path.dirname(os.path.abspath(path))
    os.makedirs(d, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=d, prefix="." + os.path.basename(path) + ".", suffix=suffix)
    os.close(fd)
    try:
        yield tmp
        os.chmod(tmp, 0o644)  # mkstemp makes 0600; these are ordinary user files
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise


def atomic_write(path: str, write: Callable[[Any], None], mode: str = "wb") -> str:
    """Call `write(f)` on a temporary file beside `path`, fsync it, then rename it to `path`. Returns `path`."""
    with atomic_path(path) as tmp:
        with open(tmp, mode) as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
    return path


def atomic_write_text(path: str, text: str) -> str:
    """Write `text` to `path` atomically."""
    return atomic_write(path, lambda f: f.write(text), mode="w")


def atomic_write_json(path: str, obj, indent: int | None = 1) -> str:
    """Write `obj` as JSON to `path` atomically."""
    return atomic_write(path, lambda f: json.dump(obj, f, indent=indent), mode="w")


def atomic_torch_save(obj, path: str) -> str:
    """torch.save(obj, path), atomically."""
    import torch  # lazily: the sim and the real backend write files too and stay torch-free
    return atomic_write(path, lambda f: torch.save(obj, f))
