"""`sls-uq mlx90640`: JSON keys and values against the conversion on floats and against Monte Carlo
of the same conversion (numpy sample arrays), labels, --all, --figure, error cases. Pure (no ROS)."""
import json

import numpy as np
import pytest
from scipy import stats

from sls_thermal_plant import mlx90640 as mlx
from sls_thermal_plant.mlx90640_pixels import pixel_temperatures
from sls_uq_monitor import cli

PIX = 400


def run(capsys, *argv):
    rc = cli.main(["mlx90640", *argv])
    out = capsys.readouterr()
    return rc, out.out, out.err


def run_json(capsys, *argv):
    rc, out, err = run(capsys, *argv, "--json")
    assert rc == 0, err
    return json.loads(out)


def frame_of(frames, pixel):
    return next(f for f in frames if f[833] == mlx.pixel_subpage(pixel))


def test_json_has_the_keys_of_calibration(capsys):
    rc = cli.main(["calibration", "--json", "--mc-samples", "1000", "--quantiles", "5"])
    cal = json.loads(capsys.readouterr().out)
    assert rc == 0
    mine = run_json(capsys, "--quantiles", "5", "--adc-quantisation", "--mc-samples", "1000")
    for key in ("nominal", "method", "mean", "std", "quantiles"):
        assert key in mine and key in cal
    assert set(mine["quantiles"]) == set(cal["quantiles"]) == {"levels", "values"}
    assert mine["quantiles"]["levels"] == cal["quantiles"]["levels"] == [0.1, 0.3, 0.5, 0.7, 0.9]
    assert mine["unit"] == cal["unit"] == "degC"


def test_nominal_is_the_conversion_on_floats(capsys, params, frames):
    f = frame_of(frames, PIX)
    ref = mlx.pixel_temperature(params, [float(w) for w in f], PIX, 0.95)
    for pixel in ("400", "12,16"):
        r = run_json(capsys, "--pixel", pixel, "--mc-samples", "0")
        assert r["pixel"] == PIX and (r["row"], r["column"]) == (12, 16)
        assert r["nominal"] == ref
        # nothing uncertain: a point mass at the nominal value
        assert r["mean"] == ref and r["std"] == 0.0 and set(r["quantiles"]["values"]) == {ref}
    # a uniform emissivity's nominal is its midpoint; a reflected temperature is passed through
    r = run_json(capsys, "--emissivity", "0.93,0.97", "--reflected-temperature", "17", "--mc-samples", "0")
    assert r["nominal"] == pytest.approx(mlx.pixel_temperature(params, list(f), PIX, 0.95, 17.0), abs=1e-12)
    r = run_json(capsys, "--emissivity", "0.9", "--pixel", "401", "--mc-samples", "0")
    assert r["nominal"] == mlx.pixel_temperature(params, list(frame_of(frames, 401)), 401, 0.9)
    # the default (shipped) frames give the manufacturer's reference temperatures
    assert r["nominal"] != pytest.approx(mlx.load_reference_temperatures()[401], abs=0.01)  # (emissivity 0.9)
    r = run_json(capsys, "--pixel", "401", "--mc-samples", "0")
    assert r["nominal"] == pytest.approx(mlx.load_reference_temperatures()[401], abs=0.01)


def _mc(params, frames, m, seed, quant=True, eps=None, aux=False, pixel=PIX):
    """Monte Carlo of the same conversion written out here: the pixel word (and the auxiliary
    words) + U(-0.5, 0.5), emissivity ~ U(eps)."""
    rng = np.random.default_rng(seed)
    words = [float(w) for w in frame_of(frames, pixel)]
    if quant:
        words[pixel] += rng.uniform(-0.5, 0.5, m)
    if aux:
        for i in (768, 776, 778, 800, 808, 810):
            words[i] += rng.uniform(-0.5, 0.5, m)
    e = 0.95 if eps is None else rng.uniform(*eps, m)
    return mlx.pixel_temperature(params, words, pixel, e)


def _w1_quantiles(levels, q, samples):
    """W1 between a law given by quantiles at midpoint levels and samples (midpoint rule)."""
    return float(np.mean(np.abs(np.asarray(q) - np.quantile(samples, levels))))


