"""MLX90640 conversion (sls_thermal_plant.mlx90640) against one real device's data.

Pure and fast (no ROS). The reference temperatures are the manufacturer's library's (emissivity
0.95, reflected temperature Ta - 8 degC, both subpages): the library's CalculateTo fills only the
pixels of a frame's subpage, so the image is the subpage-1 frame's pixels plus the subpage-0
frame's pixels, each with its own frame's Ta - 8 as Tr. ``mlx.temperatures`` does the same.
"""
import os

import numpy as np
import pytest
from scipy import stats

from sls_thermal_plant import mlx90640 as mlx

REF = mlx.REFERENCE_DIR


def frame_of(frames, sub):
    return next(f for f in frames if f[833] == sub)


# ---------------------------------------------------------------------------------------------
# data files
# ---------------------------------------------------------------------------------------------

@pytest.mark.skipif(not os.path.isdir(REF), reason="reference folder not on this machine")
@pytest.mark.parametrize("name", ["eeprom", "frames", "reference"])
def test_packaged_copies_equal_reference_files(name):
    with open(mlx.data_path(name), "rb") as a, open(os.path.join(REF, mlx._DATA_FILES[name]), "rb") as b:
        assert a.read() == b.read()


def test_data_path_accepts_a_user_file(tmp_path):
    p = tmp_path / "ee.csv"
    p.write_text(", ".join(str(w) for w in mlx.load_eeprom()) + "\n")
    assert np.array_equal(mlx.load_eeprom(p), mlx.load_eeprom())
    with pytest.raises(mlx.Mlx90640Error, match="does not exist"):
        mlx.load_eeprom(tmp_path / "missing.csv")


def test_shipped_data_shapes(frames):
    assert mlx.load_eeprom().shape == (832,)
    assert [f.shape for f in frames] == [(834,), (834,)]
    assert [int(f[833]) for f in frames] == [1, 0]


# ---------------------------------------------------------------------------------------------
# parameters
# ---------------------------------------------------------------------------------------------

def test_parameters_of_the_reference_device(params):
    p = params
    assert (p.kVdd, p.vdd25) == (-2880.0, -11968.0)
    assert p.resolutionEE == 2 and p.calibrationModeEE == 1          # 18 bit, chess-calibrated
    assert p.ct == (-40.0, 0.0, 120.0, 240.0)
    assert p.tgc == 0.0 and p.gainEE == 6010.0
    assert p.brokenPixels == () and p.outlierPixels == ()
    assert p.alpha.shape == p.offset.shape == p.kta.shape == p.kv.shape == (768,)
    assert np.all(p.alpha > 0) and np.all((p.alpha > 1e-8) & (p.alpha < 1e-6))
    with pytest.raises(ValueError):
        p.alpha[0] = 1.0                                                 # read-only
    with pytest.raises(AttributeError):
        p.kVdd = 0.0                                                     # frozen


def _ee():
    return mlx.load_eeprom().copy()


@pytest.mark.parametrize("addr, value, match", [
    (0x2433, 0x008A, r"0x2433.*kVdd = 0"),                  # high byte (kVdd) zeroed
    (0x2432, 0x2400, r"0x2432.*KtPTAT = 0"),
    (0x2430, 0x0000, r"0x2430.*GAIN = 0"),
    (0x243F, 0x0669, r"0x243F.*corner temperatures"),       # step bits cleared -> CT3 = CT4 = 0
    (0x2439, 0x0000, r"0x2439.*compensation-pixel alpha"),
    (0x240A, 0x04D9, r"0x240A.*not a MLX90640"),            # device-select bit 6
    (0x2421, 0x0000, r"0x2421.*alpha .* not > 0"),          # alphaRef 0 -> negative alphas
])
def test_corrupted_eeprom_word_is_an_error_naming_the_address(addr, value, match):
    ee = _ee()
    ee[addr - 0x2400] = value
    with pytest.raises(mlx.Mlx90640Error, match=match):
        mlx.extract_parameters(ee)


