"""Atomic file writes: write to a temporary name beside the target, fsync, rename. A killed process leaves no partial file."""

from __future__ import annotations

import contextlib
import os
import tempfile
from pathlib import Path


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


_UMASK = _umask()  # read once at import: setting it per write would race with other threads


@contextlib.contextmanager
def atomic_path(target: str | Path):
    """Yield a temporary path in the target's directory; on success it is renamed over ``target``, else removed."""
    target = Path(target)
    target.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp", dir=target.parent)
    os.close(fd)
    os.chmod(tmp, 0o666 & ~_UMASK)  # mkstemp makes 0600; the finished file gets the usual permissions
    try:
        yield Path(tmp)
        with open(tmp, "rb+") as f:
            os.fsync(f.fileno())
        os.replace(tmp, target)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def atomic_write_bytes(target: str | Path, data: bytes) -> None:
    with atomic_path(target) as tmp:
        tmp.write_bytes(data)


def atomic_write_text(target: str | Path, text: str) -> None:
    atomic_write_bytes(target, text.encode())


def check_writable(path: str | Path, what: str) -> None:
    """ValueError, one line naming ``what``, unless directory ``path`` exists writable or can be created (checked before
    any compute, so a bad output directory fails at once instead of after an episode's or a run's work).

    Creates nothing: the nearest existing ancestor gets a temporary file, removed at once (a real write test: os.access
    says yes to root on a read-only filesystem)."""
    path = Path(path).absolute()
    probe = path
    while not probe.exists():
        probe = probe.parent
    if not probe.is_dir():
        raise ValueError(f"{what}: cannot create {path}: {probe} is a file, not a directory")
    try:
        fd, tmp = tempfile.mkstemp(prefix=".mgwarp-write-test.", dir=probe)
        os.close(fd)
        os.unlink(tmp)
    except OSError as e:
        raise ValueError(f"{what}: {path} is not writable ({probe}: {e.strerror or type(e).__name__})") from None


__all__ = ["atomic_path", "atomic_write_bytes", "atomic_write_text", "check_writable"]