@pytest.fixture(scope="module")
def mc_quant(params, frames):
    m = 10**6
    return _mc(params, frames, m, 11), _mc(params, frames, m, 12)


def test_quantisation_by_the_exact_method_matches_monte_carlo_in_w1(capsys, params, frames, mc_quant):
    a, b = mc_quant
    r = run_json(capsys, "--adc-quantisation", "--quantiles", "1000", "--mc-samples", "1000")
    assert r["method"] == "exact" and r["requested"] == "exact" and r["fallback_reason"] is None
    lv = r["quantiles"]["levels"]
    w1 = _w1_quantiles(lv, r["quantiles"]["values"], a)
    floor = _w1_quantiles(lv, np.quantile(b, lv), a)            # two independent MC sets
    # sampling error of W1 of 10^6 samples: ~1.29 std / sqrt(m) = 2.6e-4 degC (std 0.2)
    assert w1 <= 3 * floor + 1e-4, (w1, floor)
    se = a.std() / np.sqrt(a.size)
    assert abs(r["mean"] - a.mean()) < 4 * se and r["std"] == pytest.approx(a.std(), rel=3e-3)
    assert 0.1 < r["std"] < 0.5                                 # ~ 1 degC per count / sqrt(12)


def test_quantisation_and_emissivity_moments_and_w1(capsys, params, frames):
    m = 10**6
    a = _mc(params, frames, m, 13, eps=(0.93, 0.97))
    r = run_json(capsys, "--adc-quantisation", "--emissivity", "0.93,0.97", "--quantiles", "1000",
                 "--mc-samples", "1000")
    assert r["method"] == "exact (conditioned on 1 source, 4 strata)" and r["requested"] == "exact"
    se = a.std() / np.sqrt(m)
    assert abs(r["mean"] - a.mean()) < 4 * se + 2e-5 and r["std"] == pytest.approx(a.std(), rel=5e-3)
    # conditioned on the emissivity, the exact method is within MC's noise (tests/test_mlx90640.py);
    # unconditioned (--strata 0) it is ~9x MC's noise floor, from the 1/emissivity linearisation
    lv = r["quantiles"]["levels"]
    floor = _w1_quantiles(lv, np.quantile(_mc(params, frames, m, 15, eps=(0.93, 0.97)), lv), a)
    w1 = _w1_quantiles(lv, r["quantiles"]["values"], a)
    assert w1 <= 3 * floor, (w1, floor)
    r0 = run_json(capsys, "--adc-quantisation", "--emissivity", "0.93,0.97", "--quantiles", "1000",
                  "--mc-samples", "0", "--strata", "0")
    assert r0["method"] == "exact"
    assert _w1_quantiles(lv, r0["quantiles"]["values"], a) > 3 * w1


def test_method_mc_and_an_honest_fallback_label(capsys, params, frames):
    m = 10**6
    a = _mc(params, frames, m, 14, eps=(0.93, 0.97), aux=True)
    r = run_json(capsys, "--adc-quantisation", "--adc-quantisation-aux", "--emissivity", "0.93,0.97",
                 "--method", "mc", "--samples", "200000", "--mc-samples", "1000")
    assert r["method"] == "mc" and r["requested"] == "mc"
    # MC(2e5) vs MC(1e6): means within the sampling error of both
    se = np.hypot(a.std() / np.sqrt(2e5), a.std() / np.sqrt(m))
    assert abs(r["mean"] - a.mean()) < 4 * se and r["std"] == pytest.approx(a.std(), rel=0.01)
    # a reflected temperature U(15, 20) makes the unconditioned exact method's error estimate too
    # large: it falls back to Monte Carlo, and the output says so
    args = ("--adc-quantisation", "--adc-quantisation-aux", "--emissivity", "0.93,0.97",
            "--reflected-temperature", "15,20")
    r = run_json(capsys, *args, "--mc-samples", "1000", "--strata", "0")
    assert r["method"] == "mc (fallback from exact)" and r["requested"] == "exact"
    assert "exceeds" in r["fallback_reason"]
    # conditioned on both (4 x 4 strata) its error estimate is small enough, and it is within MC's
    # noise (measured W1 to 10^6 MC samples 2.3e-4 degC, their sampling error 3.1e-4)
    r = run_json(capsys, *args, "--mc-samples", "200000")
    assert r["method"] == "exact (conditioned on 2 sources, 16 strata)" and r["fallback_reason"] is None
    assert r["monte_carlo"]["w1_to_method"] < 3 * r["monte_carlo"]["w1_sampling_error"]


