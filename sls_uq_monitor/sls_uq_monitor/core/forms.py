"""Coefficient algebra of affine forms: dense coefficient vectors over blocks of source ids.

A value's affine form ``c + sum_j a_j Z_j`` (see ``value``) stores its coefficients as a dense
vector ``a`` with the offset ``o`` of the source id ``a[0]`` belongs to. This module holds the
operations on such (vector, offset) pairs -- linear combination (:func:`lin_comb`), extension by one
source (:func:`_append_source`) -- the registration of new sources with the indexes of kinds the
clip fast path must know about, :func:`release_sources` and the :class:`SourceLease` that releases
one computation's sources once nothing uses them. Coefficient arrays are never
mutated in place, so values can share them.
"""
from __future__ import annotations

import bisect
import weakref

import numpy as np

from .sources import REGISTRY

_EMPTY = np.zeros(0)


def lin_comb(a1, o1, s1, a2, o2, s2):
    """s1*a1 + s2*a2 for coefficient vectors at offsets o1, o2 -> (array, offset)."""
    n1 = a1.shape[0]
    n2 = a2.shape[0]
    if n2 == 0:
        return (a1 if s1 == 1.0 else a1 * s1), o1
    if n1 == 0:
        return (a2 if s2 == 1.0 else a2 * s2), o2
    e1 = o1 + n1
    e2 = o2 + n2
    if o1 <= o2 and e2 <= e1:       # a2's range inside a1's (e.g. state + new source)
        r = a1.copy() if s1 == 1.0 else a1 * s1
        if s2 == 1.0:
            r[o2 - o1:e2 - o1] += a2
        else:
            r[o2 - o1:e2 - o1] += a2 * s2
        return r, o1
    if o2 <= o1 and e1 <= e2:
        r = a2.copy() if s2 == 1.0 else a2 * s2
        if s1 == 1.0:
            r[o1 - o2:e1 - o2] += a1
        else:
            r[o1 - o2:e1 - o2] += a1 * s1
        return r, o2
    o = o1 if o1 < o2 else o2
    r = np.zeros((e1 if e1 > e2 else e2) - o)
    if s1 == 1.0:
        r[o1 - o:e1 - o] = a1
    else:
        np.multiply(a1, s1, out=r[o1 - o:e1 - o])
    if s2 == 1.0:
        r[o2 - o:e2 - o] += a2
    else:
        r[o2 - o:e2 - o] += a2 * s2
    return r, o


#: Coefficient vectors cover whole blocks of source ids (offset and length are multiples of
#: BLOCK), so values built in the same stretch of a loop have identical layouts and combine
#: with a single numpy operation (no re-alignment).
BLOCK = 128


def _append_source(a, o, src_id, coef):
    """Coefficient vector a (offset o) extended to include source src_id with coefficient."""
    n = a.shape[0]
    if n == 0:
        o = src_id - src_id % BLOCK
        r = np.zeros(BLOCK)
        r[src_id - o] = coef
        return r, o
    if src_id < o + n:
        r = a.copy()
        r[src_id - o] = coef
        return r, o
    end = src_id + 1
    end = end + (-end) % BLOCK
    r = np.zeros(end - o)
    r[:n] = a
    r[src_id - o] = coef
    return r, o


def add_source(src):
    """Register ``src`` in the registry (and the heavy / other id indexes); its id."""
    sid = REGISTRY.add(src)
    if src.heavy:
        _HEAVY_IDS.append(sid)
    if src.kind not in ("norm", "uniform", "residual", "phantom"):
        _OTHER_IDS.append(sid)
    return sid


_HEAVY_IDS: list = []    # ids of sources whose tails may be heavier than Gaussian (sorted)
_OTHER_IDS: list = []    # ids of real sources other than norm / uniform / residual (sorted)


def _involves(ids, o, n, a):
    """Does the form (coefficients ``a`` over ids o .. o+n-1) have a non-zero coefficient on one of
    ``ids`` (sorted)? Only non-zero ones count: a block-aligned form also covers older sources it
    does not use, and which of those share its block must not change how it is evaluated."""
    if not ids or ids[-1] < o:
        return False
    i = bisect.bisect_left(ids, o)
    while i < len(ids) and ids[i] < o + n:
        if a[ids[i] - o] != 0.0:
            return True
        i += 1
    return False


def _involves_other(o, n, a):
    return _involves(_OTHER_IDS, o, n, a)


def _involves_heavy(o, n, a):
    return _involves(_HEAVY_IDS, o, n, a)


def release_sources(ids):
    """Release the sources ``ids`` (no live value uses them any more): see
    ``sources.SourceRegistry.release``. Also forgets them in the heavy / other id indexes."""
    ids = np.asarray(ids, dtype=np.int64)
    if ids.size == 0:
        return
    REGISTRY.release(ids)
    lo = int(ids.min())
    for lst in (_HEAVY_IDS, _OTHER_IDS):
        if lst and lst[-1] >= lo:
            gone = set(ids.tolist())
            lst[:] = [i for i in lst if i not in gone]


#: id ranges (first, stop) of leases no object holds any more, released by :func:`release_dead`
_DEAD: list = []


class SourceLease:
    """The sources one computation registered (ids ``first`` .. ``stop - 1``), released from the
    registry once the last object holding the lease is gone.

    An analysis registers hundreds of sources (noise, clip residuals and phantoms) that only its
    own values use; the registry would keep them for the process's life. Every value and result
    set of the computation holds its lease (a reference), so the ids are released only when
    nothing can read them any more. The release is deferred to :func:`release_dead`, which the
    next analysis calls before it registers anything: a finalizer may run inside any allocation
    (the cyclic garbage collector), also in the middle of a registry operation."""
    __slots__ = ("first", "stop", "__weakref__")

    def __init__(self):
        self.first = REGISTRY.n
        self.stop = None

    def close(self):
        """The computation is done: the lease covers every id registered since it was made."""
        self.stop = REGISTRY.n
        fin = weakref.finalize(self, _DEAD.append, (self.first, self.stop))
        fin.atexit = False
        return self

    def __repr__(self):
        return f"SourceLease(ids {self.first}..{self.stop})"


def release_dead(keep=()) -> int:
    """Release the sources of every lease no object holds any more, but not the ids in ``keep``
    (sources that outlive their computation: a run's shared per-run source). Returns the number
    of ids in the released ranges."""
    done = 0
    while _DEAD:
        first, stop = _DEAD.pop()
        done += stop - first
        cuts = sorted(k for k in keep if first <= k < stop)
        for lo, hi in zip([first] + [k + 1 for k in cuts], cuts + [stop]):
            if hi > lo:
                _release_range(lo, hi)
    return done


def _release_range(first, stop):
    REGISTRY.release_range(first, stop)
    for lst in (_HEAVY_IDS, _OTHER_IDS):
        if lst and lst[-1] >= first:
            del lst[bisect.bisect_left(lst, first):bisect.bisect_left(lst, stop)]
