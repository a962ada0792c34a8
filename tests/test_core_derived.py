"""Derived sources (``sources.DerivedSource``): the part of a clip's remainder that is a function
of the form's dominant source, and the laws of forms that hold them (issue #11)."""
import math

import numpy as np
import pytest
from scipy import stats

from sls_uq_monitor import core as uq
from sls_uq_monitor.bench_families import _w1_ratio
from sls_uq_monitor.core import affine_law as al
from sls_uq_monitor.core import clip as C
from sls_uq_monitor.core import cf_kernels
from sls_uq_monitor.core.sources import (DERIVED_MIN_WEIGHT, REGISTRY, DerivedFamily, DerivedSource, PairFactors,
                                         pair_cf, pair_terms)

T5 = stats.t(5, scale=0.5 / math.sqrt(5.0 / 3.0))     # t(5) of std 0.5
LAPLACE = stats.laplace(scale=0.5 / math.sqrt(2.0))   # Laplace of std 0.5 (every moment finite)
DERIVED = 13


def _clipped_form(independent=False, dist=T5):
    """A clip of a form dominated by a heavy-tailed source (t(5): 15 % of the mass clipped), plus
    a Gaussian term so that the law is that of the linearised form (not the exact clip)."""
    def build():
        z, n, e = uq.source(dist), uq.source(stats.norm(0.0, 0.5)), uq.source(stats.norm())
        return np.clip(2.0 + z + 0.3 * n, 0.0, 2.5) * 1.0 + 0.05 * e
    C._SPLIT[0] = None
    if independent:
        with C.independent_remainders():
            return build()
    return build()


def _derived_terms(f):
    """[(DerivedSource, registry id)] of the form's derived terms."""
    c, ids, coef = al.terms(f)
    return [(REGISTRY.sources[int(i)], int(i)) for i in ids if REGISTRY.kind[i] == DERIVED]


def _sample_form(f, m, rng):
    """Draws of the form's own representation: every independent source from its law, every
    derived source as its function (linear interpolation on its base's nodes) of its base's draw."""
    c, ids, coef = al.terms(f)
    draws = {}
    out = np.full(m, c)
    order = sorted(range(ids.size), key=lambda j: REGISTRY.kind[ids[j]] == DERIVED)   # bases first
    for j in order:
        sid, src = int(ids[j]), REGISTRY.sources[int(ids[j])]
        if isinstance(src, DerivedSource):
            base = draws.get(src.base_id)
            if base is None:
                base = draws[src.base_id] = REGISTRY.sources[src.base_id].sample(rng, m)
            x = np.clip(base, src.x.min(), src.x.max())
            order_x = np.argsort(src.x)
            draws[sid] = np.interp(x, src.x[order_x], src.values()[order_x])
        elif sid not in draws:
            draws[sid] = src.sample(rng, m)
        out = out + coef[j] * draws[sid]
    return out


def test_a_clip_of_a_heavy_tailed_form_gets_a_derived_part_of_its_remainder():
    f = _clipped_form()
    derived = _derived_terms(f)
    assert derived, "no derived source"
    for d, sid in derived:
        g = d.values()
        assert float(g @ d.w) == pytest.approx(0.0, abs=1e-12)            # mean 0
        assert float((g * g) @ d.w) == pytest.approx(1.0, abs=1e-12)      # variance 1
        assert float((g * d.x) @ d.w) == pytest.approx(0.0, abs=1e-12)    # uncorrelated with its base
        assert REGISTRY.var[sid] == 1.0 and REGISTRY.err[sid] == 0.0
        assert REGISTRY.kind[d.base_id] == 11                             # its base: the t(5) source
        # its moments and correction nodes (one compiled pass) against numpy on the nodes
        np.testing.assert_array_equal(g, d.M - d.const - d.lin * d.x)
        assert d.k3 == pytest.approx(float(g ** 3 @ d.w), rel=1e-12, abs=1e-12)
        assert d.k4 == pytest.approx(float(g ** 4 @ d.w) - 3.0, rel=1e-12, abs=1e-12)
        assert REGISTRY.k3[sid] == d.k3 and REGISTRY.k4[sid] == d.k4
        nz = d.M != 0.0
        np.testing.assert_array_equal(d.active, np.flatnonzero(nz & (d.w >= DERIVED_MIN_WEIGHT)))
        assert d.dropped == pytest.approx(float(d.w[nz & (d.w < DERIVED_MIN_WEIGHT)].sum()), rel=1e-12, abs=1e-300)
    with pytest.raises(TypeError, match="function of its base"):
        derived[0][0].sample(np.random.default_rng(0), 3)
    # off: the whole remainder independent Gaussians
    assert not _derived_terms(_clipped_form(independent=True))