def test_the_monte_carlo_block_states_its_sampling_error(capsys):
    r = run_json(capsys, "--adc-quantisation", "--mc-samples", "400000")
    m = r["monte_carlo"]
    assert m["samples"] == 400000
    assert m["w1_sampling_error"] == pytest.approx(1.29 * m["std"] / np.sqrt(4e5))
    assert m["w1_to_method"] < 3 * m["w1_sampling_error"]


def test_auxiliary_quantisation_is_shared_by_the_pixels_of_a_frame(params, frames):
    # the tool's sources: one per auxiliary word per frame, shared by all its pixels
    from sls_uq_monitor import core as uq
    from sls_uq_monitor.mlx90640_cli import Inputs, _pixels_read
    pixels = [400, 402]                                          # same subpage
    read = _pixels_read(params, frames, pixels, None)
    src = Inputs(frames, read, (0.95, 0.95), None, False, True, "uq")
    v = pixel_temperatures(params, src.frames, pixels)
    d = uq.evaluate(v[0] - v[1], "exact", fallback=None)
    # a shared Ta error moves both pixels alike: their difference varies much less than each
    s0 = uq.evaluate(v[0], "exact", fallback=None).std()
    assert s0 > 0.005 and d.std() < 0.2 * s0


def test_pixel_temperatures_equals_pixel_temperature(params, frames):
    ps = list(range(0, 768, 7))
    both = pixel_temperatures(params, frames, ps, 0.94, 18.0)
    for p, t in zip(ps, both, strict=True):
        assert t == pytest.approx(mlx.pixel_temperature(params, list(frame_of(frames, p)), p, 0.94, 18.0), abs=1e-12)


def test_all_pixels_table_and_json(capsys, params, frames, tmp_path):
    rs = run_json(capsys, "--all")
    img = mlx.temperatures(params, frames, 0.95).reshape(-1)
    assert isinstance(rs, list) and [r["pixel"] for r in rs] == list(range(768))
    assert np.max(np.abs(np.array([r["nominal"] for r in rs]) - img)) < 1e-12
    assert np.max(np.abs(img - mlx.load_reference_temperatures())) < 0.01
    assert all("monte_carlo" not in r for r in rs)
    # the table (with uncertain inputs every pixel's exact law is computed: the pixel batch,
    # tests/test_mlx90640_batch.py; here the nominal table)
    rc, out, err = run(capsys, "--all")
    assert rc == 0, err
    lines = out.strip().splitlines()
    assert lines[0].split()[:3] == ["pixel", "row", "col"] and len(lines) == 1 + 768 + 1
    row = lines[1 + PIX].split()
    assert int(row[0]) == PIX and row[-1] == "exact" and abs(float(row[3]) - img[PIX]) < 1e-3
    # one frame: only its subpage's pixels
    path = _write_frames(frames[1:], tmp_path)
    rs = run_json(capsys, "--all", "--frame", path)
    assert [r["pixel"] for r in rs] == [int(p) for p in np.flatnonzero(mlx.pixel_subpage(np.arange(768)) == 0)]


def _write_frames(frs, directory):
    path = f"{directory}/frames.csv"
    with open(path, "w") as f:
        for fr in frs:
            f.write(",".join(str(int(w)) for w in fr) + "\n")
    return path


def test_figure(capsys, tmp_path):
    png = tmp_path / "pixel.png"
    r = run_json(capsys, "--adc-quantisation", "--emissivity", "0.93,0.97", "--figure", str(png), "--mc-samples",
                 "20000")
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and r["monte_carlo"]["samples"] == 20000
    rc, _, err = run(capsys, "--figure", str(tmp_path / "x.png"))
    assert rc == 2 and "not uncertain" in err


def test_help_explains_every_option(capsys):
    with pytest.raises(SystemExit) as exc:
        cli.main(["mlx90640", "--help"])
    assert exc.value.code == 0
    text = capsys.readouterr().out
    p = cli.build_parser().subcommands["mlx90640"]
    for action in p._actions:
        for opt in action.option_strings:
            assert opt in text
        assert action.help, action.option_strings


