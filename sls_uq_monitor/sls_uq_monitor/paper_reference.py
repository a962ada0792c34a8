"""The paper's published figures the offline comparison puts next to our own measurements.

Source: "Sensitivity Analysis of the Laser Power Control System to Measurement Noise in SLS 3D
Printers", Table 1 (Laplace vs Monte Carlo: W1 of the steady-state tracking-error distribution to
a 10^6-sample Monte Carlo "ground truth", mean +- std over 30 repeats, and run time) and Fig. 8
(the same figures plotted against representation size / sample count), plus the statistics the
paper reports over the iterations (its Monte Carlo with 10^6 runs x 200 iterations).

The paper's "laplace" rows are its Laplace-architecture Dirac mixtures (our method ``ttr``). Its
figures were measured by the paper's own protocol on its own hardware: a Dirac mixture of N atoms
cannot be closer than about 1.25*sigma/N to a Gaussian in W1 (0.020 at N = 32, sigma = 0.5), yet
the Laplace rows lie below that floor, so they cannot be W1 between the full mixture and the
truth. Our tables always state our protocol next to them. Pure data, no imports beyond the stdlib.
"""
from __future__ import annotations

CITATION = ('"Sensitivity Analysis of the Laser Power Control System to Measurement Noise in SLS 3D '
            'Printers", Table 1 / Fig. 8')

# core, size_or_samples, w1_mean, w1_std, noise, runtime_ms_mean, runtime_ms_std
# (copied from the paper's Table 1; /work/shared/reference/paper_table1.csv)
_TABLE1_CSV = """\
laplace,4,0.02830,0.00024,gaussian,3.974,0.062
laplace,16,0.00605,0.00048,gaussian,14.342,0.081
laplace,32,0.00580,0.00055,gaussian,29.509,0.135
laplace,64,0.00514,0.00050,gaussian,164.398,0.741
laplace,128,0.00490,0.00043,gaussian,605.530,3.266
mc,256,0.03673,0.01014,gaussian,15.358,4.687
mc,512,0.02904,0.00934,gaussian,28.859,3.490
mc,1152,0.02032,0.00747,gaussian,53.645,4.023
mc,2048,0.01427,0.00482,gaussian,85.686,4.886
mc,4096,0.01164,0.00524,gaussian,157.080,5.790
mc,8192,0.00732,0.00313,gaussian,293.571,4.891
mc,16000,0.00544,0.00200,gaussian,554.747,3.765
mc,32000,0.00378,0.00138,gaussian,1089.929,5.339
laplace,4,0.01069,0.00070,uniform,3.946,0.067
laplace,16,0.00578,0.00071,uniform,14.604,0.092
laplace,32,0.00637,0.00076,uniform,28.722,0.117
laplace,64,0.00651,0.00083,uniform,159.782,0.748
laplace,128,0.00711,0.00074,uniform,587.920,4.121
mc,256,0.06340,0.02288,uniform,12.079,2.812
mc,512,0.04056,0.01762,uniform,21.329,3.884
mc,1152,0.02925,0.00969,uniform,45.912,3.291
mc,2048,0.02199,0.00954,uniform,76.898,4.226
mc,4096,0.01572,0.00634,uniform,140.268,2.313
mc,8192,0.01168,0.00549,uniform,271.253,2.542
mc,16000,0.00825,0.00427,uniform,523.482,2.837
mc,32000,0.00524,0.00177,uniform,1040.454,3.950
"""


def _parse():
    rows = []
    for line in _TABLE1_CSV.strip().splitlines():
        core, n, w1m, w1s, noise, tm, ts = line.split(",")
        rows.append({"core": core, "size_or_samples": int(n), "w1_mean": float(w1m), "w1_std": float(w1s),
                     "noise": noise, "runtime_ms_mean": float(tm), "runtime_ms_std": float(ts)})
    return rows


TABLE1 = _parse()
NOISES = ("gaussian", "uniform")

# The paper's own reading of Table 1: the Laplace row that matches MC and the MC row needed to beat it.
PAPER_EQUAL_ACCURACY = {
    "gaussian": {"laplace_size": 32, "laplace_w1": 0.0058, "laplace_ms": 29.5, "mc_samples": 16000, "mc_ms": 554.7},
    "uniform": {"laplace_size": 16, "laplace_w1": 0.0058, "laplace_ms": 14.6, "mc_samples": 32000, "mc_ms": 1040.5},
}
PAPER_SPEEDUP_TEXT = '"17-19x and 71x faster at the same accuracy"'

# Statistics over iterations reported by the paper (its MC, 10^6 runs x 200 iterations); the
# kurtosis labels in the paper are swapped (it prints 3.0 for uniform, 1.84 for Gaussian).
PAPER_FACTS = {
    "setpoint_c": 167.5,
    "iterations": 200,
    "nominal_error_start_c": 2.5,
    "nominal_error_below_0p1_by_iteration": 150,
    "power_limit_w": 2.3,
    "steady_power_w": 2.0,
    "error_std_c": {"gaussian": 0.5, "uniform": 0.9},
    "error_kurtosis_pearson": {"gaussian": 3.0, "uniform": 1.84},
    "power_std_w": {"gaussian": 0.054, "uniform": 0.094},
    "power_std_range_w": {"gaussian": (0.04, 0.08)},
    "power_std_uniform_over_gaussian": (1.6, 1.8),
    "noise": {"gaussian": "N(0, 0.5^2) degC", "uniform": "U[-1.5, 1.5] degC"},
}


def table1(noise: str, core: str | None = None) -> list[dict]:
    """The paper's Table 1 rows for one noise ('gaussian' or 'uniform'), optionally one core
    ('laplace' or 'mc')."""
    if noise not in NOISES:
        raise ValueError(f"the paper's Table 1 has noises {NOISES}, not {noise!r}")
    return [dict(r) for r in TABLE1 if r["noise"] == noise and (core is None or r["core"] == core)]


def lookup(noise: str, core: str, n: int) -> dict | None:
    """The paper's row for (noise, core, size/samples), or None when the paper has no such row."""
    for r in TABLE1:
        if r["noise"] == noise and r["core"] == core and r["size_or_samples"] == n:
            return dict(r)
    return None
