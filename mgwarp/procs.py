"""Worker processes that die with their parent, and a quiet Warp start.

Every process pool of mgwarp (``mg generate-demos --workers``, ``mg eval --workers``, ``mg ablate --workers``) is made
here. A worker asks the kernel to kill it when its parent dies (Linux ``PR_SET_PDEATHSIG``) and also watches its parent
id (other systems, and the window before the request took effect), so a ``kill -9`` of the parent leaves no orphan
writing demos or loading the CPU.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import signal
import sys
import tempfile
import threading
import time
from concurrent.futures import ProcessPoolExecutor

PR_SET_PDEATHSIG = 1
CUDA_WARNING = "Could not find or load the NVIDIA CUDA driver"


def die_with_parent(parent_pid: int) -> None:
    """Make this process end when ``parent_pid`` (its parent) does."""
    if sys.platform.startswith("linux"):
        try:
            import ctypes

            ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0)
        except (OSError, AttributeError):
            pass
    if os.getppid() != parent_pid:  # the parent died before the request above
        os._exit(1)

    def watch():
        while os.getppid() == parent_pid:
            time.sleep(1.0)
        os._exit(1)

    threading.Thread(target=watch, name="parent-watch", daemon=True).start()


def _worker_init(parent_pid: int) -> None:
    die_with_parent(parent_pid)
    init_warp_quietly()


def worker_pool(n: int):
    """A spawn-context ``multiprocessing.Pool`` of ``n`` workers that die with this process."""
    return mp.get_context("spawn").Pool(n, initializer=_worker_init, initargs=(os.getpid(),))


def worker_executor(n: int) -> ProcessPoolExecutor:
    """A spawn-context ``ProcessPoolExecutor`` (non-daemonic workers: they may start their own data-loader workers) whose
    workers die with this process."""
    return ProcessPoolExecutor(n, mp_context=mp.get_context("spawn"), initializer=_worker_init, initargs=(os.getpid(),))


_warp_ready = False


def init_warp_quietly() -> bool:
    """``wp.init()`` without Warp's "no CUDA driver" warning on a CPU machine (``mg info`` reports the driver instead) and,
    unless ``MGWARP_WARP_VERBOSE`` is set, without its start banner; any other message of the start is passed through.
    Returns whether Warp sees a CUDA device."""
    global _warp_ready
    import warp as wp

    if not _warp_ready:
        if not os.environ.get("MGWARP_WARP_VERBOSE"):  # mg --verbose / --debug set it
            wp.config.log_level = wp.LOG_WARNING  # no start banner on stdout (Warp 1.19 has no config.quiet; this is it)
        sys.stderr.flush()
        saved = os.dup(2)
        with tempfile.TemporaryFile() as tmp:
            os.dup2(tmp.fileno(), 2)
            try:
                wp.init()
            finally:
                sys.stderr.flush()
                os.dup2(saved, 2)
                os.close(saved)
            tmp.seek(0)
            kept = [ln for ln in tmp.read().decode(errors="replace").splitlines() if CUDA_WARNING not in ln]
        if kept:
            print("\n".join(kept), file=sys.stderr)
        _warp_ready = True
    return bool(wp.is_cuda_available())


__all__ = ["CUDA_WARNING", "die_with_parent", "init_warp_quietly", "PR_SET_PDEATHSIG", "worker_executor", "worker_pool"]