def test_eeprom_length_and_word_range():
    with pytest.raises(mlx.Mlx90640Error, match="expected 832 words"):
        mlx.extract_parameters(_ee()[:831])
    ee = _ee()
    ee[100] = 0x10000
    with pytest.raises(mlx.Mlx90640Error, match="word 100 .*0..0xFFFF"):
        mlx.extract_parameters(ee)
    ee = _ee().astype(float)
    ee[5] = 3.5
    with pytest.raises(mlx.Mlx90640Error, match="word 5 "):
        mlx.extract_parameters(ee)


def test_bad_pixel_rules():
    ee = _ee()
    for p in (10, 200, 400, 600, 700):                      # 5 broken, none adjacent
        ee[0x40 + p] = 0
    with pytest.raises(mlx.Mlx90640Error, match="5 broken .* more than the 4"):
        mlx.extract_parameters(ee)
    ee = _ee()
    ee[0x40 + 400] = 0                                      # broken
    ee[0x40 + 433] |= 1                                     # outlier, diagonal neighbour of 400
    with pytest.raises(mlx.Mlx90640Error, match="0x25D0 and 0x25F1: adjacent"):
        mlx.extract_parameters(ee)
    ee = _ee()
    ee[0x40 + 31] = 0
    ee[0x40 + 32] = 0                                        # consecutive indices, not neighbours
    p = mlx.extract_parameters(ee)
    assert p.brokenPixels == (31, 32) and p.outlierPixels == ()


def test_broken_pixel_is_the_mean_of_its_same_subpage_neighbours(frames):
    ee = _ee()
    ee[0x40 + 400] = 0
    p = mlx.extract_parameters(ee)
    f = frame_of(frames, int(mlx.pixel_subpage(400)))
    to = mlx.object_temperatures(p, f)
    nb = [367, 369, 431, 433]                               # chess: the 4 diagonal neighbours
    assert to[400] == pytest.approx(np.mean(to[nb]), abs=1e-12)
    assert mlx.pixel_temperature(p, list(f), 400) == pytest.approx(to[400], abs=1e-9)
    raw = mlx.object_temperatures(p, f, correct_bad=False)
    assert np.isfinite(raw[400]) and raw[400] != to[400]


# ---------------------------------------------------------------------------------------------
# conversion against the manufacturer's library
# ---------------------------------------------------------------------------------------------

def test_every_pixel_matches_the_reference_within_0_01_degC(params, frames):
    # both subpages combined as the reference was made: each frame gives the pixels of its
    # subpage (chess pattern), with emissivity 0.95 and Tr = that frame's Ta - 8 degC
    img = mlx.temperatures(params, frames, emissivity=0.95)
    ref = mlx.load_reference_temperatures().reshape(24, 32)
    assert img.shape == (24, 32) and np.all(np.isfinite(img))
    err = np.abs(img - ref)
    assert err.max() <= 0.01, err.max()
    assert err.max() < 5e-4                                  # measured: 2.3e-4 degC (pixel 100)
    # explicit reflected temperature = Ta - 8 gives the same image
    f1, f0 = frames
    img1 = mlx.object_temperatures(params, f1, 0.95, mlx.ta(params, f1) - 8.0)
    assert np.allclose(img.ravel()[np.isfinite(img1)], img1[np.isfinite(img1)], atol=1e-12, rtol=0)
    # frame order does not matter
    assert np.array_equal(mlx.temperatures(params, [f0, f1]), img, equal_nan=True)


def test_ta_and_vdd_are_plausible(params, frames):
    for f in frames:                       # both frames carry the same auxiliary words
        v, t = mlx.vdd(params, f), mlx.ta(params, f)
        # Vdd = (4 * (-3004) + 11968) / -2880 + 3.3 = 3.31667 V (resolution correction 2^2 / 2^0)
        assert v == pytest.approx(3.3 + 48.0 / 2880.0, abs=1e-12)
        assert t == pytest.approx(25.7495, abs=1e-3)        # degC, a room-temperature sensor
        assert 3.0 < v < 3.6 and 0.0 < t < 50.0


