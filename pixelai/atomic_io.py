"""Atomic file writes: write beside the target, then rename, so an interrupted run (Ctrl-C
included) never leaves a half-written file."""

from __future__ import annotations

import contextlib
import os
import tempfile
from pathlib import Path


@contextlib.contextmanager
def atomic_path(path, suffix: str = ".tmp"):
    """Yield a temporary path in path's folder; on success it replaces `path` (mode 0644).

    suffix: the temporary file's ending (np.savez adds ".npz" unless the name ends with it).
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name, suffix=suffix)
    os.close(fd)
    try:
        yield tmp
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def atomic_text(path, text: str) -> None:
    """Write `text` to `path` atomically."""
    with atomic_path(path) as tmp:
        Path(tmp).write_text(text)


def atomic_figure(fig, path, **savefig_options) -> None:
    """Save a matplotlib figure to `path` atomically, as a PNG (options go to `fig.savefig`)."""
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", **savefig_options)