def test_the_law_of_a_form_with_derived_terms_is_that_of_its_representation():
    # the pair's cf (the base's table plus the node correction), the cumulants' cross terms and
    # the COS inversion against 4e5 draws of the same representation
    f = _clipped_form()
    r = uq.evaluate(f, fallback=None)
    assert r.details["derived_pairs"] == 1
    mc = _sample_form(f, 400_000, np.random.default_rng(11))
    ratio, se = _w1_ratio(r, mc)
    assert ratio <= 3.0, (ratio, se)


def test_the_cumulants_of_a_form_with_derived_terms_have_their_cross_terms():
    # (a Laplace base: the draws' third and fourth moments have a finite variance)
    f = _clipped_form(dist=LAPLACE)
    assert _derived_terms(f)
    c, k2, k3, k4 = f.cumulants()
    m = 1_000_000
    d = _sample_form(f, m, np.random.default_rng(5)) - c
    d3, d2 = d ** 3, d * d
    assert k3 == pytest.approx(float(d3.mean()), abs=4.0 * float(d3.std()) / math.sqrt(m))
    d4 = d2 * d2 - 6.0 * k2 * d2          # E of it: k4 + 3 k2^2 - 6 k2^2 (mean 0, variance k2 exactly)
    assert k4 == pytest.approx(float(d4.mean()) + 3.0 * k2 * k2, abs=4.0 * float(d4.std()) / math.sqrt(m))
    # and without the cross terms they would be off by far more than that
    _, ids, coef = al.terms(f)
    d3x, d4x = al.derived_cross_cumulants(ids, coef)
    assert abs(d4x) > 8.0 * float(d4.std()) / math.sqrt(m)
    r = uq.evaluate(f, fallback=None)
    assert r.skewness() == pytest.approx(k3 / k2 ** 1.5, rel=1e-12)


def test_the_derived_part_moves_the_law_towards_the_true_clip():
    m = 400_000
    rng = np.random.default_rng(7)
    truth = np.clip(2.0 + T5.rvs(m, random_state=rng) + 0.3 * rng.normal(0.0, 0.5, m), 0.0, 2.5) \
        + 0.05 * rng.standard_normal(m)
    with_derived = _w1_ratio(uq.evaluate(_clipped_form(), fallback=None), truth)[0]
    independent = _w1_ratio(uq.evaluate(_clipped_form(independent=True), fallback=None), truth)[0]
    # measured: 17 and 84 sampling errors (one clip linearised, 15 % of the mass clipped)
    assert with_derived < 0.35 * independent, (with_derived, independent)


def test_pair_cf_against_the_node_sum_and_its_rotated_chunks():
    f = _clipped_form()
    c, ids, coef = al.terms(f)
    groups = al.derived_groups(ids, coef)
    base, _, a, derived, _ = groups[0]
    x, w = derived[0][0].x, derived[0][0].w
    y = a * x + sum(b * d.values() for d, b in derived)
    t = np.linspace(0.0, 4.0, 41)
    direct = np.exp(1j * np.multiply.outer(t, y)) @ w
    # (the base's own cf from its table vs its node law: they agree to ~1e-7 at these t)
    assert np.abs(pair_cf(base, a, derived, t) - direct).max() <= 1e-6
    # a COS chunk's ascending multiples of dt, with a gap: the rotations equal the direct sincos
    dt = 0.37
    k = np.concatenate((np.arange(3, 150), np.arange(160, 300)))
    tk = k * dt
    assert np.abs(pair_cf(base, a, derived, tk, dt) - pair_cf(base, a, derived, tk)).max() <= 1e-12


