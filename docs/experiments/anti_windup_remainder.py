"""Which law of the anti-windup excess's remainder the t(5) loop needs (issue #11, item 5): an
experiment, not part of the product (run: `python docs/experiments/anti_windup_remainder.py`, ~1 min).

The exact method linearises the PID's excess X = u - clip(u, 0, 2.3) of u = c + a_j Z_j + R (Z_j
the tick's heavy-tailed noise, R the rest of u) as E X + kappa Z_j + beta R + rho, rho an
independent Gaussian, and its power is then ~8.5 sampling errors off Monte Carlo at k = 140
(tests/test_core_families.py). These Monte Carlo emulations run the loop on samples with the
excess replaced by that linearisation, rho given one of several laws, against an independent MC of
the true loop: the law that a fix has to give the remainder, measured before building it. The
emulation's loop is written out here because it changes the excess inside the PID's step; it is an
experiment on the linearisation, not a second model of the loop.

Measured (session 15, 4e5 samples per side, seeds 321 / 777, W1 over the two MCs' sampling error,
k = 100 / 120 / 140): the true loop with another seed 1.12 / 1.09 / 0.80; an independent Gaussian
remainder (today's method) 2.49 / 4.43 / 5.20; the remainder's own marginal law, independent, 5.41 /
6.37 / 7.29; E[rho | Z_j] plus an independent Gaussian rest 1.15 / 1.20 / 1.05, and with each tick's
remainder folded back into an independent Gaussian after L ticks: L = 10 1.66 / 2.96 / 3.71 (k = 199
4.42), L = 20 1.33 / 1.90 / 1.89 (2.89), L = 30 1.15 / 1.48 / 1.15 (1.75), L = 40 1.14 / - / 0.95 (1.09).

The exact method has done the "conditional" variant since session 16 (``core.clip._TailRemainders``:
E[rho | Z_j] as a derived source of Z_j, node by node; the 48 latest such groups of a law joint):
1.65 / 1.65 / 1.23 at k = 100 / 120 / 140 (README "exact").
"""
import numpy as np
from scipy import special

from sls_uq_monitor import analysis
from sls_uq_monitor.bench_families import _sampling_error, _w1_equal_size, families

M = 400_000
K = 140


def _excess_given_z(y, sr, lo, hi):
    """E[X | Z_j] for u = y + N(0, sr^2): E(u - hi)_+ - E(lo - u)_+."""
    def ex(d):     # E (d + sr N)_+
        q = -d / sr
        return sr * (np.exp(-0.5 * q * q) / np.sqrt(2 * np.pi) - q * 0.5 * special.erfc(q / np.sqrt(2)))
    return ex(y - hi) - ex(lo - y)


def _emulated_power(noise, remainder, decouple=None, seed=5):
    """Power samples of the paper-gaussian loop with the excess linearised per tick (kappa, beta
    by regression on the samples, as the split computes them by quadrature) and remainder rho:
    "gauss" an independent Gaussian of rho's variance (today's method); "marginal" rho's own
    law, independent (the samples' (Z_j, R) permuted); "conditional" E[rho | Z_j] (R Gaussian)
    plus an independent Gaussian for the rest of its variance. ``decouple`` = L: at tick k + L
    rho_k's contribution (its response through the linearised loop) is swapped for that of an
    independent Gaussian of its variance -- what folding an old group back into its linear +
    Gaussian form would do."""
    sc = analysis.load_scenario("paper-gaussian")
    model, cfg = sc.control_model(), sc.pid
    rng = np.random.default_rng(seed)
    n, m = noise.shape
    g_aw = cfg.dt / (cfg.ki * cfg.effective_tracking_time)
    aj = -(cfg.kp + cfg.ki * cfg.dt + cfg.kd / cfg.dt)       # d u / d (this tick's noise)
    x, integral, prev = np.full(m, model.x0), np.zeros(m), None
    pending = []        # [tick due, swap amount, response state (x, integral, previous error)]
    power = np.empty_like(noise)
    for k in range(n):
        for p in [p for p in pending if p[0] == k]:
            dx, di, de = p[2]
            x, integral, prev = x + p[1] * dx, integral + p[1] * di, prev + p[1] * de
        pending = [p for p in pending if p[0] > k]
        err = cfg.setpoint - (model.output(x) + noise[k])
        integral = integral + err * cfg.dt
        der = 0.0 if prev is None else (err - prev) / cfg.dt
        u = cfg.kp * err + cfg.ki * integral + cfg.kd * der
        X = u - np.clip(u, cfg.p_min, cfg.p_max)
        beta = 0.0
        if np.mean(X != 0.0) > 1e-5:
            z = noise[k] - noise[k].mean()
            r = u - u.mean() - aj * z
            kappa, beta = (X @ z) / (z @ z), (X @ r) / (r @ r)
            lin = X.mean() + kappa * z + beta * r
            rho = X - lin
            if remainder == "gauss":
                rho = rng.standard_normal(m) * rho.std()
            elif remainder == "marginal":
                rho = rho[rng.permutation(m)]
            else:
                mz = _excess_given_z(u.mean() + aj * z, np.sqrt(r @ r / m), cfg.p_min, cfg.p_max)
                mz = mz - mz.mean() - ((mz @ z) / (z @ z)) * z
                rho = mz + rng.standard_normal(m) * np.sqrt(max(rho.var() - mz.var(), 0.0))
            X = lin + rho
            if decouple is not None:    # a unit of rho: power -1, integral -g_aw this tick
                swap = rng.standard_normal(m) * rho.std() - rho
                pending.append([k + decouple, swap, (-model.b, -g_aw, 0.0), True])
        power[k] = u - X
        integral = integral - X * g_aw
        for p in pending:       # the responses through this tick's linearised map
            if p[3]:            # (registered this tick: its state is already after it)
                p[3] = False
                continue
            dx, di, de = p[2]
            e = -dx
            di = di + e * cfg.dt
            du = cfg.kp * e + cfg.ki * di + cfg.kd * (e - de) / cfg.dt
            di = di - beta * du * g_aw
            p[2] = (model.a * dx + model.b * (1.0 - beta) * du, di, e)
        prev = err
        x = model.step(x, power[k])
    return power


def _ratio(a, b):
    """W1 between two independent samples over its sampling error."""
    return _w1_equal_size(a, b) / np.hypot(_sampling_error(a), _sampling_error(b))


def main():
    sc = analysis.load_scenario("paper-gaussian")
    dist = families()["t(5)"]
    true = analysis.simulate(sc, analysis.sample_noise(sc, M, seed=321, noise=dist, iterations=K + 1))[1][K]
    noise = analysis.sample_noise(sc, M, seed=777, noise=dist, iterations=K + 1)
    for label, kw in (("independent Gaussian (the exact method today)", {"remainder": "gauss"}),
                      ("its own marginal law, independent", {"remainder": "marginal"}),
                      ("E[rho | Z_j] + Gaussian rest, folded after 30 ticks",
                       {"remainder": "conditional", "decouple": 30})):
        ratio = _ratio(true, _emulated_power(noise, **kw)[K])
        print(f"t(5) power, k = {K}, remainder {label}: W1 / sampling error {ratio:.2f}", flush=True)


if __name__ == "__main__":
    main()
