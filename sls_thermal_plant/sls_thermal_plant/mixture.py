"""Finite mixtures of frozen continuous scipy.stats distributions, as one frozen-distribution-like
object: what the camera draws a mixture noise from (``measurement_noise``) and what the
uncertainty core builds a mixture source from (``sls_uq_monitor.core.mixture``).

Written here because scipy's frozen distributions have no mixture (``scipy.stats.Mixture`` belongs
to the new random-variable interface, whose methods -- ``sample``, ``icdf`` -- the rest of the
project, written against ``rvs`` / ``ppf``, does not use). Pure numpy/scipy, no ROS.
"""
from __future__ import annotations

import math

import numpy as np
from scipy import stats


def _check_component(comp, what):
    if not (hasattr(comp, "dist") and isinstance(getattr(comp, "dist", None), stats.rv_continuous)):
        raise TypeError(f"mixture: {what} must be a frozen continuous scipy.stats distribution, got "
                        f"{type(comp).__name__}")


class _MixtureFamily:
    name = "mixture"


class Mixture:
    """A finite mixture of frozen continuous scipy.stats distributions, usable as a source spec
    (``core.source(core.mixture(weights, components))``): weights > 0 (normalised to sum 1),
    components each with finite mean and variance. Natural-unit ``mean var std cdf sf pdf ppf
    isf rvs`` as a frozen scipy distribution has them (the quantile by bisection of the exact
    mixture cdf, to double precision)."""

    def __init__(self, weights, components):
        comps = list(components)
        w = np.asarray(weights, dtype=float).reshape(-1)
        if len(comps) < 1 or w.size != len(comps):
            raise ValueError(f"mixture: need as many weights as components, got {w.size} weights for "
                             f"{len(comps)} components")
        if not np.all(np.isfinite(w)) or np.any(w <= 0):
            raise ValueError(f"mixture: weights must be finite and > 0, got {w.tolist()}")
        for i, c in enumerate(comps):
            _check_component(c, f"component {i}")
        self.weights = w / w.sum()
        self.components = tuple(comps)
        # what code that labels a frozen scipy distribution reads (``dist.dist.name``)
        self.dist = _MixtureFamily
        raw = np.zeros(5)
        for i, (wi, c) in enumerate(zip(self.weights, comps)):
            m, v, sk, ku = (float(np.asarray(q)) for q in c.stats(moments="mvsk"))
            if not (math.isfinite(m) and math.isfinite(v)):
                raise ValueError(f"mixture: component {i} ({c.dist.name}) has no finite mean and "
                                 f"variance (mean={m}, var={v})")
            sd = math.sqrt(v)
            sk = sk if math.isfinite(sk) else 0.0
            ku = ku if math.isfinite(ku) else math.inf
            # raw moments of the component from its central ones
            c2, c3, c4 = v, sk * sd ** 3, (ku + 3.0) * v * v
            raw += wi * np.array([1.0, m, m * m + c2, m ** 3 + 3 * m * c2 + c3,
                                  m ** 4 + 6 * m * m * c2 + 4 * m * c3 + c4])
        mu = raw[1]
        var = raw[2] - mu * mu
        if not var > 0:
            raise ValueError("mixture: zero variance")
        self._mean, self._var = float(mu), float(var)
        m3 = raw[3] - 3 * mu * raw[2] + 2 * mu ** 3
        m4 = raw[4] - 4 * mu * raw[3] + 6 * mu * mu * raw[2] - 3 * mu ** 4
        self._skew = float(m3 / var ** 1.5)
        self._exkurt = float(m4 / var ** 2 - 3.0) if math.isfinite(m4) else math.inf
        sup = [tuple(float(b) for b in c.support()) for c in comps]
        self._support = (min(a for a, _ in sup), max(b for _, b in sup))

    def mean(self):
        return self._mean

    def var(self):
        return self._var

    def std(self):
        return math.sqrt(self._var)

    def support(self):
        return self._support

    def stats(self, moments="mv"):
        table = {"m": self._mean, "v": self._var, "s": self._skew, "k": self._exkurt}
        return tuple(table[k] for k in moments)

    def cdf(self, x):
        x = np.asarray(x, dtype=float)
        return sum(w * c.cdf(x) for w, c in zip(self.weights, self.components))

    def sf(self, x):
        x = np.asarray(x, dtype=float)
        return sum(w * c.sf(x) for w, c in zip(self.weights, self.components))

    def pdf(self, x):
        x = np.asarray(x, dtype=float)
        return sum(w * c.pdf(x) for w, c in zip(self.weights, self.components))

    def _solve(self, fn, target, decreasing):
        """x with fn(x) = target (fn monotone), by bisection inside the components' quantiles."""
        target = np.asarray(target, dtype=float)
        lo = np.full(target.shape, min(float(c.ppf(1e-300)) for c in self.components))
        hi = np.full(target.shape, max(float(c.isf(1e-300)) for c in self.components))
        lo = np.where(np.isfinite(lo), lo, self._mean - 1e3 * self.std())
        hi = np.where(np.isfinite(hi), hi, self._mean + 1e3 * self.std())
        for _ in range(200):
            mid = 0.5 * (lo + hi)
            f = fn(mid)
            up = (f > target) if decreasing else (f < target)
            lo = np.where(up, mid, lo)
            hi = np.where(up, hi, mid)
            if np.all(hi - lo <= 4e-16 * np.maximum(np.abs(lo), np.abs(hi)) + 1e-300):
                break
        return 0.5 * (lo + hi)

    def ppf(self, q):
        q = np.asarray(q, dtype=float)
        out = self._solve(self.cdf, q, decreasing=False)
        return np.where(q <= 0, self._support[0], np.where(q >= 1, self._support[1], out))

    def isf(self, q):
        q = np.asarray(q, dtype=float)
        out = self._solve(self.sf, q, decreasing=True)
        return np.where(q <= 0, self._support[1], np.where(q >= 1, self._support[0], out))

    def rvs(self, size=None, random_state=None):
        rng = np.random.default_rng(random_state) if not isinstance(random_state, np.random.Generator) \
            else random_state
        n = int(np.prod(size)) if size is not None else 1
        pick = rng.choice(len(self.components), size=n, p=self.weights)
        out = np.empty(n)
        for i, c in enumerate(self.components):
            sel = pick == i
            if sel.any():
                out[sel] = c.rvs(size=int(sel.sum()), random_state=rng)
        return out.reshape(size) if size is not None else float(out[0])

    def __repr__(self):
        parts = ", ".join(f"{w:.3g}*{c.dist.name}" for w, c in zip(self.weights, self.components))
        return f"mixture({parts})"