# ---------------------------------------------------------------------------------------------
# frame validation
# ---------------------------------------------------------------------------------------------

def test_frame_of_wrong_length_is_an_error(params, frames):
    f = frame_of(frames, 0)
    for bad in (f[:833], np.append(f, 0), f[:768]):
        with pytest.raises(mlx.Mlx90640Error, match="expected 834 words"):
            mlx.ta(params, bad)
        with pytest.raises(mlx.Mlx90640Error, match="expected 834 words"):
            mlx.object_temperatures(params, bad)
    with pytest.raises(mlx.Mlx90640Error, match="expected 834 words"):
        mlx.pixel_temperature(params, list(f[:833]), 400)


@pytest.mark.parametrize("value", [2, 65535, 0.5, -1])
def test_subpage_word_out_of_range_is_an_error(params, frames, value):
    f = frame_of(frames, 0).astype(float)
    f[833] = value
    with pytest.raises(mlx.Mlx90640Error, match="word 833 \\(subpage number\\)"):
        mlx.object_temperatures(params, f)
    with pytest.raises(mlx.Mlx90640Error, match="word 833"):
        mlx.pixel_temperature(params, list(f), 400)


def test_frame_words_out_of_range_are_errors(params, frames):
    f = frame_of(frames, 0).astype(float)
    g = f.copy()
    g[5] = 70000
    with pytest.raises(mlx.Mlx90640Error, match="frame word 5 .*outside"):
        mlx.object_temperatures(params, g)
    g = f.copy()
    g[810] = np.nan
    with pytest.raises(mlx.Mlx90640Error, match="frame word 810"):
        mlx.vdd(params, g)
    g = f.copy()
    g[832] = 70000
    with pytest.raises(mlx.Mlx90640Error, match="word 832 \\(control register 1\\)"):
        mlx.ta(params, g)
    words = list(f)
    words[3] = np.array([1.0, 70000.0])
    with pytest.raises(mlx.Mlx90640Error, match="frame word 3 "):
        mlx.pixel_temperature(params, words, 400)
    with pytest.raises(mlx.Mlx90640Error, match="not measured in subpage 0"):
        mlx.pixel_temperature(params, list(f), 401)
    with pytest.raises(mlx.Mlx90640Error, match="pixel must be"):
        mlx.pixel_temperature(params, list(f), 768)
    with pytest.raises(mlx.Mlx90640Error, match="pattern"):
        mlx.object_temperatures(params, f, pattern="zigzag")


# ---------------------------------------------------------------------------------------------
# scalar path == vectorised path; reading patterns
# ---------------------------------------------------------------------------------------------

def test_scalar_path_equals_vectorised_path(params, frames):
    for f in frames:
        vec = mlx.object_temperatures(params, f)
        words = [float(w) for w in f]
        mine = np.flatnonzero(mlx.pixel_subpage(np.arange(768)) == f[833])
        assert np.all(np.isnan(np.delete(vec, mine)))
        sc = np.array([mlx.pixel_temperature(params, words, int(p)) for p in mine])
        assert np.max(np.abs(sc - vec[mine])) <= 1e-12


@pytest.mark.parametrize("sub", [0, 1])
def test_interleaved_pattern(params, frames, sub):
    # the same words read as an interleaved frame (control register bit 12 cleared): pixels are
    # those of the rows of parity `sub`; the device is chess-calibrated, so the documented
    # interleave correction (ilChessC) applies. Not checked against reference values.
    f = frame_of(frames, sub).astype(float)
    f[832] = int(f[832]) & ~0x1000
    to = mlx.object_temperatures(params, f)
    rows = np.arange(768) // 32
    assert np.all(np.isfinite(to[rows % 2 == sub])) and np.all(np.isnan(to[rows % 2 != sub]))
    forced = mlx.object_temperatures(params, frame_of(frames, sub), pattern="interleaved")
    assert np.array_equal(forced, to, equal_nan=True)
    words = list(f)
    for p in np.flatnonzero(rows % 2 == sub)[::37]:
        assert mlx.pixel_temperature(params, words, int(p)) == pytest.approx(to[p], abs=1e-12)
    # the chess reading of the same words on the common pixels differs by the correction only
    chess = mlx.object_temperatures(params, frame_of(frames, sub))
    both = np.isfinite(chess) & np.isfinite(to)
    d = np.abs(chess[both] - to[both])
    assert 0 < d.max() < 1.0


