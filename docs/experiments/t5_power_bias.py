"""What t(5)'s residual power bias is not (issue #11): an experiment, not part of the product (run:
`python docs/experiments/t5_power_bias.py`, ~6 min, ~1 GB).

The exact method with derived remainders (``core.clip._TailRemainders``) leaves t(5)'s power at
W1 4.71 sampling errors of a 10^6-sample Monte Carlo at k = 197 (``bench_families``; the null's 95 %
quantile of the max over 200 iterations is 3.19). Each variant below changes one approximation of
the split clip linearisation, by patching it in this process, and reports the power's W1 over the
MC's sampling error at k = 120..199 against the same MC as bench_families (its seed for t(5)).

Measured (session 17; max over k = 120..199 (at k), k = 140 / 160 / 180 / 199, mean over k):
- the method as it is: 4.71 (197), 2.25 / 1.33 / 2.60 / 2.77, mean 2.02. At k = 197 the power's
  mean is 4.2 standard errors of the MC's mean low and its std 2.9 standard errors low; its 1 %
  quantile 1.3e-3 W high: mostly a shift.
- the split's rest R of u from its exact law (a COS law per clip, the derived pairs joint) instead
  of Gaussian + Edgeworth with the derived terms as Gaussian: 4.71 (197), 2.26 / 1.34 / 2.61 /
  2.78, mean 2.03. Not the rest's law.
- 2049 split nodes instead of 513: 4.71 (197), the same to two digits. Not the quadrature.
- the derived terms' third cumulant in the rest's Edgeworth terms: 7.27 (168), mean 4.21; with the
  fourth too: 24.2 (181). Worse (their law is a rare far-tail excess).
- the remainder's independent Gaussian rest with 0x / 2x its variance: 7.01 (197) / 5.52 (196).
  Its variance is right; what it lacks is its dependence on Z_j and R beyond E[rho | Z_j].
So what is left is the method's own idea (E[rho | Z_j] plus an independent Gaussian rest, whose
Monte Carlo emulation reaches ~2.5 over two MCs' error at 10^6 samples,
docs/experiments/anti_windup_remainder.py): the next step is a remainder that depends on R too.
"""
import os
import sys

import numpy as np

from sls_uq_monitor import analysis
from sls_uq_monitor import bench_families as bf
from sls_uq_monitor.core import clip as C
from sls_uq_monitor.core import sources as S
from sls_uq_monitor.core.affine_law import affine_distribution
from sls_uq_monitor.core.sources import REGISTRY
from sls_uq_monitor.core.value import _new

NAME = "t(5)"
KEEP = list(range(120, 200))
CACHE = "/tmp/t5_power_bias_mc.npz"


def reference():
    """The power's sorted 10^6-sample MC and its sampling error at KEEP (bench_families' seed)."""
    if not os.path.exists(CACHE):
        fam = bf.families()
        sc = analysis.load_scenario("paper-gaussian")
        _, p = bf.monte_carlo(sc, fam[NAME], 10**6, 200, KEEP, seed=20261215 + 1000 * list(fam).index(NAME))
        se = np.array([bf._sampling_error(p[i].astype(float)) for i in range(len(KEEP))])
        np.savez(CACHE, ps=np.sort(p, axis=1), se=se)
    d = np.load(CACHE)
    return d["ps"], d["se"]


def run(label, ps, se):
    C._SPLIT[0] = None
    sc = analysis.load_scenario("paper-gaussian")
    res = analysis.propagate(sc, method="exact", noise=bf.families()[NAME], iterations=200)
    r = np.array([bf.w1_sorted(res.power[k], ps[i].astype(float)) / se[i] for i, k in enumerate(KEEP)])
    at = [r[KEEP.index(k)] for k in (140, 160, 180, 199)]
    print(f"{label:58s} max {r.max():5.2f} (k = {KEEP[int(r.argmax())]}), k = 140/160/180/199: "
          + " / ".join(f"{v:.2f}" for v in at) + f", mean {r.mean():.2f}", flush=True)
    return res


def _exact_rest_setup(orig):
    """_split_setup that also keeps the exact law of the rest R (a COS law with the pairs joint)
    as the functions G1(d) = E (R - d)+ and H(d) = int_d^inf r P(R > r) dr on its grid."""
    def setup(c, a, o, n, var):
        st = orig(c, a, o, n, var)
        if st is None:
            return None
        r = a.copy()
        r[st[9]] = 0.0
        xr, wr = affine_distribution(_new(0.0, r, o, "clip", (None,)), 1e-7)._quad()
        order = np.argsort(xr)
        xr, wr = xr[order], wr[order]
        tail = np.clip(1.0 - np.cumsum(wr), 0.0, None)
        h = np.diff(xr)
        g1 = np.concatenate((np.cumsum((0.5 * (tail[1:] + tail[:-1]) * h)[::-1])[::-1], [0.0]))
        g2 = np.concatenate((np.cumsum((0.5 * (xr[1:] * tail[1:] + xr[:-1] * tail[:-1]) * h)[::-1])[::-1], [0.0]))
        _LAWS[id(st)] = (xr, g1, g2, float(wr @ xr))
        return st
    return setup


