"""The clip linearisation of forms with non-Gaussian, non-uniform sources (``core.clip``'s split:
the dominant source by quadrature over its nodes, the rest Gaussian + Edgeworth terms), against
independent references: scipy's adaptive quadrature over the dominant source's density (rest
Gaussian: the split is then exact up to its node rule), and the exact (COS) law of the whole
form (rest of several non-Gaussian terms: within the split's own error estimate)."""
import math

import numpy as np
import pytest
from scipy import integrate, special, stats

from sls_uq_monitor import core as uq
from sls_uq_monitor.bench_families import families
from sls_uq_monitor.core import clip as C
from sls_uq_monitor.core.sources import REGISTRY

FAM = families()
DOMINANT = ["t(5)", "lognorm(0.5)", "weibull_min(1.5)", "laplace", "beta(2,5)", "gamma(3)"]


def _form(v):
    c, a, o = v._c, v._a, v._o
    var = float(a * a @ REGISTRY.var[o:o + a.size])
    return c, a, o, var


def _gauss_tail(m, s):
    """(E (m + sG)_+, E (m + sG)_+^2) for a standard normal G."""
    z = m / s
    q, ph = special.ndtr(z), math.exp(-0.5 * z * z) / math.sqrt(2 * math.pi)
    return s * ph + m * q, (m * m + s * s) * q + m * s * ph


@pytest.mark.parametrize("name", DOMINANT)
@pytest.mark.parametrize("t_sd", [-2.5, 0.0, 1.5, 3.5])
def test_split_with_gaussian_rest_matches_adaptive_quadrature(name, t_sd):
    dist = FAM[name]
    a1, g = 0.8, 0.35
    v = 1.0 + a1 * uq.source(dist) + g * uq.source(stats.norm(0.0, 0.5))
    c, a, o, var = _form(v)
    st = C._split_setup(c, a, o, a.size, var)
    assert st is not None and st[6] == 0.0 and st[7] == 0.0     # Gaussian rest: no Edgeworth terms
    sd = math.sqrt(var)
    t = c + t_sd * sd
    eu, eu2, ezu, corr = C._split_tail(st, t)
    # reference: integrate over X ~ dist (std 0.5; Z = X / 0.5) with scipy's adaptive rule
    s = 0.5 * g
    lo, hi = (float(b) for b in dist.support())
    lo, hi = (lo if math.isfinite(lo) else float(dist.ppf(1e-15)), hi if math.isfinite(hi) else float(dist.isf(1e-15)))
    kw = dict(limit=400, epsabs=1e-13, epsrel=1e-11, points=[float(dist.ppf(p)) for p in (0.1, 0.5, 0.9)])
    ref = [integrate.quad(lambda x, k=k, f=f: dist.pdf(x) * f(x, k), lo, hi, **kw)[0]
           for f, k in ((lambda x, k: _gauss_tail(c + a1 * x - t, s)[k], 0),
                        (lambda x, k: _gauss_tail(c + a1 * x - t, s)[k], 1),
                        (lambda x, k: x / 0.5 * _gauss_tail(c + a1 * x - t, s)[k], 0))]
    assert corr == 0.0
    assert eu == pytest.approx(ref[0], abs=2e-8 * sd)
    assert eu2 == pytest.approx(ref[1], abs=2e-8 * var)
    assert ezu == pytest.approx(ref[2], abs=2e-8 * sd)