def test_the_kernels_sincos_against_libm():
    """``cf_kernels._sincos`` (branch-free, so the pair kernel's node loops vectorise) within 4e-16
    of numpy's cos / sin up to its reach (measured 2.2e-16)."""
    R = cf_kernels.SINCOS_REACH
    x = np.concatenate((np.linspace(-10.0, 10.0, 200_001), np.random.default_rng(3).uniform(-R, R, 200_000),
                        [R, -R, np.pi / 4, 3 * np.pi / 4, 0.0]))
    c, s = cf_kernels.sincos_values(x)
    assert np.abs(c - np.cos(x)).max() <= 4e-16 and np.abs(s - np.sin(x)).max() <= 4e-16


def _pair_reference(base, a, derived, t):
    """pair_cf's formula with numpy's exp: exp(i t c') [phi_Z(a' t) + sum_n w_n exp(i t a' x_n)
    (exp(i t M_n) - 1)]."""
    a1, c1, idx, M = pair_terms(a, derived)
    x, w = derived[0][0].x[idx], derived[0][0].w[idx]
    corr = (np.exp(1j * np.multiply.outer(t, a1 * x)) * (np.exp(1j * np.multiply.outer(t, M)) - 1.0)) @ w
    return np.exp(1j * c1 * t) * (base.cf_table()(a1 * t) + corr)


def test_a_laws_pair_factors_equal_the_product_of_their_pair_cfs():
    """A loop's error form holds many pairs (base + derived terms); ``PairFactors`` multiplies them in
    one compiled call per base table: equal to the product of the pairs' formula (numpy's exp) within
    1e-12 at a COS chunk's rotated frequencies (with a gap), at plain frequencies, and at
    frequencies where the phases pass the kernel's own sincos (libm there)."""
    from sls_uq_monitor import analysis
    r = analysis.propagate("paper-gaussian", noise=T5, iterations=40)
    c, ids, coef = al.terms(r.values[0][39])      # (the tracking error: the plant holds the clips' terms)
    groups = al.derived_groups(ids, coef)
    assert len(groups) >= 10
    pairs = [(base, a, derived) for base, _, a, derived, _ in groups]
    dt = 0.37
    k = np.concatenate((np.arange(0, 150), np.arange(160, 300)))
    # the phases' reach (the largest |a' x_n| and |a' x_n + M_n| on a pair's nodes)
    def reach_of(a, derived):
        a1, _, idx, M = pair_terms(a, derived)
        theta = a1 * derived[0][0].x[idx]
        return float(np.abs(np.concatenate((theta, theta + M))).max())
    reach = max(reach_of(a, derived) for _, a, derived in pairs)
    far = np.linspace(0.5, 3.0, 11) * cf_kernels.SINCOS_REACH / reach
    for t, step in ((k * dt, dt), (np.linspace(-3.0, 5.0, 61), 0.0), (far, 0.0)):
        ref = np.ones(t.size, dtype=complex)
        for p in pairs:
            ref *= _pair_reference(*p, t)
            assert np.abs(pair_cf(*p, t, step) - _pair_reference(*p, t)).max() <= 1e-12
        got = PairFactors(pairs).multiply(np.ones(t.size, dtype=complex), t, step)
        assert np.abs(got - ref).max() <= 1e-12, (step, np.abs(got - ref).max())


def test_pair_factors_of_pairs_whose_nodes_run_in_opposite_orders(monkeypatch):
    """The split orders a base's nodes by the sign of its coefficient, so two pairs of one base table
    can hold their nodes in opposite orders: each pair's correction on its own nodes, in the usual
    packing (per linearisation) and in the general one (``DerivedFamily.packed`` off)."""
    C._SPLIT[0] = None
    z1, z2 = uq.source(T5), uq.source(T5)
    n1, n2, e = uq.source(stats.norm(0.0, 0.5)), uq.source(stats.norm(0.0, 0.5)), uq.source(stats.norm())
    f = np.clip(2.0 + z1 + 0.3 * n1, 0.0, 2.5) + np.clip(2.0 - z2 + 0.3 * n2, 0.0, 2.5) + 0.05 * e
    c, ids, coef = al.terms(f)
    groups = al.derived_groups(ids, coef)
    orders = {bool(g[3][0][0].x[0] < g[3][0][0].x[-1]) for g in groups}
    assert len(groups) == 2 and orders == {True, False}
    pairs = [(base, a, derived) for base, _, a, derived, _ in groups]
    dt = 0.37
    t = np.arange(0, 200) * dt
    ref = np.ones(t.size, dtype=complex)
    for p in pairs:
        ref *= _pair_reference(*p, t)
    got = PairFactors(pairs).multiply(np.ones(t.size, dtype=complex), t, dt)
    assert np.abs(got - ref).max() <= 1e-12
    monkeypatch.setattr(DerivedFamily, "packed", lambda self: None)
    got = PairFactors(pairs).multiply(np.ones(t.size, dtype=complex), t, dt)
    assert np.abs(got - ref).max() <= 1e-12