_LAWS = {}


def _conditional(st, t):
    """E[U_t | x_n] and E[U_t^2 | x_n] on the nodes with R's exact law (NaN where the grid ends)."""
    y = st[4]
    xr, g1, g2, mean_r = _LAWS[id(st)]
    d = t - y
    m = np.where(d < xr[0], mean_r - d, np.interp(d, xr, g1, right=0.0))
    m2 = np.where(d < xr[0], np.nan, 2.0 * (np.interp(d, xr, g2, right=0.0) - d * np.interp(d, xr, g1, right=0.0)))
    return m, m2


def _exact_rest_tail(orig):
    def tail(st, t):
        m, m2 = _conditional(st, t)
        if np.isnan(m2).any():
            return orig(st, t)
        return float(st[2] @ m), float(st[2] @ m2), float(st[3] @ m), 0.0
    return tail


def _exact_rest_excess(st, t):
    """clip._split_conditional_excess with R's exact law (the kernel's representation rule)."""
    x, w, y = st[1], st[2], st[4]
    m = _conditional(st, t)[0].copy()
    low = m - (y - t)
    m[np.abs(m) <= 1e-15 * np.abs(m).max()] = 0.0
    low[np.abs(low) <= 1e-15 * np.abs(low).max()] = 0.0
    big = w >= S.DERIVED_MIN_WEIGHT
    flip = np.count_nonzero(low[big]) < np.count_nonzero(m[big])
    M = low if flip else m
    return M, float(w @ M), float((x * w) @ M), flip


def _with_derived_cumulants(orig, k3_on, k4_on):
    def setup(c, a, o, n, var):
        st = orig(c, a, o, n, var)
        if st is None:
            return None
        aj, x, w, xw, y, s, k3, k4, lam, i, suffix, cc, _ = st
        r = np.where(REGISTRY.kind[o:o + n] == C._DERIVED_KIND, a, 0.0)
        k3 += float((r * r * r) @ REGISTRY.k3[o:o + n]) if k3_on else 0.0
        k4 += float((r ** 4) @ REGISTRY.k4[o:o + n]) if k4_on else 0.0
        return (aj, x, w, xw, y, s, k3, k4, abs(k3) / s ** 3 + abs(k4) / s ** 4, i, suffix, cc,
                C._edgeworth_coefficients(s, k3, k4))
    return setup


def main():
    ps, se = reference()
    res = run("the method as it is", ps, se)
    i = KEEP.index(197)
    x = ps[i].astype(float)
    m, s = x.mean(), x.std()
    kurt = float((((x - m) / s) ** 4).mean())
    d = res.power[197]
    print(f"  k = 197: mean {(d.mean() - m) / (s / np.sqrt(x.size)):+.2f} standard errors, std "
          f"{(d.std() - s) / (s * np.sqrt((kurt - 1.0) / (4 * x.size))):+.2f}, 1 % quantile "
          f"{float(d.quantile(0.01)) - float(np.quantile(x, 0.01)):+.2e} W")
    setup, tail, excess = C._split_setup, C._split_tail, C._split_conditional_excess
    try:
        C._split_setup, C._split_tail = _exact_rest_setup(setup), _exact_rest_tail(tail)
        C._split_conditional_excess = _exact_rest_excess
        run("the split's rest R from its exact law", ps, se)
        C._split_setup, C._split_tail, C._split_conditional_excess = setup, tail, excess
        C.SPLIT_NODES = 2049
        for p in list(S._PROTOTYPES.values()) + list(S._LIVE_PROTOTYPES.values()):
            p.__dict__.pop("_split_nodes_unit", None)
        run("2049 split nodes", ps, se)
        C.SPLIT_NODES = 513
        for p in list(S._PROTOTYPES.values()) + list(S._LIVE_PROTOTYPES.values()):
            p.__dict__.pop("_split_nodes_unit", None)
        C._split_setup = _with_derived_cumulants(setup, True, False)
        run("the derived terms' k3 in the rest", ps, se)
        C._split_setup = _with_derived_cumulants(setup, True, True)
        run("the derived terms' k3 and k4 in the rest", ps, se)
        C._split_setup = setup
        cov = C._TailRemainders._cov
        for f in (0.0, 2.0):
            C._TailRemainders._cov = lambda self, a, b, f=f: f * cov(self, a, b)
            run(f"the independent rest's variance x {f:g}", ps, se)
        C._TailRemainders._cov = cov
    finally:
        C._split_setup, C._split_tail, C._split_conditional_excess = setup, tail, excess


if __name__ == "__main__":
    sys.exit(main())