def test_range_function_is_the_piecewise_definition(params):
    p = params
    k, ct, r = p.ksTo, p.ct, p.alphaCorrR
    t = np.linspace(-80, 400, 4801)
    rng = np.select([t < ct[1], t < ct[2], t < ct[3]], [0, 1, 2], 3)
    ref = np.array([r[x] * (1 + k[x] * (ti - ct[x])) for ti, x in zip(t, rng, strict=True)])
    assert np.max(np.abs(mlx._g_range(p, t) - ref)) < 1e-14


# ---------------------------------------------------------------------------------------------
# floats, sample arrays, uncertain values
# ---------------------------------------------------------------------------------------------

PIX = 400


def test_numpy_sample_array_input(params, frames):
    f = frame_of(frames, int(mlx.pixel_subpage(PIX)))
    rng = np.random.default_rng(20261215)
    words = [float(w) for w in f]
    x0 = mlx.pixel_temperature(params, words, PIX)
    words[PIX] = f[PIX] + rng.uniform(-0.5, 0.5, 1000)
    t = mlx.pixel_temperature(params, words, PIX)
    assert t.shape == (1000,) and np.all(np.isfinite(t))
    assert t.std() > 0.05 and abs(t.mean() - x0) < 0.05
    # the vectorised path on 1000 frames gives the same samples
    many = np.tile(f.astype(float), (1000, 1))
    many[:, PIX] = words[PIX]
    assert np.max(np.abs(mlx.object_temperatures(params, many)[:, PIX] - t)) < 1e-12


def test_sample_arrays_of_emissivity_and_tr_in_the_vectorised_path(params, frames):
    f = frame_of(frames, 0)
    e = np.array([0.93, 0.95, 0.97])
    tr = np.array([15.0, 17.75, 20.0])
    to = mlx.object_temperatures(params, f, emissivity=e, tr=tr)
    assert to.shape == (3, 768)
    for k in range(3):
        one = mlx.object_temperatures(params, f, emissivity=float(e[k]), tr=float(tr[k]))
        assert np.allclose(to[k], one, atol=1e-12, rtol=0, equal_nan=True)
        assert mlx.pixel_temperature(params, list(f), PIX, e, tr)[k] == pytest.approx(one[PIX], abs=1e-12)


def test_uncertain_auxiliary_words_and_reflected_temperature(params, frames):
    # any word may be uncertain (here PTAT, the gain word and the CP word too) and so may Tr;
    # the exact result's mean is the float conversion's to second order
    from sls_uq_monitor import core as uq
    f = frame_of(frames, 0)
    words = [float(w) for w in f]
    for i in (PIX, 800, 778, 776):
        words[i] = f[i] + uq.source(stats.uniform(-0.5, 1.0))
    tr = 17.75 + uq.source(stats.norm(0.0, 1.0))
    v = mlx.pixel_temperature(params, words, PIX, emissivity=0.95, tr=tr)
    d = uq.evaluate(v, "exact", fallback=None)
    x0 = mlx.pixel_temperature(params, [float(w) for w in f], PIX, tr=17.75)
    assert abs(d.mean() - x0) < 0.01 and 0.1 < d.std() < 1.0
    t = mlx.ta(params, words)                                # Ta of an uncertain PTAT word
    assert abs(uq.evaluate(t, "exact", fallback=None).mean() - mlx.ta(params, f)) < 1e-3