@pytest.mark.parametrize("case, match", [
    ("eeprom_kvdd", r"0x2433 .*kVdd = 0"),
    ("eeprom_short", r"EEPROM: expected 832 words"),
    ("frame_short", r"frame 0 \(line 1\).*expected 834 words"),
    ("word_range", r"frame 1 \(line 2\).*frame word 5 = 70000 is outside"),
    ("subpage_word", r"word 833 \(subpage number\) = 2"),
    ("not_integers", r"not a list of integers"),
    ("missing", r"does not exist"),
])
def test_bad_input_is_exit_2_naming_the_problem(capsys, frames, tmp_path, case, match):
    ee = mlx.load_eeprom().copy()
    args = []
    if case == "eeprom_kvdd":
        ee[0x33] = 0x008A
    if case.startswith("eeprom") or case == "not_integers":
        p = tmp_path / "ee.csv"
        words = [str(w) for w in (ee[:831] if case == "eeprom_short" else ee)]
        if case == "not_integers":
            words[3] = "x12"
        p.write_text(",".join(words))
        args = ["--eeprom", str(p)]
    elif case == "missing":
        args = ["--frame", str(tmp_path / "nope.csv")]
    else:
        frs = [f.copy() for f in frames]
        if case == "frame_short":
            frs[0] = frs[0][:833]
        elif case == "word_range":
            frs[1][5] = 70000
        else:
            frs[0][833] = 2
        p = tmp_path / "fr.csv"
        p.write_text("\n".join(",".join(str(int(w)) for w in f) for f in frs))
        args = ["--frame", str(p)]
    rc, out, err = run(capsys, *args)
    assert rc == 2 and out == ""
    assert err.startswith("sls-uq mlx90640: ")
    import re
    assert re.search(match, err), err


@pytest.mark.parametrize("argv, match", [
    (["--pixel", "768"], "--pixel must be an index 0..767"),
    (["--pixel", "24,0"], "row must be 0..23"),
    (["--pixel", "a"], "--pixel must be"),
    (["--emissivity", "0.97,0.93"], "--emissivity 'A,B' needs A < B"),
    (["--emissivity", "1.2"], r"--emissivity must lie in"),
    (["--reflected-temperature", "x"], "--reflected-temperature must be a number"),
    (["--mc-samples", "1"], "--mc-samples must be 0 or >= 2"),
    (["--quantiles", "0"], "--quantiles must be >= 1"),
])
def test_bad_options_are_exit_2(capsys, argv, match):
    rc, out, err = run(capsys, *argv)
    assert rc == 2 and match in err, err


def test_unknown_option_and_a_pixel_of_the_missing_subpage(capsys, frames, tmp_path):
    with pytest.raises(SystemExit) as exc:
        cli.main(["mlx90640", "--bogus"])
    assert exc.value.code == 2 and "unrecognized arguments: --bogus" in capsys.readouterr().err
    path = _write_frames(frames[1:], tmp_path)                  # subpage 0 only
    rc, _, err = run(capsys, "--frame", path, "--pixel", "401")
    assert rc == 2 and "pixel 401 is not measured in the given frame(s) (subpages [0])" in err


def test_uniform_sources_are_what_the_options_say(params, frames):
    # the tool's quantisation source is U(-0.5, 0.5) and its emissivity U(A, B)
    from sls_uq_monitor import core as uq
    from sls_uq_monitor.mlx90640_cli import Inputs
    src = Inputs(frames, {1: {PIX}}, (0.93, 0.97), None, True, False, "uq")   # frame 1 = subpage 0
    q = src.frames[1][PIX] - float(frames[1][PIX])
    d = uq.evaluate(q, "exact", fallback=None)
    assert d.std() == pytest.approx(stats.uniform(-0.5, 1).std(), rel=1e-9) and abs(d.mean()) < 1e-12
    e = uq.evaluate(src.emissivity, "exact", fallback=None)
    assert e.mean() == pytest.approx(0.95) and e.std() == pytest.approx(0.04 / np.sqrt(12), rel=1e-9)
