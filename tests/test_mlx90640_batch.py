"""The all-pixel exact evaluator (``sls_uq_monitor.pixel_batch``) against the per-pixel exact path
(the conversion on the core's uncertain values, ``uq.evaluate`` per pixel): the same mean, std and
quantiles to <= 1e-9 relative, for quantisation only, emissivity U[0.93, 0.97] + quantisation,
the auxiliary words quantised too, and a broken pixel (the mean of its neighbours); the CLI's
label. Nothing is timed here (speed: ``python -m sls_uq_monitor.bench_mlx90640``). Pure (no ROS).

The std is held to 3e-9: the batch's product rule and the core's COS grid compute the
linearisations' moments to ~1e-9 in std (with the core's grid in every step: ~6e-11).
"""
import json
import math

import numpy as np
import pytest

from sls_thermal_plant import mlx90640 as mlx
from sls_thermal_plant.mlx90640_pixels import pixel_temperatures
from sls_uq_monitor import cli
from sls_uq_monitor import core as uq
from sls_uq_monitor import pixel_batch as pb
from sls_uq_monitor.mlx90640_cli import Inputs, _pixels_read, conditioned_sources

LEVELS = (np.arange(101) + 0.5) / 101
OPTIONS = uq.options_for("exact")


COND = "conditioned on 1 source, 4 strata"


def per_pixel(params, frames, pixels, emissivity, quant, aux, condition=False):
    src = Inputs(frames, _pixels_read(params, frames, pixels, None), emissivity, None, quant, aux, "uq")
    vals = pixel_temperatures(params, src.frames, pixels, src.emissivity, src.tr)
    opts = uq.options_for("exact", condition_on=tuple(conditioned_sources(src))) if condition else OPTIONS
    out = []
    for v in vals:
        d = uq.evaluate_with(v, opts)
        assert d.method == (f"exact ({COND})" if condition else "exact")
        out.append((d.mean(), d.std(), np.asarray(d.quantile(LEVELS))))
    return out


def series_density_and_cdf(law, x):
    """The COS series' own density and cdf of a one-row RowLaws at points x, by direct summation
    (the reference of the tables: no FFT, no grid)."""
    L = law.b[0] - law.a[0]
    Fk = law.Fk[0, :int(law.Kt[0])]
    k = np.arange(1, Fk.size, dtype=float)[:, None]
    arg = k * math.pi * ((np.asarray(x) - law.a[0]) / L)[None, :]
    f = 0.5 * Fk[0] + (Fk[1:, None] * np.cos(arg)).sum(axis=0)
    F = (x - law.a[0]) / L + (Fk[1:, None] * (L / (k * math.pi)) * np.sin(arg)).sum(axis=0)
    return f, F


def hermite_w1_bound(law, M):
    """The cubic Hermite table's W1 bound on M cells (int |H - F|), derived here: per cell h^5 / 720
    max_cell |f'''|, a cell's max <= its mean + the integral of |f^(4)| over it, Cauchy-Schwarz
    and Parseval: h^4 / 720 sqrt(L) (||f'''||_2 + h ||f^(4)||_2), ||f^(n)||_2^2 = L / 2
    sum_k Fk_k^2 (k pi / L)^(2 n)."""
    L = law.b[0] - law.a[0]
    Fk = law.Fk[0, :int(law.Kt[0])]
    w = np.arange(Fk.size) * math.pi / L
    h = L / M
    n3, n4 = (math.sqrt(L / 2 * float(np.sum(Fk ** 2 * w ** (2 * n)))) for n in (3, 4))
    return h ** 4 / 720.0 * math.sqrt(L) * (n3 + h * n4)


def hermite_w1_actual(law, M, nodes=6):
    """int |H - F| over [a, b] by Gauss-Legendre per cell: H the cubic Hermite interpolant of the
    series' own F and f (direct summation) at the M + 1 grid points, F the series' cdf."""
    L = law.b[0] - law.a[0]
    xg = law.a[0] + L * np.arange(M + 1) / M
    f, F = series_density_and_cdf(law, xg)
    h = L / M
    t, wt = np.polynomial.legendre.leggauss(nodes)
    t, wt = (t + 1) / 2, wt / 2
    total = 0.0
    for c0 in range(0, M, 128):
        c = np.arange(c0, min(M, c0 + 128))
        tt = t[None, :]
        H = (F[c, None] * (2 * tt ** 3 - 3 * tt ** 2 + 1) + h * f[c, None] * (tt ** 3 - 2 * tt ** 2 + tt)
             + F[c + 1, None] * (-2 * tt ** 3 + 3 * tt ** 2) + h * f[c + 1, None] * (tt ** 3 - tt ** 2))
        _, Fx = series_density_and_cdf(law, (xg[c, None] + h * tt).ravel())
        total += float(np.abs(H.ravel() - Fx) @ np.tile(wt, c.size)) * h
    return total


def hermite_cdf_bound(law, M):
    """The cubic Hermite table's cdf error bound on M cells (sup over x), derived here: h^4 / 384
    max |f'''| with |f'''| <= sum_k |Fk_k| (k pi / L)^3."""
    L = law.b[0] - law.a[0]
    Fk = law.Fk[0, :int(law.Kt[0])]
    return (L / M) ** 4 / 384.0 * float(np.abs(Fk) @ (np.arange(Fk.size) * math.pi / L) ** 3)