def test_aux_with_another_emissivity_is_a_fresh_aux_sharing_the_frame_quantities(params, frames):
    # _Aux.with_emissivity (the batch's strata): the frame's quantities are the same objects (with
    # uncertain auxiliary words: not recomputed with new residuals), those of the emissivity / Tr
    # the numbers of a fresh _Aux -- for floats and for the core's uncertain values
    from sls_uq_monitor import core as uq
    f = frame_of(frames, 0)
    words = [float(w) for w in f]
    for i in (800, 778, 776):
        words[i] = f[i] + uq.source(stats.uniform(-0.5, 1.0))
    ctrl, sub = mlx.validate_frame(words)
    mode = mlx._mode(ctrl, None)
    base = mlx._Aux(params, words, ctrl, sub, mode, 0.95, None)
    for em, tr in ((0.93, None), (uq.source(stats.uniform(0.94, 0.01)), 17.5)):
        new = base.with_emissivity(em, tr)
        fresh = mlx._Aux(params, words, ctrl, sub, mode, em, tr)
        for name in ("vdd", "ta", "kgain", "dta", "dv", "pix_os_cp", "tak4"):
            assert getattr(new, name) is getattr(base, name)
        assert new.emissivity is em and base.emissivity == 0.95
        for name in ("tr", "inv_em", "ta_r"):
            a, b = getattr(new, name), getattr(fresh, name)
            if isinstance(b, float):
                assert a == b
            else:
                da, db = uq.evaluate(a, "exact", fallback=None), uq.evaluate(b, "exact", fallback=None)
                assert da.mean() == pytest.approx(db.mean(), rel=1e-12)
                assert da.std() == pytest.approx(db.std(), rel=1e-9)
                assert da.std() > 0


def _uq_pixel(params, f, word=True, eps=True):
    from sls_uq_monitor import core as uq
    words = [float(w) for w in f]
    if word:
        words[PIX] = f[PIX] + uq.source(stats.uniform(-0.5, 1.0))
    e = uq.source(stats.uniform(0.93, 0.04)) if eps else 0.95
    v = mlx.pixel_temperature(params, words, PIX, emissivity=e)
    return uq.evaluate(v, "exact", fallback=None)           # no silent Monte Carlo fallback


def _mc_pixel(params, f, seed, m=10**6, word=True, eps=True):
    rng = np.random.default_rng(seed)
    words = [float(w) for w in f]
    if word:
        words[PIX] = f[PIX] + rng.uniform(-0.5, 0.5, m)
    e = rng.uniform(0.93, 0.97, m) if eps else 0.95
    return mlx.pixel_temperature(params, words, PIX, emissivity=e)


@pytest.fixture(scope="module")
def exact_and_mc(params, frames):
    """Pixel 400: quantisation U(-0.5, 0.5) of its word, emissivity U(0.93, 0.97); the exact
    method and two independent 10^6-sample Monte Carlo sets of the same conversion."""
    f = frame_of(frames, int(mlx.pixel_subpage(PIX)))
    return _uq_pixel(params, f), _mc_pixel(params, f, 1), _mc_pixel(params, f, 2)


def test_uncertain_input_moments_agree_with_monte_carlo(exact_and_mc):
    d, a, b = exact_and_mc
    assert d.method == "exact"
    se = a.std() / np.sqrt(a.size)
    assert abs(d.mean() - a.mean()) < 4 * se                 # measured 1.3e-5 degC (se 2.2e-4)
    assert abs(d.std() - a.std()) < 0.005 * a.std()          # measured 0.224 vs 0.224


