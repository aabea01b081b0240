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

The cache lives beside the sources (their __pycache__), where the install step compiles it.
An install the user cannot write (a system package, a read-only image) would make numba look
elsewhere and compile again in every new cache location: here the install's compiled cache is
copied once into a writable per-user cache instead (shipped_cache_dir), which numba then
loads. numba's cache entries are keyed by the source's content hash, the signature and the
CPU, so a copy is used only where it is valid, and recompiled where it is not.

Kernels compile with numba's 'numpy' error model: a division by zero gives inf or NaN as in
numpy (never an exception inside a node), and the code is smaller: the cold compile of the LM
and covariance kernels went from 52 s to 34 s with it.
"""

import glob
import hashlib
import os
import shutil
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


def _writable(path: str) -> bool:
    """Return True if a file can be created in the directory path (made if missing)."""
    try:
        os.makedirs(path, exist_ok=True)
        tempfile.TemporaryFile(dir=path).close()
        return True
    except OSError:
        return False


def _user_cache_root():
    """Return a writable per-user cache directory for the kernels, or None."""
    base = os.environ.get('XDG_CACHE_HOME') or os.path.join(os.path.expanduser('~'), '.cache')
    path = os.path.join(base, 'uwb_relpose', 'numba')
    return path if _writable(path) else private_cache_dir()


def shipped_cache_dir():
    """
    Point numba at a writable copy of the install's compiled cache; return its path or None.

    Only where the sources' own __pycache__ cannot be written and NUMBA_CACHE_DIR is not set
    by the user. The copy is made once per source directory (files already there are kept:
    numba replaces stale ones itself).
    """
    if numba.config.CACHE_DIR:
        return None
    here = os.path.dirname(os.path.abspath(__file__))
    tree = os.path.join(here, '__pycache__')
    if _writable(tree):
        return None
    root = _user_cache_root()
    if root is None:
        return None
    try:
        from numba.core.caching import UserProvidedCacheLocator as Locator
    except ImportError:                                  # numba < 0.62
        from numba.core.caching import _UserProvidedCacheLocator as Locator
    dest = os.path.join(root, Locator.get_suitable_cache_subpath(os.path.join(here, 'x.py')))
    try:
        os.makedirs(dest, exist_ok=True)
        copy_cache(tree, dest)
    except OSError:
        return None
    numba.config.CACHE_DIR = root
    return root


# numba checks a cached kernel against its own source file only, not the files whose
# functions it calls (and compiles into itself): after an update that changed, say, linalg.py
# but not lm.py, lm's cache would still load, with the old linear algebra inside. So the
# cache directory carries a digest of all the kernels' sources, and a cache made from other
# sources is dropped before numba reads it (then the kernels compile afresh, once).
DIGEST_FILE = 'uwb_relpose_kernels.digest'


def _read(path: str) -> Optional[str]:
    """Return a small text file's content, or None if it cannot be read."""
    try:
        with open(path) as f:
            return f.read()
    except OSError:
        return None


def copy_cache(tree: str, dest: str) -> None:
    """
    Copy the compiled cache in the directory tree to dest (which must exist).

    Made from other sources (its digest differs), dest is emptied and copied afresh;
    otherwise only the files it lacks are copied (numba replaces stale ones itself).
    """
    renew = _read(os.path.join(dest, DIGEST_FILE)) != _read(os.path.join(tree, DIGEST_FILE))
    if renew:
        _remove_kernel_cache(dest)
    for src in glob.glob(os.path.join(tree, '*.nb[ic]')) + \
            glob.glob(os.path.join(tree, DIGEST_FILE)):
        target = os.path.join(dest, os.path.basename(src))
        if renew or not os.path.exists(target):
            shutil.copy2(src, target)


def sources_digest(folder: Optional[str] = None) -> str:
    """Return the SHA-256 of the kernel sources (every .py file of folder, default this one)."""
    here = folder or os.path.dirname(os.path.abspath(__file__))
    h = hashlib.sha256()
    for path in sorted(glob.glob(os.path.join(here, '*.py'))):
        with open(path, 'rb') as f:
            h.update(os.path.basename(path).encode() + b'\0' + f.read() + b'\0')
    return h.hexdigest()


def _remove_kernel_cache(path: str) -> None:
    """Delete the kernels' cache files (index and code) in the directory path."""
    here = os.path.dirname(os.path.abspath(__file__))
    stems = tuple(os.path.splitext(os.path.basename(f))[0] + '.'
                  for f in glob.glob(os.path.join(here, '*.py')))
    for f in glob.glob(os.path.join(path, '*.nb[ic]')):
        if os.path.basename(f).startswith(stems):
            try:
                os.remove(f)
            except OSError:
                pass


def _cache_probe():                   # a kernel never called: it only tells where the cache is
    return 0


def drop_stale_cache() -> Optional[str]:
    """
    Delete the kernels' cached code if other sources made it; return the cache directory.

    None where there is no cache directory. The digest of the sources that made the cache is
    kept in it (DIGEST_FILE); a cache without one predates it and is dropped too.
    """
    try:
        path = jit()(_cache_probe)._cache._cache_path
    except (AttributeError, RuntimeError):
        return None
    digest = sources_digest()
    stamp = os.path.join(path, DIGEST_FILE)
    if _read(stamp) != digest:
        _remove_kernel_cache(path)
        try:
            os.makedirs(path, exist_ok=True)
            with open(stamp, 'w') as f:
                f.write(digest)
        except OSError:
            pass
    return path


def jit(**options):
    """
    Return a decorator compiling with numba's njit and its on-disk cache (cache=True).

    numba caches beside the source when that directory is writable, else in the user's cache
    directory (~/.cache/numba); with neither (a read-only install run by a user without a
    home) it refuses cache=True at decoration. Then a private temporary directory serves, and
    failing that the kernel compiles in every process (slow start, but it runs).
    """
    options.setdefault('error_model', 'numpy')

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


SHIPPED_CACHE = shipped_cache_dir()
CACHE_DIR = drop_stale_cache()
