"""How long runs start: NeRF training, its benchmarks and evaluation with jemalloc preloaded (decay
off) when the system has it, where it was measured faster than glibc; the agent's training loop (and the
benchmarks that time it, ``bench agent`` and ``bench vi``) under glibc, because under jemalloc with decay off
its memory grew with every update; glibc there is tuned never to map memory of its own, and the loop hands
freed memory back each time it logs RSS (the measurements: docs/benchmarks.md, "Allocators"). Set
VIEWIMAG_JEMALLOC=0 to run everything under the default allocator.
"""

from __future__ import annotations

import ctypes.util
import os
import sys
from pathlib import Path

JEMALLOC_CONF = "dirty_decay_ms:-1,muzzy_decay_ms:-1"
_CANDIDATES = ("/usr/lib/x86_64-linux-gnu/libjemalloc.so.2", "/usr/lib/aarch64-linux-gnu/libjemalloc.so.2",
               "/usr/lib64/libjemalloc.so.2", "/usr/local/lib/libjemalloc.so.2")


def jemalloc_path() -> str | None:
    for path in _CANDIDATES:
        if Path(path).exists():
            return path
    return ctypes.util.find_library("jemalloc")


def jemalloc_preloaded() -> bool:
    return "jemalloc" in os.environ.get("LD_PRELOAD", "")


def reexec_with_jemalloc(argv: list[str]) -> None:
    """Replace this process by ``python -m viewimag.cli argv`` with jemalloc preloaded, if possible."""
    if os.environ.get("VIEWIMAG_JEMALLOC", "1") == "0" or jemalloc_preloaded():
        return
    lib = jemalloc_path()
    if lib is None:
        return
    preload = " ".join(filter(None, [lib, os.environ.get("LD_PRELOAD", "")]))
    env = dict(os.environ, LD_PRELOAD=preload, MALLOC_CONF=os.environ.get("MALLOC_CONF", JEMALLOC_CONF))
    sys.stdout.flush()
    os.execve(sys.executable, [sys.executable, "-m", "viewimag.cli", *argv], env)


def apply_thread_limit() -> None:
    """Honour VIEWIMAG_THREADS (set by sweeps so that parallel runs do not oversubscribe the cores)."""
    threads = os.environ.get("VIEWIMAG_THREADS")
    if threads:
        import torch

        torch.set_num_threads(int(threads))


# mallopt's parameters (malloc.h). glibc maps every block above its mmap threshold (32 MiB at most) afresh and
# unmaps it when freed, so each update of a two-view model faulted its largest tensors in anew; with mmap off
# every block comes from the heap, reused without page faults. Freed memory is kept (no automatic trim) and
# handed back by ``release_freed_memory``.
_M_TRIM_THRESHOLD, _M_TOP_PAD, _M_MMAP_MAX = -1, -2, -4
_GLIBC_TRAINING = ((_M_MMAP_MAX, 0), (_M_TRIM_THRESHOLD, 2**31 - 1), (_M_TOP_PAD, 256 * 2**20))
_LIBC = ctypes.CDLL(None)  # the process's C library (glibc, or another without these functions)
_glibc_tuned = False


def tune_glibc_for_training() -> bool:
    """Set glibc's malloc for the training loop (docs/benchmarks.md, "Allocators"); False where the C
    library is not glibc or refuses a setting. VIEWIMAG_GLIBC_TUNING=0 keeps glibc's defaults."""
    if os.environ.get("VIEWIMAG_GLIBC_TUNING", "1") == "0":
        return False
    global _glibc_tuned
    if not hasattr(_LIBC, "mallopt") or jemalloc_preloaded():
        return False
    _glibc_tuned = all(_LIBC.mallopt(param, value) == 1 for param, value in _GLIBC_TRAINING)
    return _glibc_tuned


def allocator() -> str:
    """The allocator this process runs under, for its provenance."""
    if jemalloc_preloaded():
        return f"jemalloc ({os.environ.get('MALLOC_CONF', 'default settings')})"
    return "glibc, tuned for training" if _glibc_tuned else "the C library's malloc, default settings"


def release_freed_memory() -> None:
    """Hand the pages glibc keeps of freed memory back to the system (``malloc_trim``): after a transient
    peak, such as the first behaviour update, glibc retains them, and RSS would read as growth that is not
    live data. Nothing happens under another C library."""
    if hasattr(_LIBC, "malloc_trim"):
        _LIBC.malloc_trim(0)


def rss_mb() -> float:
    """This process's resident memory in MiB now (Linux's /proc), else its peak (getrusage)."""
    try:
        resident_pages = int(Path("/proc/self/statm").read_text().split()[1])
        return resident_pages * os.sysconf("SC_PAGE_SIZE") / 2**20
    except (OSError, ValueError, IndexError):
        import resource

        peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss  # KiB on Linux, bytes on macOS
        return peak / (2**20 if sys.platform == "darwin" else 2**10)
