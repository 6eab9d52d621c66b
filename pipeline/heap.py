"""Keep freed memory in a worker's heap, so that the arrays of the next image are not mapped afresh.

glibc's malloc serves a request above its mmap threshold with a fresh mapping and unmaps it when the
array is freed; the threshold adapts upwards to what was freed, but never past 32 MiB. A 12 MP photo's
arrays (a 48 MiB depth map, 144 MiB of coordinates) are all above that, so every image page-faulted
its whole working set in again: each lift of one 4000×3000 scene took 53 k minor faults and
180-400 ms of kernel time beside its 300 ms of work, 1.7-2.4× the CPU (1.4-1.9× at 16 MP), and the
pipeline's whole sequential loop over such images used 1.2-1.6× the CPU an image (docs/benchmarks.md,
sixteenth session). With both thresholds raised the arrays come from the heap and go back to it: no faults
after the first image; the process holds its peak memory between images instead of giving it back.
The arrays of 640×480 images come from the heap anyway once the threshold has adapted to them; there
the pipeline's loop faulted less (2 500 → 680 faults an image) and its CPU moved within the noise.

`keep_freed` is called where a worker starts its work (runner's task steps and model actors) with
`ray.heap_keep_mib`; it changes nothing off glibc (mallopt is missing, or refuses).
"""

from __future__ import annotations

import ctypes

M_TRIM_THRESHOLD = -1  # malloc.h: free memory at the top of the heap beyond this goes back to the kernel
M_MMAP_THRESHOLD = -3  # malloc.h: requests from this size up get a mapping of their own
MAX_MIB = 2047  # mallopt takes a C int of bytes

_set: int | None = None  # the MiB this process was set to


def keep_freed(mib: int) -> bool:
    """Raise this process's malloc mmap and trim thresholds to `mib` MiB (module doc), once per value.

    0 leaves the C library's defaults (and a process already set keeps its setting: glibc has no way
    back to its adaptive threshold). Returns whether both thresholds are set to `mib` now (False where
    mallopt refused one of them)."""
    global _set
    mib = int(mib)
    if not 0 < mib <= MAX_MIB:
        if mib:
            raise ValueError(f"heap_keep_mib must be in [0, {MAX_MIB}], got {mib}")
        return False
    if _set == mib:
        return True
    try:
        mallopt = ctypes.CDLL(None).mallopt
    except (AttributeError, OSError):  # not glibc (macOS has no mallopt)
        return False
    mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
    nbytes = mib << 20
    if mallopt(M_MMAP_THRESHOLD, nbytes) != 1 or mallopt(M_TRIM_THRESHOLD, nbytes) != 1:
        return False
    _set = mib
    return True
