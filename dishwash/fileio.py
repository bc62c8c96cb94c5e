"""Writing files so that a reader never sees half of one: write beside, then rename.

Temporary files and folders come out of `tempfile` readable by the owner only; what is
published gets the permissions the user's umask gives an ordinary new file or folder.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from pathlib import Path


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def atomic_write(path: Path, data: bytes | str) -> Path:
    """Writes `data` to `path` through a temporary file in the same folder."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.tmp-")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data.encode() if isinstance(data, str) else data)
        os.chmod(tmp, 0o666 & ~_umask())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path


def staging_dir(out: Path, overwrite: bool = False) -> Path:
    """A new temporary folder beside `out` to fill and then `publish_dir`; refuses an
    existing `out` unless `overwrite`."""
    out = Path(out)
    if out.exists() and not overwrite:
        raise FileExistsError(f"{out}: already exists")
    out.parent.mkdir(parents=True, exist_ok=True)
    return Path(tempfile.mkdtemp(prefix=f".{out.name}.partial-", dir=out.parent))


def publish_file(tmp: Path, out: Path) -> Path:
    os.chmod(tmp, 0o666 & ~_umask())
    os.replace(tmp, out)
    return Path(out)


def publish_dir(tmp: Path, out: Path) -> Path:
    """Moves a finished temporary folder to `out` (replacing what was there)."""
    os.chmod(tmp, 0o777 & ~_umask())
    out = Path(out)
    if out.exists():
        shutil.rmtree(out)
    os.replace(tmp, out)
    return out
