"""numba's on-disk cache for the compiled kernels, in a directory named by a hash of their sources.

numba checks a cached kernel only against the source file of the function it loads (its stamp).
A kernel that calls a compiled function of another file (``pixel_kernels`` inlines
``core.cf_kernels.hermite_cell_inverse``) or reads another module's constant at compile time
(``batch_kernels``: ``core.clip``'s thresholds) would keep running the old code after that other
file changed -- a ``git pull``, an edit -- and say nothing. So every kernel is decorated by
:func:`njit`, numba's own ``njit(cache=True)`` with its cache directory (numba's documented
``config.CACHE_DIR``, set only while the decorator runs: numba fixes a kernel's cache path
then, and other numba users in the process keep theirs) at ``__pycache__/kernels-<hash>``
beside this file, the hash over :data:`KERNEL_SOURCES`; a change to any of them starts a fresh
directory. Where that is not writable, ``~/.cache/sls_uq_monitor/kernels-<hash>``
(``$XDG_CACHE_HOME``); with ``NUMBA_CACHE_DIR`` set, ``$NUMBA_CACHE_DIR/sls_uq_monitor/kernels-<hash>``.
Directories of other hashes untouched for :data:`PRUNE_AFTER_S` are removed (not sooner: a
process still running old code may be saving into its own)."""
from __future__ import annotations

import functools
import hashlib
import os
import shutil
import time
from pathlib import Path

import numba
from numba.core import config

HERE = Path(__file__).resolve().parent
# every module with compiled kernels, and every module whose functions or constants they compile in
# (tests/test_kernel_cache.py checks the list against the kernel modules' imports)
KERNEL_SOURCES = ("core/cf_kernels.py", "pixel_kernels.py", "batch_kernels.py", "core/clip.py",
                  "twin_kernels.py", "kernel_cache.py")
PRUNE_AFTER_S = 7 * 24 * 3600.0


def source_hash(root: Path = HERE) -> str:
    """Hash of the kernel sources under ``root`` (the package)."""
    h = hashlib.sha256()
    for rel in KERNEL_SOURCES:
        h.update(rel.encode())
        h.update((root / rel).read_bytes())
    return h.hexdigest()[:16]


def _writable(root: Path) -> bool:
    try:
        root.mkdir(parents=True, exist_ok=True)
    except OSError:
        return False
    return os.access(root, os.W_OK)


@functools.cache
def cache_dir() -> str:
    """The kernels' cache directory for the current sources (created; old ones pruned)."""
    name = f"kernels-{source_hash()}"
    user = [Path(config.CACHE_DIR) / "sls_uq_monitor"] if config.CACHE_DIR else []   # NUMBA_CACHE_DIR
    roots = user + [HERE / "__pycache__",
             Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "sls_uq_monitor"]
    root = next((r for r in roots if _writable(r)), roots[0])
    now = time.time()
    for old in root.glob("kernels-*"):
        try:
            if old.name != name and now - old.stat().st_mtime > PRUNE_AFTER_S:
                shutil.rmtree(old, ignore_errors=True)
        except OSError:
            pass
    return str(root / name)


def njit(*args, **options):
    """``numba.njit(cache=True, **options)`` with the cache in :func:`cache_dir` (module
    docstring); as a bare ``@njit`` or ``@njit(...)`` (``cache=True`` may be given, not False)."""
    if not options.pop("cache", True):
        raise ValueError("kernel_cache.njit always caches (use numba.njit for an uncached kernel)")

    def decorate(fn):
        before = config.CACHE_DIR
        config.CACHE_DIR = cache_dir()
        try:
            return numba.njit(cache=True, **options)(fn)
        finally:
            config.CACHE_DIR = before
    if args and callable(args[0]) and not options:
        return decorate(args[0])
    return decorate