@pytest.mark.parametrize("name", DOMINANT)
def test_split_with_non_gaussian_rest_within_its_error_estimate_of_the_exact_law(name):
    # a loop-like form: one dominant term, eight smaller ones of the same family, a Gaussian (the
    # rest's excess kurtosis ~0.9, above the loop's 0.04-0.5). The estimate is not a bound: in the
    # far tail of a skewed rest it can be exceeded (lognorm at -3 sd: 6e-6 sd vs 2e-6), so the
    # check allows 1e-5 sd on top of it (the bugs it guards against are ~1e-3 sd)
    dist = FAM[name]
    coefs = [0.8, 0.2, -0.18, 0.15, 0.14, -0.12, 0.1, 0.09, 0.08]
    v = 2.0 + sum(k * uq.source(dist) for k in coefs) + 0.1 * uq.source(stats.norm(0.0, 0.5))
    c, a, o, var = _form(v)
    sd = math.sqrt(var)
    st = C._split_setup(c, a, o, a.size, var)
    assert st is not None and st[7] != 0.0
    nodes, w = uq.evaluate(v)._quad()                  # the exact (COS) law of v
    # the COS interval cuts off some of a heavy tail's second moment: the reference's own error
    ref_var_err = abs(float(((nodes - c) ** 2) @ w) - var)
    accepted = 0
    for t_sd in (-3.0, -1.0, 0.5, 2.0, 3.5):
        t = c + t_sd * sd
        eu, eu2, _, corr = C._split_tail(st, t)
        est = st[8] * corr                             # the split's error estimate at t
        if est > C.CLIP_CLOSED_REL * sd:               # the split declines: the COS path instead
            continue
        accepted += 1
        ref1 = float(np.maximum(nodes - t, 0.0) @ w)
        ref2 = float(np.maximum(nodes - t, 0.0) ** 2 @ w)
        assert abs(eu - ref1) <= est + 1e-5 * sd, (t_sd, eu, ref1, est)
        assert abs(eu2 - ref2) <= 2.0 * sd * (est + 1e-5 * sd) + ref_var_err, (t_sd, eu2, ref2, est)
    assert accepted >= 3


def test_clip_plan_uses_the_split_and_keeps_the_moments():
    dist = FAM["t(5)"]
    coefs = [0.8, 0.2, -0.18, 0.15, 0.14, -0.12, 0.1, 0.09, 0.08]
    v = 2.0 + sum(k * uq.source(dist) for k in coefs) + 0.1 * uq.source(stats.norm(0.0, 0.5))
    c, a, o, var = _form(v)
    sd = math.sqrt(var)
    lo, hi = 0.0, c + 2.0 * sd
    C._SPLIT[0] = None
    plan = C.clip_plan(c, a, o, lo, hi)
    assert plan[0] == "shared"
    nodes, w = uq.evaluate(v)._quad()
    g = np.clip(nodes, lo, hi)
    mean, var_g = float(g @ w), float((g * g) @ w) - float(g @ w) ** 2
    cov = float((g * (nodes - c)) @ w)
    _, eg, coefs_p, o2, shared, terms, err3 = plan
    comb, dcomb = shared.combination(terms)
    sr = math.hypot(*comb, *dcomb)   # the remainder's std (independent and derived parts: orthonormal)
    err = err3 / 3.0      # the split's error estimate, carried by a phantom
    assert 0.0 < err < C.CLIP_CLOSED_REL * sd
    ref_var_err = abs(float(((nodes - c) ** 2) @ w) - var)
    tol = err + 1e-5 * sd
    vv = REGISTRY.var[o2:o2 + coefs_p.size]
    assert eg == pytest.approx(mean, abs=tol)
    assert float((coefs_p * vv) @ a) == pytest.approx(cov, abs=3.0 * sd * tol + ref_var_err)   # Cov(clip, v)
    assert float((coefs_p * coefs_p) @ vv) + sr * sr == pytest.approx(var_g, abs=3.0 * sd * tol + ref_var_err)


def test_split_declines_a_rest_with_infinite_kurtosis():
    v = uq.source(FAM["t(5)"]) + 0.1 * uq.source(stats.t(3)) + 0.2 * uq.source(stats.norm())   # t(3) in the rest
    c, a, o, var = _form(v)
    assert C._split_setup(c, a, o, a.size, var) is None


def _pid_clamps(u, lo, hi):
    """The PID's clamp and its anti-windup excess, as ``sls_pid_controller.pid`` writes them."""
    power = np.clip(u, lo, hi)
    excess = (np.maximum(u, hi) - hi) - (lo - np.minimum(u, lo))
    return power, excess


def test_the_clamp_and_its_excess_share_their_remainders():
    # X = u - P exactly; the linearised values keep it (one remainder per tail, shared), where
    # independent remainders per clip would add a spurious term of variance Var(rho_P) + Var(rho_X)
    dist = FAM["t(5)"]
    u = 2.0 + 0.06 * uq.source(dist) + 0.03 * uq.source(dist) + 0.02 * uq.source(stats.norm())
    sd = 0.07
    C._SPLIT[0] = None
    power, excess = _pid_clamps(u, 0.0, 2.0 + 2.5 * sd)
    d = power + excess - u
    _, a, o, var_d = _form(d)
    # (the lower side's excess, below the skip level, is a constant bound in the excess' min)
    skip = C.CLIP_SKIP_REL * sd
    assert abs(d._c) <= skip and var_d <= skip ** 2
    _, a_p, o_p, _ = _form(power)
    kinds = REGISTRY.kind[o_p:o_p + a_p.size]
    residual = float(np.sqrt(np.sum((a_p[(kinds == 8) | (kinds == 13)]) ** 2)))   # independent and derived parts
    assert residual > 1e-2 * sd             # (the clamp's remainder is far from negligible here)