def table_sizes(up_to):
    """The batch's table sizes 2^j and 3 2^j (pixel_batch.table_cells), from 128 to up_to."""
    out, m = [], 128
    while m <= up_to:
        out += [m, 3 * m // 2]
        m *= 2
    return sorted(out)


def core_cells(kt):
    m = 256
    while m < 4 * kt:
        m *= 2
    return m


def batch(params, frames, pixels, emissivity, quant, aux, condition=False):
    """[(mean, std, quantiles, slack)]: slack per level, the two cdf tables' interpolation bounds
    over the density there (the batch's table, pixel_batch.table_cells, and the core's CosDist
    table of >= 4 cells per term interpolate the same series: their quantiles may differ by that)."""
    laws, fall = pb.evaluate_pixels(params, frames, pixels, emissivity, None, quant, aux, OPTIONS, LEVELS,
                                    condition=condition)
    assert fall == []
    assert all(d.method == (f"exact (pixel batch, {COND})" if condition else "exact (pixel batch)") for d in laws)
    out = []
    for i, d in enumerate(laws):
        q = d.quantile(LEVELS)
        law = d._laws.row(i)
        f, _ = series_density_and_cdf(law, q)
        eb = hermite_cdf_bound(law, int(law.M[0])) + hermite_cdf_bound(law, core_cells(int(law.Kt[0])))
        out.append((d.mean(), d.std(), q, eb / f))
    return out


#: std: the product rule vs the core's COS grid for the linearisations' moments (~1.5e-9 measured)
STD_RTOL = 3e-9


def assert_same(got, ref, rtol=1e-9):
    for (m, s, q, slack), (m0, s0, q0) in zip(got, ref, strict=True):
        assert s0 > 0.05                                  # (a real distribution, not a point)
        assert abs(m / m0 - 1) <= rtol
        assert abs(s / s0 - 1) <= STD_RTOL
        # (to rtol, or the two cdf tables' pointwise bounds over the density: the batch's table
        # takes the fewest cells its W1 bound allows, pixel_batch.table_cells)
        assert np.all(np.abs(q / q0 - 1) <= rtol + slack / np.abs(q0))
        # (also small against the spread: the linearisations' moments, plus the tables' bound)
        assert np.all(np.abs(q - q0) <= 3e-8 * s0 + slack)
        assert np.all(np.diff(q) > 0)


def test_the_per_pixel_std_is_stable_under_ulp_changes_of_the_input(params, frames):
    # Var g is computed centred in the core's linearisation (E g^2 - (E g)^2 cancelled ~8 digits
    # in the conversion's reciprocals: a 1-ulp change of the input word, a 1e-16 change of the
    # true std, moved the per-pixel exact path's std by ~1.5e-9; now ~3e-11)
    from scipy import stats

    f = next(f for f in frames if f[833] == mlx.pixel_subpage(401))

    def std(eps):
        w = [float(x) for x in f]
        w[401] = w[401] * (1 + eps) + uq.source(stats.uniform(-0.5, 1.0))
        return uq.evaluate(mlx.pixel_temperature(params, w, 401, 0.95), "exact", fallback=None).std()

    s0 = std(0.0)
    moves = [abs(std(k * 2.0 ** -52) / s0 - 1) for k in (1, 2, 3, -1)]
    assert max(moves) < 3e-10


# both subpages, corners and edges, the demo's pixel 400
PIXELS = [0, 1, 31, 400, 401, 736, 767]


@pytest.mark.parametrize("emissivity,aux", [((0.93, 0.97), False), ((0.93, 0.97), True)],
                         ids=["quant+emissivity", "quant+aux+emissivity"])
def test_same_numbers_as_the_per_pixel_exact_path(params, frames, emissivity, aux):
    assert_same(batch(params, frames, PIXELS, emissivity, True, aux),
                per_pixel(params, frames, PIXELS, emissivity, True, aux))


@pytest.mark.parametrize("aux", [False, True], ids=["quant+emissivity", "quant+aux+emissivity"])
def test_conditioned_same_numbers_as_the_per_pixel_exact_path(params, frames, aux):
    # the CLI's exact method: conditioned on the emissivity (4 strata). The strata's steps use the
    # core's product rule (linearise.product_rule_steps) in both paths, the mixture's COS series
    # is pixel_batch.mixture_series vs core.condition.mixture_law: measured <= 4e-12 relative
    # (mean, std; the quantiles within the two cdf tables' bounds, ~8e-11), within the bounds above
    assert_same(batch(params, frames, PIXELS, (0.93, 0.97), True, aux, condition=True),
                per_pixel(params, frames, PIXELS, (0.93, 0.97), True, aux, condition=True))


def test_conditioned_broken_pixel(frames):
    ee = mlx.load_eeprom().copy()
    ee[0x40 + 400] = 0
    p = mlx.extract_parameters(ee)
    pix = [400, 367, 401]
    assert_same(batch(p, frames, pix, (0.93, 0.97), True, False, condition=True),
                per_pixel(p, frames, pix, (0.93, 0.97), True, False, condition=True))


def test_same_numbers_quantisation_only(params, frames):
    # the slowest case of both paths (a uniform plus tiny residuals: 32768 COS terms per step)
    pix = [400, 401]
    assert_same(batch(params, frames, pix, (0.95, 0.95), True, False),
                per_pixel(params, frames, pix, (0.95, 0.95), True, False))


def test_broken_pixel_and_its_neighbours(frames):
    ee = mlx.load_eeprom().copy()
    ee[0x40 + 400] = 0                                   # pixel 400 broken
    p = mlx.extract_parameters(ee)
    assert p.brokenPixels == (400,)
    pix = [400, 367, 369, 431, 433, 401]                 # it, its 4 chess neighbours, another subpage
    got = batch(p, frames, pix, (0.93, 0.97), True, False)
    assert_same(got, per_pixel(p, frames, pix, (0.93, 0.97), True, False))
    # the correction averages 4 pixels whose words are quantised independently: a narrower law
    # than any of them (the shared emissivity keeps most of the spread)
    assert got[0][1] < min(g[1] for g in got[1:5])


def test_the_cli_says_which_evaluator_produced_the_numbers(capsys, params, frames):
    rc = cli.main(["mlx90640", "--all", "--adc-quantisation", "--emissivity", "0.93,0.97", "--json",
                   "--quantiles", "5"])
    out = capsys.readouterr()
    assert rc == 0, out.err
    rs = json.loads(out.out)
    assert [r["pixel"] for r in rs] == list(range(768))
    assert {r["method"] for r in rs} == {f"exact (pixel batch, {COND})"} and {r["evaluator"] for r in rs} == {"pixel batch"}
    assert {r["requested"] for r in rs} == {"exact"}
    lv = (np.arange(5) + 0.5) / 5
    laws, _ = pb.evaluate_pixels(params, frames, list(range(768)), (0.93, 0.97), None, True, False, OPTIONS, lv,
                                 condition=True)
    for pixel in (5, 400):
        r, d = rs[pixel], laws[pixel]
        assert r["mean"] == d.mean() and r["std"] == d.std()
        assert r["quantiles"]["values"] == pytest.approx(list(d.quantile(lv)), rel=1e-12)
        assert r["interval99"] == pytest.approx(list(d.interval(0.99)), rel=1e-12)
    # the per-pixel path on request, labelled as before (one frame's pixels only here)
    rc = cli.main(["mlx90640", "--pixel", "400", "--adc-quantisation", "--emissivity", "0.93,0.97", "--json",
                   "--mc-samples", "0", "--quantiles", "5"])
    one = json.loads(capsys.readouterr().out)
    assert rc == 0 and one["method"] == f"exact ({COND})" and one["evaluator"] == "per pixel"
    assert abs(one["std"] / rs[400]["std"] - 1) < 1e-9


def test_not_vectorised_steps_are_refused_with_a_reason(params, frames):
    # a Laplace source has no closed clip form here: NotBatchable, and the CLI falls back to the
    # per-pixel path (its label says so)
    from scipy import stats

    s = pb.Space(2)
    x = pb.Forms(s, np.array([1.0, 2.0]), np.zeros((2, 0)))
    lap = uq.source(stats.laplace(0.0, 1.0))
    with pytest.raises(pb.NotBatchable, match="Gaussian and uniform"):
        np.maximum(x + lap, 0.5)


def test_product_rule_has_converged_and_matches_the_core_grid_rule(params, frames, monkeypatch):
    # the default rule (Gauss-Legendre x Gauss-Hermite where the core's COS series converges by
    # 512 terms) against the same batch with the core's 4097-point COS grid in every step, and
    # against itself with far more nodes (the means to 1e-13; the stds only to the rounding noise
    # of Var g = E g^2 - (E g)^2, ~1e-10 here, whatever the nodes)
    pix = [3, 400, 700]
    args = (params, frames, pix, (0.93, 0.97), None, True, False, OPTIONS, LEVELS)
    gauss = pb.evaluate_pixels(*args)[0]
    grid = pb.evaluate_pixels(*args, rule="core")[0]
    from sls_uq_monitor.core import linearise as lin
    monkeypatch.setattr(lin, "PRODUCT_LEGENDRE", np.polynomial.legendre.leggauss(12))
    monkeypatch.setattr(lin, "PRODUCT_HERMITE", np.polynomial.hermite_e.hermegauss(10))
    monkeypatch.setattr(pb, "FEWER_NODES_REL", 0.0)        # (all 12 x 10 nodes)
    fine = pb.evaluate_pixels(*args)[0]
    for g, c, f in zip(gauss, grid, fine, strict=True):
        assert abs(g.std() / f.std() - 1) < STD_RTOL and abs(g.mean() / f.mean() - 1) < 1e-13
        assert abs(g.std() / c.std() - 1) < STD_RTOL and abs(g.mean() / c.mean() - 1) < 1e-12
        assert np.max(np.abs(g.quantile(LEVELS) / c.quantile(LEVELS) - 1)) < 1e-9


def _moments(x, w, c):
    g = 1.0 / x                                           # the conversion's reciprocal step
    m = g @ w
    d = g - m
    return m, float((d * d) @ w), float((d * (x - c)) @ w)


@pytest.mark.parametrize("b", [20.0, 0.1], ids=["smooth", "near-uniform"])
def test_product_rule_against_a_high_order_rule_and_the_core_grid(b):
    # v = c + a sqrt3 U + b Z (the shape of a pixel's reciprocal step: its word's quantisation and
    # small residuals). Reference: the same product rule with 40 x 30 nodes (exponentially
    # convergent for an analytic g). The default 6 x 4 nodes agree to ~1e-11 (centred moments);
    # the core's COS grid agrees to ~1e-9 for a smooth law (the batch uses the product rule
    # there: its series converges by 512 terms) but only to ~2e-6 for a near-uniform one (the
    # batch keeps the core's grid there, so the numbers stay the per-pixel path's)
    from scipy import stats

    from sls_uq_monitor.core.affine_law import quadrature_nodes

    c, a = 2.7e7, 800.0
    ref = _moments(*pb._product_rule_nodes(c, a, b, 40, 30), c)
    got = _moments(*pb._product_rule_nodes(c, a, b, *pb.GAUSS_NODES), c)
    v = c + a * (uq.source(stats.uniform(-0.5, 1.0)) / math.sqrt(1 / 12)) + b * uq.source(stats.norm(0, 1))
    x, w = quadrature_nodes(v)
    core = _moments(x, w, c)
    for i in range(3):
        assert abs(got[i] / ref[i] - 1) < 1e-10
    err = max(abs(core[i] / ref[i] - 1) for i in (1, 2))
    assert (err < 1e-8) if b == 20.0 else (1e-7 < err < 1e-5)
    assert (x.size == 4097) == (b == 20.0)


def test_quantisation_alone_goes_per_pixel_in_the_cli(params, frames):
    # its steps' COS series need 32768 terms (no faster batched): the CLI's batch declines, with
    # the reason in its 'evaluator' label, and the per-pixel path computes the pixels
    from sls_uq_monitor.mlx90640_cli import _batch, _measured_pixels

    laws, evaluator = _batch(params, frames, _measured_pixels(frames, None), (0.95, 0.95), None, (True, False),
                             OPTIONS, [0.5], None, True)
    assert laws is None and evaluator.startswith("per pixel (pixel batch not applicable") and "4096" in evaluator


def test_the_batch_cdf_tables_and_inversion_are_the_core_s(params, frames, monkeypatch):
    # the batch's quantiles of each final law (one real FFT for the density and cdf tables, the
    # inversion vectorised) against the core's CosDist on the same COS coefficients, on the core's
    # cells (no share of the tolerance for the table: pixel_batch.table_cells takes the core's M):
    # rounding only
    from sls_uq_monitor.core.cos import CosDist

    monkeypatch.setattr(pb, "TABLE_W1_SHARE", 0.0)
    laws, _ = pb.evaluate_pixels(params, frames, list(range(0, 768, 7)), (0.93, 0.97), None, True, False,
                                 OPTIONS, LEVELS)
    col = laws[0]._laws
    checked = 0
    for _, groups in col.parts:
        for _, law in groups:
            Q = law.quantile(LEVELS)
            for j in range(0, law.mean.size, 5):
                kt = int(law.Kt[j])
                ref = CosDist(law.a[j], law.b[j], law.Fk[j, :kt], (law.mean[j], law.std[j] ** 2, 0.0, 0.0))
                assert np.max(np.abs(Q[j] / ref.quantile(LEVELS) - 1)) < 1e-14    # (measured 7e-16)
                checked += 1
    assert checked >= 20


@pytest.mark.parametrize("condition", [True, False], ids=["conditioned", "unconditioned"])
def test_the_table_cells_keep_their_stated_bound(params, frames, condition):
    # pixel_batch.table_cells: the fewest cells whose cubic Hermite interpolation keeps the table's
    # W1 within TABLE_W1_SHARE of the COS target; each quantile x_q then satisfies
    # |F(x_q) - q| <= the cdf bound, F the series' own cdf by direct summation
    pix = [0, 1, 31, 400, 401, 736, 767]
    laws, _ = pb.evaluate_pixels(params, frames, pix, (0.93, 0.97), None, True, False, OPTIONS, LEVELS,
                                 condition=condition)
    fewer = 0
    limit = pb.TABLE_W1_SHARE * OPTIONS.tolerance
    for i, d in enumerate(laws):
        law = d._laws.row(i)
        M, kt = int(law.M[0]), int(law.Kt[0])
        wb = hermite_w1_bound(law, M)
        assert law.table_bound[0] == pytest.approx(wb, rel=1e-12)
        assert wb <= limit * law.std[0]
        # (a table size, 2^j or 3 2^j; the fewest: the next smaller size would break the bound, or
        # alias the series, or go below 256)
        assert M in table_sizes(M)
        smaller = max(m for m in table_sizes(M) if m < M)
        assert kt <= M <= core_cells(kt) and (smaller < max(256, kt) or hermite_w1_bound(law, smaller)
                                              > limit * law.std[0])
        fewer += M < core_cells(kt)
        # the quantiles within the table's sup bound of the series' own cdf (direct summation)
        q = np.array([0.005, 0.05, 0.3, 0.5, 0.7, 0.95, 0.995])
        _, F = series_density_and_cdf(law, d.quantile(q))
        assert np.all(np.abs(F - q) <= hermite_cdf_bound(law, M) + 1e-13)
        if i in (0, 3):
            # the W1 bound holds for the interpolant itself, and is not vacuous (the former
            # bound, the sup bound times L, was ~20x larger still)
            actual = hermite_w1_actual(law, M)
            assert actual <= wb < 1e3 * actual
    if condition:      # (the conditioned pixels' series need 1 cell per term, not the core's 4)
        assert fewer == len(pix)


def test_trig_multiples_match_direct_cos_and_sin():
    theta = np.array([0.0, 1e-3, 0.7, 2.9, 6.1])
    for k0, k1 in ((0, 256), (256, 512), (5, 37)):
        e = (lambda c, s: c + 1j * s)(*pb._multiples(theta, k0, k1, "both"))
        arg = theta[:, None] * np.arange(k0, k1)[None, :]
        # the argument's own rounding (~1e-16 of up to ~3000 rad) bounds any evaluation's agreement
        assert np.max(np.abs(e.real - np.cos(arg))) < 1e-12
        assert np.max(np.abs(e.imag - np.sin(arg))) < 1e-12


def test_strata_as_row_blocks_equal_one_conversion_per_stratum(params, frames):
    # batch_temperatures(combos=...): block k of the one stacked conversion (its product-rule
    # groups merged across blocks) against the conversion with stratum k's emissivity alone
    from sls_uq_monitor.core import condition as cond
    from sls_uq_monitor.core.sources import make_source

    src = Inputs(frames, {}, (0.93, 0.97), None, False, False, "uq")
    strata = cond.stratum_sources(conditioned_sources(src)[0], 4)
    combos = [(e, src.tr) for e in strata]
    f = src.frames[0]
    ctrl, sub = mlx.validate_frame(f)
    px = [p for p in range(0, 768, 5) if int(mlx.pixel_subpage(p, mlx._mode(ctrl, None))) == sub]
    q = make_source(pb._quantisation_dist())
    T = pb.batch_temperatures(params, f, q, px, None, None, rule="product", combos=combos)
    n = len(px)
    var_t = T.space.arrays(T.A.shape[1])[0]
    for k, (em, tr) in enumerate(combos):
        S = pb.batch_temperatures(params, f, q, px, em, tr, rule="product")
        blk = slice(k * n, (k + 1) * n)
        var_s = S.space.arrays(S.A.shape[1])[0]
        # (the columns' order differs: the sums' rounding; measured c 5e-15, std 8e-13; another
        # stratum's emissivity would move c by ~6e-3)
        assert np.max(np.abs(T.c[blk] / S.c - 1)) < 1e-13
        std_t, std_s = np.sqrt((T.A[blk] ** 2) @ var_t), np.sqrt((S.A ** 2) @ var_s)
        assert np.max(np.abs(std_t / std_s - 1)) < 1e-11
        # the same terms (the laws' inputs), up to column order: sorted |coefficients| per row (a
        # tiny residual's sqrt(Var g - beta^2 Var v) amplifies that rounding: measured 9e-9 of the std)
        a_t = np.sort(np.abs(T.A[blk][:, (T.A[blk] != 0).any(axis=0)]), axis=1)
        a_s = np.sort(np.abs(S.A[:, (S.A != 0).any(axis=0)]), axis=1)
        assert a_t.shape == a_s.shape
        assert np.max(np.abs(a_t - a_s) / std_s[:, None]) < 1e-7


def _mixture_cf_direct(w, theta, W, s2, pw, k0, k1):
    k = np.arange(k0, k1, dtype=float)
    t = k[None, :] * pw[:, None]
    out = 0.0
    for j in range(w.size):
        rho = np.exp(-0.5 * s2[j][:, None] * t * t)
        for i in range(W.shape[2]):
            y = W[j, :, i][:, None] * t
            rho = rho * np.where(y != 0.0, np.sin(y) / np.where(y != 0.0, y, 1.0), 1.0)
        out = out + w[j] * rho * np.exp(1j * theta[j][:, None] * k[None, :])
    return out


@pytest.mark.parametrize("k0,k1", [(0, 1024), (1024, 2048), (5, 77)])
def test_mixture_cf_kernel_against_direct_evaluation(k0, k1):
    # the kernel's recurrences (rotations, the Gaussian factor's ratio, restarted every block)
    # against np.exp / np.sin / np.cos at every frequency: strata of unequal widths, a Gaussian
    # part that decays to ~1e-6 by k = 2048, zero half-widths (no term), a chunk not starting at 0
    from sls_uq_monitor import pixel_kernels as pk

    rng = np.random.default_rng(3)
    J, R, nu = 4, 9, 3
    w = rng.dirichlet(np.ones(J))
    W = rng.uniform(0.02, 0.6, (J, R, nu))
    W[0, :3, 0] = 0.0
    W[:, :, 2] = 0.0
    s2 = rng.uniform(1e-7, 2e-6, (J, R))
    pw = np.pi / rng.uniform(1.0, 1.5, R)
    theta = rng.uniform(-0.5, 0.5, (J, R)) * pw
    re_phi, mag = np.empty((R, k1 - k0)), np.empty((R, k1 - k0))
    ref = _mixture_cf_direct(w, theta, W, s2, pw, k0, k1)
    skip = np.quantile(np.abs(ref), 0.3, axis=1)        # (some values at or below each row's skip)
    low = pk.mixture_cf(w, theta, W, s2, pw, k0, k1, skip, re_phi, mag)
    assert np.max(np.abs(re_phi - ref.real)) < 1e-14      # (measured ~5e-16; |phi| <= 1)
    assert np.max(np.abs(mag - np.abs(ref))) < 1e-14
    # the count of the skip rule's candidates (k > 0, |phi| <= skip), against the direct values
    # (away from the threshold: the kernel's and numpy's moduli differ by rounding)
    k = np.arange(k0, k1)[None, :]
    cand = (mag <= skip[:, None]) & (k > 0)
    assert low == int(cand.sum()) > 0
    near = np.abs(np.abs(ref) - skip[:, None]) < 1e-13
    assert np.array_equal(cand[~near], ((np.abs(ref) <= skip[:, None]) & (k > 0))[~near])
    assert pk.mixture_cf(w, theta, W, s2, pw, k0, k1, np.zeros(R), re_phi, mag) == 0
    if k0 == 0:
        assert re_phi[:, 0] == pytest.approx(np.ones(R), abs=1e-15)


def test_series_trim_kernel_reads_a_marked_skip_as_zero_and_trims_as_the_core():
    # pixel_kernels.series_trim on (Re phi, |phi| with skipped values marked -B) against the core's
    # trim (condition.mixture_law: the last |phi_k| > 1e-16 |phi_0|, >= 16 terms, of phi with the
    # skipped values 0), out of place and in place
    from sls_uq_monitor import pixel_kernels as pk

    rng = np.random.default_rng(5)
    R, K = 6, 256
    phi = (rng.normal(size=(R, K)) + 1j * rng.normal(size=(R, K))) * np.exp(-0.1 * np.arange(K))[None, :]
    phi[:, 0] = 1.0
    phi[1, 100:] = 0.0                   # (a row whose cf vanishes from k = 100)
    phi[2, 20:] *= 1e-20                 # (below the threshold from k = 20: 20 terms kept)
    phi[3, 5:] *= 1e-20                  # (below from k = 5: the 16-term floor)
    skipped = np.zeros((R, K), dtype=bool)
    skipped[4, 150:] = True              # (the tail skipped: its bound marked, phi read as 0)
    skipped[5, 60:70] = True             # (a skipped run inside the kept terms)
    mag = np.where(skipped, -1e-13, np.abs(phi))
    re = np.where(skipped, 0.0, phi.real)
    ref_phi = np.where(skipped, 0.0, phi)
    scale = rng.uniform(1.0, 2.0, R)
    for i in range(R):
        big = np.flatnonzero(np.abs(ref_phi[i]) > 1e-16 * abs(ref_phi[i, 0]))
        kt = max(16, int(big[-1]) + 1)
        ref = np.where(np.arange(K) < kt, scale[i] * ref_phi[i].real, 0.0)
        ref[0] = scale[i]
        for in_place in (False, True):
            out = re.copy() if in_place else np.empty((R, K))
            got = pk.series_trim(out if in_place else re, mag, scale, K, out)
            assert got[i] == kt
            assert np.array_equal(out[i], ref)
    assert list(pk.series_trim(re, mag, scale, K, np.empty((R, K)))) == [K, 100, 20, 16, 150, K]


@pytest.mark.parametrize("fn", ["reciprocal", "fourth-root", "power"])
def test_rule_linearise_kernel_against_exact_sums_and_its_guard(fn):
    # the fused kernel (nodes, g, moments per row) against exactly rounded sums (math.fsum) over
    # the nodes enumerated by the reference rule (pixel_batch._product_rule_nodes, numpy outer sums)
    from sls_uq_monitor import pixel_kernels as pk

    code, p, g_of = {"reciprocal": (pk.RECIPROCAL, 0.0, lambda v: 1.0 / v),
                     "fourth-root": (pk.FOURTH_ROOT, 0.25, lambda v: np.sqrt(np.sqrt(v))),
                     "power": (pk.POWER, -1.5, lambda v: v ** -1.5)}[fn]
    rng = np.random.default_rng(4)
    c = 2.7e7 + rng.uniform(-1e6, 1e6, 5)
    a, b = rng.uniform(100.0, 900.0, 5), rng.uniform(0.1, 30.0, 5)
    rule = pb._product_rule(c, np.column_stack([a, b]), np.array([1, 0]))      # (a: the uniform std)
    eg, egv, vg = (np.empty(5) for _ in range(3))
    assert pk.rule_linearise(rule.c, rule.R, rule.s, rule.x1, rule.xg, rule.w, code, p, True, eg, egv, vg)
    for r in range(5):
        x, w = pb._product_rule_nodes(c[r], a[r], b[r], *pb.GAUSS_NODES)
        g = g_of(x)
        assert np.all(np.abs(g / x ** (-1.0 if fn == "reciprocal" else p) - 1) <= 2.3e-16)    # (<= 1 ulp)
        m = math.fsum(g * w)
        terms = g * (x - c[r]) * w
        assert abs(eg[r] / m - 1) < 1e-14
        # (E g (v - c) cancels: its terms' scale bounds any summation order's rounding)
        assert abs(egv[r] - math.fsum(terms)) < 1e-14 * np.abs(terms).sum()
        assert abs(vg[r] / math.fsum((g - m) ** 2 * w) - 1) < 1e-12
    # a domain edge at a node of negligible weight counts as 0 (the core's rule); of real weight:
    # refused. Row 2: nodes c + 3 x1_i (+ 0 z_l), its first uniform node at 0 (-0.5 for sqrt)
    R, sg, c2 = rule.R.copy(), rule.s.copy(), rule.c.copy()
    R[2], sg[2] = 3.0, 0.0
    c2[2] = -(3.0 * rule.x1[0]) - (0.5 if fn == "fourth-root" else 0.0)
    w2 = rule.w.copy()
    w2[:rule.xg.size] = 1e-16                             # (the first uniform node's weights)
    assert pk.rule_linearise(c2, R, sg, rule.x1, rule.xg, w2, code, p, True, eg, egv, vg)
    assert all(math.isfinite(v[2]) for v in (eg, egv, vg))
    assert not pk.rule_linearise(c2, R, sg, rule.x1, rule.xg, rule.w, code, p, True, eg, egv, vg)


def test_the_batch_quantiles_in_any_order_of_levels_are_the_core_s(params, frames, monkeypatch):
    # the table kernel walks each row's table once with the levels sorted: unsorted and repeated
    # levels give each level's own value, as CosDist.quantile on the same coefficients (and cells)
    from sls_uq_monitor.core.cos import CosDist

    monkeypatch.setattr(pb, "TABLE_W1_SHARE", 0.0)
    laws, _ = pb.evaluate_pixels(params, frames, [0, 400, 767], (0.93, 0.97), None, True, False, OPTIONS, LEVELS,
                                 condition=True)
    law = laws[0]._laws.parts[0][1][0][1]
    q = np.array([0.9, 0.1, 0.5, 0.1, 1e-6, 0.999999, 0.5])
    Q = law.quantile(q)
    assert np.array_equal(Q[:, 1], Q[:, 3]) and np.array_equal(Q[:, 2], Q[:, 6])
    for j in range(law.mean.size):
        ref = CosDist(law.a[j], law.b[j], law.Fk[j, :int(law.Kt[j])], (law.mean[j], law.std[j] ** 2, 0.0, 0.0))
        # (measured <= 1e-16 in the body, 2e-14 at the levels 1e-6 / 1 - 1e-6: the tables' rounding
        # over a small density; the two tables come from different FFTs)
        assert np.max(np.abs(Q[j] / ref.quantile(q) - 1)) < 1e-13


def test_product_moments_kernel_against_enumeration():
    # x y for x = cx + A Z, y = cy + B Z over 3 independent standardised discrete sources (skewed,
    # so the third and fourth cumulants enter): mean, Cov(x y, Z_j) and Var(x y) by enumerating
    # all 27 outcomes; a row with a constant factor takes the exact scaling
    import itertools

    from sls_uq_monitor import pixel_kernels as pk

    vals = np.array([-1.0, 0.5, 3.0])
    pr = np.array([0.3, 0.6, 0.1])
    z = (vals - pr @ vals) / math.sqrt(pr @ (vals - pr @ vals) ** 2)
    g3, k4 = np.full(3, pr @ z ** 3), np.full(3, pr @ z ** 4 - 3.0)
    var = np.ones(3)
    A = np.array([[0.3, -0.2, 0.0], [0.0, 0.0, 0.0], [1.1, 0.4, -0.7]])
    B = np.array([[0.5, 0.1, 0.9], [0.2, -0.3, 0.1], [0.0, 0.0, 0.0]])
    cx, cy = np.array([2.0, 1.5, -0.4]), np.array([-1.0, 3.0, 0.8])
    out = [np.empty((3, 3)), np.empty(3), np.empty(3), np.empty(3)]
    const = np.empty(3, dtype=bool)
    pk.product_moments(A, B, var, g3, k4, cx, cy, *out, const)
    beta, mean, var_xy, res_var = out
    assert list(const) == [False, True, True]
    outcomes = list(itertools.product(range(3), repeat=3))
    p = np.array([pr[list(o)].prod() for o in outcomes])
    Z = np.array([z[list(o)] for o in outcomes])
    for i in range(3):
        xy = (cx[i] + Z @ A[i]) * (cy[i] + Z @ B[i])
        E = p @ xy
        V = p @ (xy - E) ** 2
        C = (p * (xy - E)) @ Z
        assert mean[i] == pytest.approx(E, rel=1e-13)
        assert beta[i] == pytest.approx(C, rel=1e-12, abs=1e-13)
        if not const[i]:
            assert var_xy[i] == pytest.approx(V, rel=1e-12)
            assert res_var[i] == pytest.approx(V - C @ C, rel=1e-9, abs=1e-13)


def test_a_pixel_law_refuses_levels_outside_0_1_as_the_core_does(params, frames):
    laws, _ = pb.evaluate_pixels(params, frames, [400], (0.93, 0.97), None, True, False, OPTIONS, LEVELS,
                                 condition=True)
    for bad in (1.5, -0.1, float("nan"), [0.5, 2.0]):
        with pytest.raises(ValueError, match="q must lie in"):
            laws[0].quantile(bad)
    assert laws[0].quantile(0.0) < laws[0].quantile(0.5) < laws[0].quantile(1.0)


@pytest.mark.parametrize("kinds", [[1, 8, 8], [8, 1, 0, 1], [1, 1, 1, 8], [1, 1]], ids=["1u", "2u", "3u", "no-gauss"])
def test_product_rule_nodes_kernel_against_enumeration(kinds):
    # the compiled product rule's nodes (pixel_kernels._rule_nodes via pixel_batch._product_rule)
    # against every node enumerated: ((c + R_1 x_i1) + R_2 x_i2 ...) + s z_l in that order (the
    # former numpy outer sums: the same additions), weights the products of the 1-D rules' weights
    import itertools

    from sls_uq_monitor.core import linearise as lin

    rng = np.random.default_rng(5)
    k = np.array(kinds)
    c = rng.uniform(1e6, 3e7, 7)
    coef = rng.normal(size=(7, k.size)) * rng.uniform(1.0, 900.0, k.size)
    rule = pb._product_rule(c, coef, k)
    nodes, w = rule.nodes(), rule.w
    u = k == 1
    xl, wl = lin.PRODUCT_LEGENDRE[0], lin.PRODUCT_LEGENDRE[1] / 2.0
    xg, wg = (lin.PRODUCT_HERMITE[0], lin.PRODUCT_HERMITE[1] / lin.PRODUCT_HERMITE[1].sum()) if (~u).any() else (np.zeros(1), np.ones(1))
    grids = [range(xl.size)] * int(u.sum()) + [range(xg.size)]
    assert nodes.shape == (7, xl.size ** int(u.sum()) * (xg.size if (~u).any() else 1)) and w.shape == nodes.shape[1:]
    for r in range(7):
        R = np.abs(coef[r, u]) * math.sqrt(3.0)
        s = math.sqrt(float(np.sum(coef[r, ~u] ** 2)))
        ref, ref_w = [], []
        for idx in itertools.product(*grids):
            v = c[r]
            for i, j in enumerate(idx[:-1]):
                v = v + R[i] * xl[j]
            if (~u).any():
                v = v + s * xg[idx[-1]]
            ref.append(v)
            ref_w.append(np.prod([wl[j] for j in idx[:-1]]) * wg[idx[-1]])
        assert np.allclose(nodes[r], ref, rtol=1e-15, atol=0.0)      # (s: a sum of squares' rounding)
        assert np.array_equal(nodes[r], ref) or (~u).any()
        assert np.allclose(w, ref_w, rtol=1e-14, atol=0.0) and abs(w.sum() - 1.0) < 1e-14


def test_the_inputs_draw_independent_sources_from_one_frozen_law_per_range(frames):
    # mlx90640_cli.Inputs (also the batch's inputs): a new frozen scipy law per draw cost ~1.5 ms;
    # one per range is shared, and each draw is still its own source (independent)
    from sls_uq_monitor.mlx90640_cli import AUX_WORDS, uniform_law

    src = Inputs(frames, {}, (0.93, 0.97), None, False, True, "uq")
    a, b = (src.frames[0][i] for i in sorted(AUX_WORDS)[:2])
    d = uq.evaluate(a - b, "exact")
    assert d.std() == pytest.approx(math.sqrt(2.0 / 12.0), rel=1e-12)   # independent: U - U
    assert uniform_law(-0.5, 0.5) is uniform_law(-0.5, 0.5)
    e = uq.evaluate(src.emissivity, "exact")
    assert (e.quantile(0.0), e.quantile(1.0)) == pytest.approx((0.93, 0.97), rel=1e-12)
    assert src.emissivity._args[0].dist is uniform_law(0.93, 0.97)
    point = Inputs(frames, {}, (0.95, 0.95), None, False, False, "uq")
    assert point.emissivity == 0.95 and point.tr is None


def test_the_benchmark_profile_names_the_batch_stages_and_kernels():
    # bench_mlx90640 --profile: where the CLI's all-pixel batch spends its time (no time asserted)
    from sls_uq_monitor import bench_mlx90640 as bench

    text = bench.profile("quant-emissivity", 1, 60)
    assert "768 pixels, conditioned; 1 batches" in text
    for name in ("evaluate_pixels", "stacked_temperatures", "mixture_series", "mixture_cf", "rule_linearise",
                 "table_quantiles"):
        assert name in text


def test_shared_column_layout_kernel_against_the_numpy_expression():
    # pixel_kernels.shared_column_layout (pixel_batch._groups' stacked case) against the whole-array
    # expression it replaced, on random rows: some with a block structure (as many columns per
    # row, of the same kinds), some without; phantom (not real) columns; rows of one column
    from sls_uq_monitor import pixel_kernels as pk

    def ref(A, real, kind):
        used = (A != 0.0) & real[None, :]
        cnt = used.sum(axis=1)
        if cnt[0] > 1 and np.all(cnt == cnt[0]):
            cols = np.nonzero(used)[1].reshape(cnt.size, int(cnt[0]))
            if np.all(kind[cols] == kind[cols][:1]):
                return int(cnt[0]), bool(np.all(cols == cols[:1])), cols
        return 0, False, None

    rng = np.random.default_rng(0)
    found = {True: 0, False: 0}
    for _ in range(2000):
        rows, n = int(rng.integers(1, 6)), int(rng.integers(1, 8))
        A = rng.normal(size=(rows, n)) * (rng.random((rows, n)) < rng.choice([0.5, 0.9, 1.0]))
        if rng.random() < 0.5:
            A = np.zeros((rows, n))
            k = int(rng.integers(0, n + 1))
            for i in range(rows):
                A[i, rng.choice(n, size=k, replace=False)] = rng.normal()
        real = rng.random(n) < 0.8
        kind = rng.choice([1, 8], size=n)
        cols = np.empty((rows, n), dtype=np.int64)
        m, same = pk.shared_column_layout(A, real, kind, cols)
        rm, rs, rc = ref(A, real, kind)
        assert (m, same) == (rm, rs)
        if m:
            assert np.array_equal(cols[:, :m], rc)
            found[same] += 1
    assert found[True] > 100 and found[False] > 20      # (measured 624 and 36)


@pytest.mark.parametrize("fn", ["reciprocal", "fourth-root"])
def test_fewer_product_rule_nodes_keep_their_bound(fn, monkeypatch):
    # pixel_batch._fewest_nodes: the fewest Gauss nodes whose moments provably stay within
    # FEWER_NODES_REL of the core's rule's (6 x 4 nodes; the mean and Cov(g, v) / sd(v) within
    # eps std(g), Var g within 2 eps Var g). Checked against the core's rule itself on rows of
    # narrow to wide forms (two uniform terms and a Gaussian rest, as the conversion's steps), at
    # the default eps and at looser ones (fewer nodes, larger differences), plus rounding
    from sls_uq_monitor import pixel_kernels as pk

    code = {"reciprocal": pk.RECIPROCAL, "fourth-root": pk.FOURTH_ROOT}[fn]
    rng = np.random.default_rng(7)
    n = 40
    c = rng.uniform(1.0, 3.0, n) * 1e7
    k = np.array([1, 1, 0])
    sizes = {}
    for rel in (1e-4, 3e-3, 3e-2):
        coef = np.column_stack([rng.uniform(0.2, 1.0, n), rng.uniform(0.2, 1.0, n),
                                rng.uniform(0.0, 0.2, n)]) * (rel * c)[:, None]
        rule = pb._product_rule(c, coef, k)

        def moments(x1, xg, w, rule=rule):
            m = [np.empty(n) for _ in range(3)]
            assert pk.rule_linearise(rule.c, rule.R, rule.s, x1, xg, w, code, 0.25, True, *m)
            return m

        ref = moments(rule.x1, rule.xg, rule.w)
        sd_v, sd_g = np.sqrt((coef ** 2).sum(axis=1)), np.sqrt(ref[2])
        rnd = 1e-15 * np.abs(ref[0])                     # (a few ulp of g)
        for eps in (pb.FEWER_NODES_REL, 1e-6, 1e-3):
            monkeypatch.setattr(pb, "FEWER_NODES_REL", eps)
            x1, xg, w = pb._fewest_nodes(rule, code)
            sizes[(rel, eps)] = (x1.size, xg.size)
            got = moments(x1, xg, w)
            assert np.all(np.abs(got[0] - ref[0]) <= eps * sd_g + rnd)
            assert np.all(np.abs(got[1] - ref[1]) / sd_v <= eps * sd_g + 3 * rnd)
            assert np.all(np.abs(got[2] - ref[2]) <= 2 * eps * ref[2] + rnd * sd_g)
    # fewer nodes where the bound allows (narrow forms, looser eps), never more than the core's
    assert sizes[(1e-4, pb.FEWER_NODES_REL)][0] < 6 and sizes[(1e-4, 1e-3)][0] <= 3
    assert all(u <= 6 and g <= 4 for u, g in sizes.values())
    assert sizes[(3e-2, pb.FEWER_NODES_REL)][0] >= sizes[(3e-3, pb.FEWER_NODES_REL)][0]
    # outside the bound's conditions: the core's rule (c <= 0; other functions)
    rule = pb._product_rule(-c, coef, k)
    assert pb._fewest_nodes(rule, code)[2] is rule.w
    assert pb._fewest_nodes(pb._product_rule(c, coef, k), pk.POWER)[2].size == 144


def test_conditioned_batch_meets_monte_carlo_in_w1(params, frames):
    # the CLI's case by the batch itself (the fewer-node product rule, the tables on the cells their
    # W1 bound needs): W1 to 10^6-sample Monte Carlo of the same conversion within 3x MC's own
    # noise floor W1(MC, MC), as the per-pixel path (tests/test_mlx90640.py); W1 as the mean of
    # |Q - Q_MC| over 20000 levels (the tails beyond them: ~1e-5 of the mass)
    from scipy import stats

    pix = [400, 401]
    laws, fall = pb.evaluate_pixels(params, frames, pix, (0.93, 0.97), None, True, False, OPTIONS, LEVELS,
                                    condition=True)
    assert fall == []
    m = 10 ** 6
    p = (np.arange(20000) + 0.5) / 20000
    for d, pixel in zip(laws, pix, strict=True):
        f = next(f for f in frames if f[833] == mlx.pixel_subpage(pixel))
        mcs = []
        for s in (21, 22):
            rng = np.random.default_rng(s + pixel)
            w = [float(x) for x in f]
            w[pixel] = f[pixel] + rng.uniform(-0.5, 0.5, m)
            mcs.append(np.asarray(mlx.pixel_temperature(params, w, pixel, emissivity=rng.uniform(0.93, 0.97, m))))
        floor = stats.wasserstein_distance(*mcs)
        w1 = float(np.mean(np.abs(d.quantile(p) - np.quantile(mcs[0], p))))
        assert w1 <= 3 * floor, (pixel, w1, floor)
        se = mcs[0].std() / math.sqrt(m)
        assert abs(d.mean() - mcs[0].mean()) < 4 * se and abs(d.std() / mcs[0].std() - 1) < 0.003


@pytest.mark.parametrize("aux", [False, True], ids=["quant+emissivity", "quant+aux+emissivity"])
def test_blocks_sources_in_shared_slot_columns_change_only_rounding(params, frames, monkeypatch, aux):
    # _AuxRows' slot columns (each block's own sources -- its stratum's emissivity, the residual of
    # its 1 / emissivity, a frame's quantised auxiliary words -- in columns the blocks share)
    # against a column per source: the conversion's matrices have one block's columns, and every
    # pixel's numbers move by the sums' rounding only (measured <= 5e-14 relative)
    pixels = list(range(0, 768, 7))
    got, width = {}, {}
    orig = pb.stacked_temperatures

    def spy(*a, **k):
        T = orig(*a, **k)
        width[pb.SHARED_SLOTS] = T.A.shape[1]
        return T

    monkeypatch.setattr(pb, "stacked_temperatures", spy)
    for slots in (True, False):
        monkeypatch.setattr(pb, "SHARED_SLOTS", slots)
        laws, fall = pb.evaluate_pixels(params, frames, pixels, (0.93, 0.97), None, True, aux, OPTIONS, LEVELS,
                                        condition=True)
        assert not fall
        got[slots] = np.array([[d.mean(), d.std(), *d.quantile(LEVELS)] for d in laws])
    assert width[True] < width[False]
    if not aux:
        assert (width[True], width[False]) == (11, 21)      # (2 frames x 4 strata x 2 own sources: 16 -> 2)
    assert np.max(np.abs(got[True] / got[False] - 1)) < 1e-12


def test_slot_columns_are_refused_where_a_block_source_is_common_or_of_another_kind():
    # _AuxRows._slots: None (a column per source) when a block's source is also in a quantity
    # common to every block, or when the s-th sources of two blocks differ in kind
    from scipy import stats

    x, y = uq.source(stats.uniform(0.0, 1.0)), uq.source(stats.uniform(0.0, 1.0))
    g = uq.source(stats.norm(0.0, 1.0))

    class Aux:
        def __init__(self, **kw):
            for n in ("kgain", "dta", "dv", "inv_em", "pix_os_cp", "cp_alpha", "ta_r", "ta", "vdd"):
                setattr(self, n, kw.get(n, 1.0))

    names = ("kgain", "dta", "dv", "inv_em", "pix_os_cp", "cp_alpha", "ta_r", "ta", "vdd")
    kinds = dict.fromkeys(names, "same")
    kinds["inv_em"] = "blocks"
    ok = [Aux(kgain=g, inv_em=2.0 * x), Aux(kgain=g, inv_em=3.0 * y)]
    slots = pb._AuxRows._slots(ok, names, kinds)
    assert slots is not None and sorted(slots.values()) == [0, 0]
    common = [Aux(kgain=x, inv_em=2.0 * x), Aux(kgain=x, inv_em=3.0 * y)]
    assert pb._AuxRows._slots(common, names, kinds) is None
    other_kind = [Aux(inv_em=2.0 * x), Aux(inv_em=3.0 * g)]
    assert pb._AuxRows._slots(other_kind, names, kinds) is None


def test_a_pixel_law_answers_any_form_of_levels_alike(params, frames):
    # PixelLaw's fast path (a float64 array as given) and the other forms: a list, a scalar, a
    # float32 array, levels not tabulated (computed for the row) -- the same numbers
    laws, _ = pb.evaluate_pixels(params, frames, [400, 401], (0.93, 0.97), None, True, False, OPTIONS, LEVELS,
                                 condition=True)
    d = laws[0]
    ref = d.quantile(LEVELS)
    assert isinstance(d.mean(), float) and isinstance(d.std(), float)
    assert np.array_equal(d.quantile(list(LEVELS)), ref)
    assert d.quantile(float(LEVELS[7])) == ref[7]
    lv32 = LEVELS.astype(np.float32)
    assert np.array_equal(d.quantile(lv32), laws[0]._laws.row(0).quantile(lv32.astype(float))[0])
    ref[:] = 0.0                                   # (a copy: the table is not changed)
    assert np.all(d.quantile(LEVELS) > 20.0)
    assert laws[0].provenance.requested == "exact" and laws[0].provenance.fallback_reason is None


def test_mixture_series_of_rows_needing_different_terms_is_each_row_s_own():
    # pixel_batch.mixture_series when its rows stop at different numbers of terms (parts of
    # several K, a doubling: the trim of each part in place, then assembled) against each row alone
    # (one K, the usual path): the same series bit for bit (a row's terms depend on it only)
    kind = np.array([pb._UNIFORM, pb._UNIFORM, pb._NORM])
    var = np.ones(3)
    k4 = np.array([-1.2, -1.2, 0.0])
    # rows: a smooth law (a wide Gaussian part), a box-like one (a tiny Gaussian part), between,
    # and a near-box without a Gaussian part, whose cf bound decays too slowly for a first guess
    # of the terms (from 64, doubled to 16384, leaving row 0 done at 64)
    A = np.array([[0.3, 0.1, 0.4], [0.3, 0.2, 1e-4], [0.25, 0.1, 0.03], [0.3, 1e-6, 0.0]])
    comps = [pb.row_terms(np.array([20.0, 21.0, 22.0, 23.0]) + d, A * s, var, kind, k4)
             for d, s in ((0.0, 1.0), (0.2, 1.1))]
    weights = np.array([0.4, 0.6])
    mean, sd, lo, hi, Fk, Kt = pb.mixture_series(comps, weights, 1e-6)
    assert len(set(Kt.tolist())) == 4 and Kt[3] > 4096      # (the assembled path, a doubling)
    for i in range(4):
        one = pb.mixture_series([tuple(v[i:i + 1] for v in cp) for cp in comps], weights, 1e-6)
        assert (one[0][0], one[1][0], one[2][0], one[3][0], one[5][0]) == (mean[i], sd[i], lo[i], hi[i], Kt[i])
        assert np.array_equal(one[4][0], Fk[i, :one[4].shape[1]]) and not np.any(Fk[i, one[4].shape[1]:])