def test_uncertain_input_qmc_matches_monte_carlo_in_w1(params, frames, exact_and_mc):
    # the core's qmc method (scrambled Sobol over the value's 2 sources, graph replayed exactly;
    # its plain estimator, as the conversion's piecewise-linear Ta terms are clips) meets the MC
    # criterion: measured W1 1.6e-4 (floor 1.7e-4: MC's noise alone), its own error estimate
    # 1.4e-5 degC.
    from sls_uq_monitor import core as uq
    f = frame_of(frames, int(mlx.pixel_subpage(PIX)))
    words = [float(w) for w in f]
    words[PIX] = f[PIX] + uq.source(stats.uniform(-0.5, 1.0))
    v = mlx.pixel_temperature(params, words, PIX, emissivity=uq.source(stats.uniform(0.93, 0.04)))
    d = uq.evaluate(v, "qmc")
    assert d.provenance.method == d.provenance.requested == "qmc" and d.provenance.info["sources"] == 2
    _, a, b = exact_and_mc
    floor = stats.wasserstein_distance(a, b)                 # two independent MC sets
    w1 = uq.wasserstein(d, a)
    assert w1 <= 3 * floor, (w1, floor, 1.29 * a.std() / np.sqrt(a.size))
    assert d.error_estimate < 0.25 * floor, d.error_estimate  # well below MC's sampling error


def _broken_400():
    ee = _ee()
    ee[0x40 + 400] = 0                                       # pixel 400 broken: its 4 diagonal neighbours
    return mlx.extract_parameters(ee)


def _conditioned_case(params, frames, pixel, seed, m=10**6):
    """The exact method (unconditioned and conditioned: ``condition_on="auto"``) and two independent
    10^6-sample Monte Carlo sets of the conversion of ``pixel`` with quantisation U(-0.5, 0.5) of
    every word it reads (its own, or its neighbours' for a broken pixel) and emissivity U(0.93, 0.97)."""
    from sls_uq_monitor import core as uq
    f = frame_of(frames, int(mlx.pixel_subpage(pixel)))
    bad = pixel in params.brokenPixels
    read = mlx._bad_neighbours(params, pixel, mlx._mode(mlx.validate_frame(f)[0], None)) if bad else [pixel]
    words = [float(w) for w in f]
    for j in read:
        words[j] = f[j] + uq.source(stats.uniform(-0.5, 1.0))
    e = uq.source(stats.uniform(0.93, 0.04))
    v = mlx.pixel_temperature(params, words, pixel, emissivity=e)
    plain = uq.evaluate(v, "exact", fallback=None)
    cond = uq.evaluate(v, "exact", fallback=None, condition_on="auto")
    mcs = []
    for s in (seed, seed + 1):
        rng = np.random.default_rng(s)
        w = [float(x) for x in f]
        for j in read:
            w[j] = f[j] + rng.uniform(-0.5, 0.5, m)
        mcs.append(np.asarray(mlx.pixel_temperature(params, w, pixel, emissivity=rng.uniform(0.93, 0.97, m))))
    return plain, cond, e, mcs


@pytest.mark.parametrize("case", ["pixel 400", "pixel 401 (other subpage)", "pixel 0 (corner)",
                                  "pixel 400 broken (its neighbours' mean)"])
def test_uncertain_input_exact_method_meets_monte_carlo_in_w1(params, frames, case):
    # The exact method conditioned on the emissivity (4 equal-probability strata, core.condition;
    # the automatic rule picks it): W1 to 10^6-sample Monte Carlo of the same conversion within 3x
    # MC's own noise floor W1(MC, MC). Measured, degC (W1 conditioned / unconditioned / floor):
    # 400: 1.6e-4 / 1.5e-3 / 3.5e-4; 401: 3.2e-4 / 1.3e-3 / 5.1e-4; 0: 4.8e-4 / 1.2e-3 / 5.9e-4;
    # 400 broken: 1.3e-4 / 1.2e-3 / 1.6e-4. Unconditioned (statistical linearisation with Gaussian
    # residuals over the whole emissivity range) it is 2-9x the floor, mostly from 1/emissivity and
    # its product with the pixel signal. (Pixel 0's remaining 3.2e-4 against the qmc reference is
    # the quantisation's linearised ** 0.25, not the emissivity: 8 strata give the same.)
    from sls_uq_monitor import core as uq
    p = _broken_400() if "broken" in case else params
    pixel = int(case.split()[1])
    plain, d, e, (a, b) = _conditioned_case(p, frames, pixel, seed=7 + pixel)
    assert d.method == "exact (conditioned on 1 source, 4 strata)" and d.provenance.requested == "exact"
    assert d.info["conditioned_on"] == [e._args[0].describe()] and d.info["components"] == 4
    floor = stats.wasserstein_distance(a, b)                 # two independent MC sets
    w1 = uq.wasserstein(d, a)
    assert w1 <= 3 * floor, (w1, floor)
    assert uq.wasserstein(plain, a) > 1.5 * w1              # (the unconditioned level, for contrast)
    se = a.std() / np.sqrt(a.size)
    assert abs(d.mean() - a.mean()) < 4 * se and abs(d.std() - a.std()) < 0.003 * a.std()
    assert d.error_estimate >= w1 - floor                    # the stated bound (pessimistic: ~1.5e-3)