def test_shared_tail_remainders_match_monte_carlo():
    # the joint covariance of the two tails' remainders rho_t = U_t - E U_t - kappa_t Z_j -
    # beta_t R (U_t = (u - t)_+; Z_j the dominant source, R the rest) against 10^6 draws
    rng = np.random.default_rng(7)
    dist = FAM["laplace"]
    aj, ar = 0.8, 0.45
    m = 1_000_000
    z = dist.rvs(size=m, random_state=rng)
    z = (z - dist.mean()) / dist.std()
    r = ar * rng.standard_normal(m)
    c = 0.3
    lo, hi = c - 1.6, c + 1.9
    u = c + aj * uq.source(FAM["laplace"]) / FAM["laplace"].std() + ar * uq.source(stats.norm())
    u = u - float(FAM["laplace"].mean()) * aj / FAM["laplace"].std()
    cu, a, o, var = _form(u)
    assert cu == pytest.approx(c, abs=1e-12)
    C._SPLIT[0] = None
    plan = C.clip_plan(cu, a, o, lo, hi)
    assert plan[0] == "shared"
    shared = plan[4]
    v = c + aj * z + r
    rho = {}
    for t in (lo, hi):
        ut = np.maximum(v - t, 0.0)
        kappa = np.mean(ut * z)
        beta = np.mean(ut * r) / ar ** 2
        rho[t] = ut - ut.mean() - kappa * z - beta * r
    for s_, t in ((lo, lo), (hi, hi), (lo, hi)):
        ref = float(np.mean(rho[s_] * rho[t]))
        se = float(np.std(rho[s_] * rho[t])) / math.sqrt(m)
        got = shared.remainder_cov(s_, t)
        assert abs(got - ref) <= 4.0 * se + 1e-5 * var, (s_, t, got, ref, se)
    # the independent rests' rows reproduce their covariance, the derived parts' theirs
    for rows, cov in ((shared.rows, shared._cov),
                      (shared.drows, lambda s_, t: shared.remainder_cov(s_, t) - shared._cov(s_, t))):
        rows = [rows[lo], rows[hi]]
        k = max(len(x) for x in rows)
        R = np.array([np.pad(x, (0, k - len(x))) for x in rows])
        assert R @ R.T == pytest.approx(np.array([[cov(lo, lo), cov(lo, hi)], [cov(lo, hi), cov(hi, hi)]]), abs=1e-15)
    # the derived part is E[rho_t | Z_j] = m_t(Z_j) - E U_t - kappa_t Z_j, m_t = E[U_t | Z_j]: on the
    # nodes m_t gives E[U_t f(Z_j)] for functions f of Z_j (tails on either side, a smooth one)
    # as the draws do, and the derived basis carries exactly its projection h_t (orthogonal to 1, Z_j)
    st, base_id = shared.split
    x, w = st[1], st[2]
    for t in (lo, hi):
        M, _, _, flipped = C._split_conditional_excess(st, t)
        mt = M + (st[4] - t) if flipped else M      # (the representation without the linear y - t)
        ut = np.maximum(v - t, 0.0)
        for f in (lambda q: np.maximum(q - 1.0, 0.0), lambda q: np.maximum(-1.0 - q, 0.0), np.tanh):
            mc = ut * f(z)
            ref, se = float(mc.mean()), float(mc.std()) / math.sqrt(m)
            assert abs(float((mt * f(x)) @ w) - ref) <= 4.0 * se + 1e-9, (t, ref, se)
        h = sum(k * (bM - bc - bl * x) for k, (bM, bc, bl) in zip(shared.drows[t], shared.dbasis))
        mw = mt * w
        assert h == pytest.approx(mt - mw.sum() - float(mw @ x) * x, abs=1e-12)
