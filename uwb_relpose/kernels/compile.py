"""
How the kernels are compiled: numba's njit with an on-disk cache, and the calling conventions.

Every kernel is `jit()`-decorated: numba compiles it at its first call (or loads the machine
code from its cache) for the argument types of that call. Two conventions keep the number of
compiled versions small, which is what a cold start pays for:

- every array argument goes through `kernel_array` (writable, aligned, C-ordered float64): a
  read-only or strided array is another numba type and would cost a compile of its own;
- absent optional inputs are passed as small stand-in arrays of the same type, with a flag.

Threaded kernels (`parallel=True`) run on numba's threads for batches of PARALLEL_MIN_PROBLEMS
or more; one at a time per process (see PARALLEL_LOCK).
"""

import os
import stat
import tempfile
import threading
from typing import Optional
import warnings

import numba
from numba import njit
import numpy as np


def private_cache_dir() -> Optional[str]:
    """Return a cache directory only this user can write (made if missing), or None."""
    path = os.path.join(tempfile.gettempdir(), f'uwb_relpose-numba-{os.getuid()}')
    try:
        os.makedirs(path, mode=0o700, exist_ok=True)
        st = os.lstat(path)
    except OSError:
        return None
    # Cached code is loaded and run: never use a directory someone else could have filled.
    if st.st_uid != os.getuid() or not stat.S_ISDIR(st.st_mode) or st.st_mode & 0o022:
        return None
    return path


def jit(**options):
    """
    Return a decorator compiling with numba's njit and its on-disk cache (cache=True).

    numba caches beside the source when that directory is writable, else in the user's cache
    directory (~/.cache/numba); with neither (a read-only install run by a user without a
    home) it refuses cache=True at decoration. Then a private temporary directory serves, and
    failing that the kernel compiles in every process (slow start, but it runs).
    """
    def decorate(fn):
        try:
            return njit(cache=True, **options)(fn)
        except RuntimeError:
            if not numba.config.CACHE_DIR:
                numba.config.CACHE_DIR = private_cache_dir() or ''
            if numba.config.CACHE_DIR:
                try:
                    return njit(cache=True, **options)(fn)
                except RuntimeError:
                    pass
            warnings.warn('uwb_relpose.kernels: no writable numba cache directory (set '
                          'NUMBA_CACHE_DIR); compiling the kernels in this process')
            return njit(cache=False, **options)(fn)
    return decorate


_F64 = np.dtype(np.float64)


def kernel_array(a) -> np.ndarray:
    """
    Return a as a writable, aligned, C-ordered float64 array (itself when it is one already).

    numba types a read-only array (e.g. a Layout's tags) differently from a writable one, and
    each new type costs a full compile: every kernel argument goes through here.
    """
    if type(a) is np.ndarray and a.dtype is _F64 and a.flags.carray:   # C, aligned, writable
        return a
    return np.require(a, np.float64, ['C', 'A', 'W'])


def kernel_flags(a, k: int) -> np.ndarray:
    """Return a writable C-ordered bool array of a (None: K False; a bool: K copies of it)."""
    if type(a) is np.ndarray and a.dtype == np.bool_ and a.flags.c_contiguous and \
            a.flags.writeable:
        return a
    out = np.empty(np.shape(a) if a is not None and np.ndim(a) else (k,), np.bool_)
    out[...] = False if a is None else a
    return out


# Batches of at least this many problems are spread over numba's threads by default: below
# it the threads' start-up costs more than they save.
PARALLEL_MIN_PROBLEMS = 64

# One threaded kernel at a time per process: numba's workqueue threading layer (the one left
# where neither TBB nor OpenMP is installed) must not be entered from two Python threads at
# once, so a call that finds the threads busy runs serially instead.
PARALLEL_LOCK = threading.Lock()


def use_parallel(k: int, parallel: Optional[bool]) -> bool:
    """Return whether a batch of k problems runs on numba's threads (None: by its size)."""
    if parallel is None:
        parallel = k >= PARALLEL_MIN_PROBLEMS
    return bool(parallel) and k > 1 and numba.get_num_threads() > 1


def chunks() -> int:
    """Return how many contiguous blocks a threaded kernel splits its problems into."""
    return 4 * numba.get_num_threads()