def test_conditioned_exact_method_against_the_qmc_reference(params, frames, exact_and_mc):
    # qmc (error estimate ~1e-5 degC, far below MC's noise) resolves the bias MC cannot: pixel 400,
    # measured W1 to qmc 4.3e-5 conditioned (4 strata), 1.43e-3 unconditioned (d of the fixture)
    from sls_uq_monitor import core as uq
    f = frame_of(frames, int(mlx.pixel_subpage(PIX)))
    words = [float(w) for w in f]
    words[PIX] = f[PIX] + uq.source(stats.uniform(-0.5, 1.0))
    e = uq.source(stats.uniform(0.93, 0.04))
    v = mlx.pixel_temperature(params, words, PIX, emissivity=e)
    q = uq.evaluate(v, "qmc")
    assert q.error_estimate < 3e-5
    da = uq.evaluate(v, "exact", fallback=None, condition_on="auto")
    de = uq.evaluate(v, "exact", fallback=None, condition_on=[e])     # the automatic choice is e
    lv = np.linspace(0.01, 0.99, 21)
    assert np.allclose(da.quantile(lv), de.quantile(lv), rtol=0, atol=1e-12)
    assert uq.wasserstein(da, q) < 1e-4
    assert uq.wasserstein(exact_and_mc[0], q) > 1e-3
    # quantisation alone: no residual reaches the rule's share (largest 2.8e-7): unconditioned
    v0 = mlx.pixel_temperature(params, words, PIX, emissivity=0.95)
    assert uq.evaluate(v0, "exact", fallback=None, condition_on="auto").method == "exact"


def test_uncertain_quantisation_only_meets_the_monte_carlo_noise_floor(params, frames):
    # word quantisation alone (emissivity 0.95 fixed): the conversion is nearly affine in the
    # word and the exact method is within 3x the MC noise floor (measured W1 1.2e-4, floor ~1.4e-4)
    from sls_uq_monitor import core as uq
    f = frame_of(frames, int(mlx.pixel_subpage(PIX)))
    d = _uq_pixel(params, f, eps=False)
    a, b = _mc_pixel(params, f, 3, eps=False), _mc_pixel(params, f, 4, eps=False)
    assert uq.wasserstein(d, a) <= 3 * stats.wasserstein_distance(a, b)


def test_uncertain_word_at_the_twos_complement_wrap_is_refused(params, frames):
    from sls_uq_monitor import core as uq
    f = frame_of(frames, 0)
    words = [float(w) for w in f]
    words[PIX] = 32767.5 + uq.source(stats.uniform(-0.5, 1.0))
    with pytest.raises(mlx.Mlx90640Error, match="wrap-around"):
        mlx.pixel_temperature(params, words, PIX)
    words = [float(w) for w in f]
    words[833] = uq.source(stats.uniform(-0.5, 1.0))
    with pytest.raises(mlx.Mlx90640Error, match="word 833 .* must be a constant"):
        mlx.pixel_temperature(params, words, PIX)
