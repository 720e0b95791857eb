"""Atomic file writes: a reader sees the old file or the whole new one, never a part.

Every writer in the project goes through here. A write goes to a temporary file in the target's
folder, is flushed and fsynced, gets the mode a plainly created file would get (``mkstemp``'s
is 0600), and is renamed over the target; on any failure the temporary file is removed and the
target is untouched.
"""

from __future__ import annotations

import contextlib
import io
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

#: Prefix and suffix of the temporary files, so stale ones can be recognised and swept.
TMP_PREFIX = "."
TMP_SUFFIX = ".tmp"


def default_file_mode() -> int:
    """The mode a plainly created file gets (0o666 less the umask)."""
    mask = os.umask(0)
    os.umask(mask)
    return 0o666 & ~mask


def _fsync_path(path: str) -> None:
    with open(path, "rb+") as fh:
        os.fsync(fh.fileno())


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike[str]) -> Iterator[Path]:
    """Yield a temporary path beside ``path`` for a writer that wants a file name.

    When the block ends without error the temporary file is fsynced, given the normal file mode
    and renamed to ``path``. For libraries that write by name (``torch.save``, SB3's
    ``model.save``), which may append a suffix: the suffix of ``path`` is kept on the
    temporary name.
    """
    target = Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    prefix = f"{TMP_PREFIX}{target.stem}."
    fd, tmp = tempfile.mkstemp(dir=target.parent, prefix=prefix, suffix=TMP_SUFFIX + target.suffix)
    os.close(fd)
    try:
        yield Path(tmp)
        _fsync_path(tmp)
        os.chmod(tmp, default_file_mode())
        os.replace(tmp, target)
    finally:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)


def atomic_write_bytes(path: str | os.PathLike[str], data: bytes) -> None:
    """Write ``data`` to ``path`` atomically."""
    with atomic_path(path) as tmp, open(tmp, "wb") as fh:
        fh.write(data)


def atomic_write_text(path: str | os.PathLike[str], text: str) -> None:
    """Write ``text`` (UTF-8) to ``path`` atomically."""
    atomic_write_bytes(path, text.encode("utf-8"))


def atomic_write_parquet(path: str | os.PathLike[str], df: Any) -> None:
    """Write a pandas DataFrame as parquet (no index) atomically."""
    buf = io.BytesIO()
    df.to_parquet(buf, index=False)
    atomic_write_bytes(path, buf.getvalue())


def atomic_write_npz(path: str | os.PathLike[str], **arrays: Any) -> None:
    """Write numpy arrays as a compressed ``.npz`` atomically."""
    import numpy as np

    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)
    atomic_write_bytes(path, buf.getvalue())