def test_pair_factors_beyond_a_base_table_with_a_direct_cf():
    """A Laplace base's table ends at s = 32 and continues by its direct cf: pairs whose base factor
    reaches beyond it take pair_cf (the base's direct cf there), the others the kernel, in one
    product equal to the pairs' formula."""
    C._SPLIT[0] = None
    z1, z2, e = uq.source(LAPLACE), uq.source(LAPLACE), uq.source(stats.norm())
    n1, n2 = uq.source(stats.norm(0.0, 0.5)), uq.source(stats.norm(0.0, 0.5))
    f = np.clip(2.0 + z1 + 0.3 * n1, 0.0, 2.5) + np.clip(2.0 + 0.05 * z2 + 0.02 * n2, 0.0, 2.06) + 0.05 * e
    c, ids, coef = al.terms(f)
    groups = al.derived_groups(ids, coef)
    pairs = [(base, a, derived) for base, _, a, derived, _ in groups]
    tab = pairs[0][0].cf_table()
    assert len(pairs) == 2 and tab.direct is not None and not tab.tiny_beyond
    t = np.arange(0, 300) * 0.37                   # up to 110: one pair's |a'| t passes s_max, one not
    reach = [abs(pair_terms(a, d)[0]) * t[-1] for _, a, d in pairs]
    assert min(reach) < tab.s_max < max(reach), reach
    ref = np.ones(t.size, dtype=complex)
    for p in pairs:
        ref *= _pair_reference(*p, t)
    got = PairFactors(pairs).multiply(np.ones(t.size, dtype=complex), t, 0.37)
    assert np.abs(got - ref).max() <= 1e-12


def test_derived_terms_beyond_the_joint_cap_count_as_independent_within_the_stated_error(monkeypatch):
    f = _clipped_form()
    joint = uq.evaluate(f, fallback=None)
    monkeypatch.setattr(al, "DERIVED_JOINT_MAX", 0)
    folded = uq.evaluate(f, fallback=None)
    assert folded.details["derived_pairs_independent"] == 1
    extra = folded.details["derived_independent_error"]
    assert extra > 0.0
    assert folded.details["approximation_error"] == pytest.approx(joint.details["approximation_error"] + extra)
    q = (np.arange(20_000) + 0.5) / 20_000
    w1 = float(np.mean(np.abs(np.asarray(joint.quantile(q)) - np.asarray(folded.quantile(q)))))
    assert 0.0 < w1 <= extra


def test_the_cross_cumulants_by_moment_tensors_equal_the_node_sums(monkeypatch):
    from sls_uq_monitor import analysis
    from sls_uq_monitor.core import sources
    sc = analysis.load_scenario("paper-gaussian")
    res = analysis.propagate(sc, method="exact", noise=T5, iterations=120)
    _, ids, coef = al.terms(res.values[1][119])
    groups = al.derived_groups(ids, coef)
    assert len(groups) > 50 and all(len(g[3]) == 2 for g in groups)     # (both thresholds of each tick)
    fast = al.derived_cross_cumulants(ids, coef, groups=groups)
    monkeypatch.setattr(sources, "FAMILY_SIZE", 0)      # every group by its node sums instead
    for g in groups:
        g[3][0][0].family._tensors = None
    slow = al.derived_cross_cumulants(ids, coef, groups=groups)
    assert fast == pytest.approx(slow, rel=1e-12)
