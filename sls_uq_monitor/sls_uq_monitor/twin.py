"""The distributional twin of the live loop: the control model + PID on the core's uncertain values.

``DistributionalTwin(scenario)`` starts from the scenario's initial state (plant state ``x0``,
fresh PID memory). ``advance()`` runs ONE closed-loop tick with ``analysis.loop_step`` -- the same
function the live nodes' models and the offline Monte Carlo run -- on a new, independent
measurement-noise source: the scenario's per-frame error eps_t (``scenario.noise``) plus, if the
camera's ``pixel_noise_std`` > 0, the ROI average of the independent per-pixel noise, an extra
N(0, pixel_noise_std^2 / n_roi) source. It returns the tick's tracking error E_k and laser power
P_k as uncertain values; ``evaluate`` turns them into distributions with the chosen method
(``exact`` default, ``ttr``, ``mc``).

Bounded cost (a tick's cost must not grow with the run's length)
-----------------------------------------------------------------
The closed loop is stable (spectral radius 0.97 per tick for the paper's scenario), so the weight
of an old noise draw in today's state decays geometrically. Every ``merge_every`` ticks the twin
keeps the newest ``window`` noise sources exactly and replaces everything older -- old noise
sources, the clip linearisation's residual and phantom sources, and the aggregates of the previous
merge -- by a few new independent aggregate sources:

* the state's merged part is a vector T = A Z over the merged sources (at most 3 state values:
  plant state, PID integral, previous error). It is split into its Gaussian part (Gaussian noise
  and residual sources) and its non-Gaussian part; each part T_g / T_n is written via an SVD
  A = U S W^T as  U S G  with G = W^T Z uncorrelated standardised combinations;
* the Gaussian part is replaced by independent standard normals: **exact** (same joint law);
* each non-Gaussian component G_i is replaced by an independent aggregate with the same mean,
  variance, skewness and excess kurtosis (``aggregate_components``: normal + uniform for
  negative excess kurtosis, normal + Laplace for positive, normal + gamma when skewed), so the
  covariance of the state is exact and the components' cumulants match up to order 4;
* **error bound** (W1, rigorous): with the independent coupling of T_n and its replacement T_n',
  E|T_nj - T_nj'| <= sqrt(2 Var T_nj). For a later output y = c + w . T + (rest),
  W1(y, y') <= sum_j |w_j| sqrt(2 Var T_nj). The twin tracks this automatically: the merge adds
  one zero-variance *phantom* source per state value (coefficient 1 in that value, error unit
  sqrt(2 Var T_nj)); the loop propagates the phantom's coefficient exactly like the state, so
  ``truncation_bound(y)`` = sum over the twin's phantoms of |coefficient| * error unit is the
  bound for y at any later tick (phantoms of earlier merges are folded into the new ones by the
  triangle inequality). The approximation errors the core had attached to merged clip phantoms /
  residuals are carried the same way in separate phantoms (``approximation_carry``), so the core's
  own ``error_estimate`` of a result stays an upper estimate.
* With Gaussian noise the merge is exact (bound 0), so the default window is small there (16);
  otherwise it is 256 (bound ~5e-4 degC on the paper-uniform error).

Core capability added here (not in ``core``): merging sources into aggregates. It reads the
documented representation (``UncertainValue._c/_a/_o`` over ``sources.REGISTRY``) and rebuilds each
state value as one ``lincomb`` node of the core over the kept and aggregate source handles
(``affine.lincomb_single_sources``: the exact affine form, built in O(n) numpy), so the ``mc`` and
``ttr`` evaluators can still replay the (now bounded) expression graph. The zero-variance phantom
handles use the core's internal constructor (``affine._new``) and ``sources.PhantomSource``.

Memory: the twin releases (``core.affine.release_sources``) every registry source it created that
its state no longer uses, one merge after merging it away -- so the registry's live sources, and its
storage, stay bounded over an arbitrarily long run. Values returned by ``advance()`` stay evaluable
until the merge after next (at least ``merge_every`` ticks); evaluating an older one raises
``sources.ReleasedSourceError`` instead of giving a wrong distribution.

Pure Python, no ROS.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy import stats

from sls_pid_controller.pid import PidState

from . import analysis
from . import core as uq
from .core import forms as _forms
from .core import value as _value
from .core import sources as _sources
from .scenario import Scenario

#: The twin's own defaults for the core's evaluation options (where the method has the option):
#: never the (slow) Monte Carlo fallback online -- the exact estimate is reported instead -- and
#: fewer Monte Carlo samples per tick than an offline evaluation.
ONLINE_DEFAULTS = {"fallback": None, "samples": 10_000}
_GAUSS_KINDS = (_sources.KIND_CODES["norm"], _sources.KIND_CODES["residual"])
DEFAULT_WINDOW_GAUSSIAN = 16
DEFAULT_WINDOW = 256
DEFAULT_MERGE_EVERY = 64


class TwinError(ValueError):
    """The scenario cannot be handled by the twin; ``parameter`` names the culprit."""

    def __init__(self, parameter: str, message: str):
        super().__init__(message)
        self.parameter = parameter


def roi_pixel_count() -> int:
    from sls_pid_controller.measurement import default_roi
    return int(np.count_nonzero(default_roi()))


# Frozen pieces shared by all merges (a new frozen scipy distribution per aggregate would fill the
# core's source caches with identical copies).
_STD_NORMAL = stats.norm(0.0, 1.0)
_STD_UNIFORM = stats.uniform(-math.sqrt(3.0), 2 * math.sqrt(3.0))
_STD_LAPLACE = stats.laplace(0.0, 1.0 / math.sqrt(2.0))
_MEAN_STD: dict = {}


def _mean_std(dist):
    """(mean, std) of a frozen piece, computed once per shared piece."""
    hit = _MEAN_STD.get(id(dist))
    if hit is not None and hit[0] is dist:
        return hit[1], hit[2]
    m, s = float(dist.mean()), float(dist.std())
    if dist is _STD_NORMAL or dist is _STD_UNIFORM or dist is _STD_LAPLACE:
        _MEAN_STD[id(dist)] = (dist, m, s)
    return m, s


def aggregate_components(k3: float, k4: float):
    """Independent pieces [(coef, frozen dist)]: sum_i coef_i (D_i - E D_i) / std D_i has mean 0, variance 1,
    third cumulant ``k3`` and fourth cumulant ``k4`` (as far as feasible, see module docstring)."""
    eps = 1e-12
    if abs(k3) <= eps and abs(k4) <= eps:
        return [(1.0, _STD_NORMAL)]
    if abs(k3) <= eps:
        if k4 < 0:   # uniform (standardised: excess kurtosis -1.2)
            beta = min(1.0, (-k4 / 1.2) ** 0.25)
            piece = _STD_UNIFORM
        else:        # Laplace (standardised: excess kurtosis 3)
            beta = min(1.0, (k4 / 3.0) ** 0.25)
            piece = _STD_LAPLACE
    else:            # gamma, standardised: skewness 2/sqrt(a), excess kurtosis 6/a
        if k4 > 0 and 1.5 * k3 * k3 / k4 <= 1.0:
            beta = math.sqrt(1.5 * k3 * k3 / k4)
        else:
            beta = 1.0
        a = 4.0 * beta ** 6 / (k3 * k3)
        out = [(math.copysign(beta, k3), stats.gamma(a))]   # standardised by the caller
        if beta < 1.0:
            out.append((math.sqrt(1.0 - beta * beta), _STD_NORMAL))
        return out
    out = [(beta, piece)]
    if beta < 1.0:
        out.append((math.sqrt(1.0 - beta * beta), _STD_NORMAL))
    return out


def _phantom(err_unit: float, what: str):
    """A zero-variance source carrying ``err_unit`` of W1 error per unit coefficient.

    Uses the core's representation directly (no public constructor exists): returns the
    block-aligned coefficient vector (coefficient 1 on the new ``PhantomSource``), its offset and
    the source id. Phantoms enter only affine forms (``_with_terms``), never the expression graph,
    so the ``mc``/``ttr`` evaluators do not see them (as for the core's own clip phantoms)."""
    src = _sources.PhantomSource(err_unit, what)
    sid = _sources.REGISTRY.add(src)
    coef, o = _forms._append_source(_forms._EMPTY, 0, sid, 1.0)
    return coef, o, sid


def _with_terms(value, extra):
    """``value`` with the (coefficient vector, offset) pairs ``extra`` added to its affine form;
    same expression-graph node (the added sources have zero variance)."""
    a, o = value._a, value._o
    for ea, eo in extra:
        a, o = _forms._lin2(a, o, 1.0, ea, eo, 1.0)
    return _value._new(value._c, a, o, value._op, value._args)


def _node(c, op, p, q):
    """A graph node with an empty affine form (the shared ``h - mu`` of a kept source, whose form
    only ``_rebuild``'s coefficients carry); ``affine._new`` inlined."""
    r = _NEW_OBJ(_UV)
    r._c = c
    r._a = _EMPTY
    r._o = 0
    r._op = op
    r._p = p
    r._q = q
    return r


_UV = _value.UncertainValue
_NEW_OBJ = object.__new__
_EMPTY = _forms._EMPTY


@dataclass
class _Parts:
    """What a merge rebuilds the state values from: single-source handles (kept noise sources as
    ``h - mu``, then the fresh aggregates), their source ids and coefficients on them, and for
    the kept ones the source's sigma (a state value's coefficient a on source i becomes weight
    a / sigma_i on the standardised handle)."""
    handles: tuple
    ids: np.ndarray
    unit: np.ndarray
    kept_sigma: np.ndarray
    term_coefs: np.ndarray   # (number of aggregate handles, number of state values)
    consts: np.ndarray       # the handles' constants


def _rebuild(v, parts: _Parts, j):
    """State value ``v`` rebuilt as  const + sum_kept (h - mu) * a / sigma + sum_terms handle * coef,
    one ``lincomb`` node of the core (an exact affine form; the ``mc``/``ttr`` evaluators fold it
    term by term)."""
    a, o, n = v._a, v._o, v._a.shape[0]
    nk = parts.kept_sigma.shape[0]
    idx = parts.ids[:nk] - o
    inside = (idx >= 0) & (idx < n)
    w = np.zeros(parts.ids.shape[0])
    w[:nk][inside] = a[idx[inside]] / parts.kept_sigma[inside]
    if parts.term_coefs.size:
        w[nk:] = parts.term_coefs[:, j]
    return _value.lincomb_single_sources(float(v._c), parts.handles, w, parts.ids, parts.unit,
                                          parts.consts)


@dataclass
class TickValues:
    tick: int
    error: object   # UncertainValue (or float without noise)
    power: object


class DistributionalTwin:
    """See the module docstring."""

    def __init__(self, scenario: Scenario, method: str = "exact", window: int = 0,
                 merge_every: int = DEFAULT_MERGE_EVERY, **options):
        """``options``: the core's evaluation options (``core.evaluate`` keywords, e.g. size,
        samples, seed, tolerance); those of other methods are ignored, defaults are the core's
        except ``ONLINE_DEFAULTS``. With ``mc``, tick k uses seed ``seed + k``."""
        if method not in uq.METHODS:
            raise TwinError("method", f"method must be one of {uq.METHODS} (got {method!r})")
        try:
            self.options = uq.options_for(method, **{**ONLINE_DEFAULTS, **options})
        except (TypeError, ValueError) as exc:
            bad = next((k for k in options if k in str(exc)), "method")
            raise TwinError(bad, str(exc)) from exc
        if scenario.camera.quantization > 0:
            raise TwinError("quantization", "the twin cannot model the camera's output quantisation "
                            f"({scenario.camera.quantization} degC): set thermal_camera 'quantization' to 0")
        if merge_every < 1:
            raise TwinError("merge_every", f"merge_every must be >= 1 (got {merge_every})")
        self.scenario = scenario
        self.model = scenario.control_model()
        self.pid = scenario.pid
        self.method = method
        self.noise = scenario.noise
        self.pixel_std = scenario.camera.pixel_noise_std / math.sqrt(roi_pixel_count()) \
            if scenario.camera.pixel_noise_std > 0 else 0.0
        self.pixel = stats.norm(0.0, self.pixel_std) if self.pixel_std > 0 else None
        gaussian = (self.noise is None or getattr(self.noise.dist, "name", "") == "norm")
        self.window = int(window) if window else (DEFAULT_WINDOW_GAUSSIAN if gaussian else DEFAULT_WINDOW)
        if self.window < 1:
            raise TwinError("window", f"window must be >= 1 (got {window})")
        self.merge_every = int(merge_every)
        if self.noise is not None:   # validate once: the core needs finite mean and variance
            try:
                probe = uq.source(self.noise)
            except (ValueError, TypeError) as exc:
                raise TwinError("noise", f"the measurement noise cannot be propagated: {exc}") from exc
            _forms.release_sources(probe._o + np.flatnonzero(probe._a))
        self.reset()

    # ------------------------------------------------------------------------------------------
    def reset(self):
        self.tick = 0                 # ticks advanced so far (the next advance is tick `self.tick`)
        self.x = self.model.x0
        self.state = PidState()
        self._noise_ids: list[int] = []        # exact noise sources, oldest first
        self._handles: dict[int, object] = {}  # source id -> its uncertain value (mu + sigma Z)
        self._kept_info: dict[int, tuple] = {}  # source id -> (h - mu node, coefficient, sigma)
        self._trunc_ids: set[int] = set()      # phantoms carrying the truncation bound
        self._carry_ids: set[int] = set()      # phantoms carrying merged approximation errors
        self._prev_trunc_ids: set[int] = set()  # ... of the merge before
        self._prev_carry_ids: set[int] = set()
        self._owned: list[int] = []            # registry ids created by this twin, not yet released
        self._to_release: list[int] = []       # ids merged away at the latest merge (see _merge)
        self.merges = 0

    def advance(self, merge: bool = True, bad_frame: bool = False) -> TickValues:
        """One closed-loop tick on a new noise source; returns the tick's (error, power).

        ``bad_frame=True`` mirrors what the controller does with a frame it cannot use: it
        commands ``safe_power`` and leaves its PID memory untouched, so the twin advances the plant
        on that constant power and keeps its PID state; the returned error is still the error a
        good frame would have shown (setpoint minus the noisy measurement), the power the constant.

        Then merges old sources when due (every ``merge_every`` ticks). ``merge=False`` leaves a
        due merge to :meth:`merge_if_due`, so an online user can publish the tick's distributions
        first and do the merge (~1 ms) off the latency path; the next ``advance`` merges anyway
        if it was not done, so the state stays bounded."""
        self.merge_if_due()   # one left over by advance(merge=False)
        noise = 0.0
        reg = _sources.REGISTRY
        n0 = reg.n
        for dist in (self.noise, self.pixel):
            if dist is not None:
                v = uq.source(dist)
                sid = v._o + int(np.flatnonzero(v._a)[0])
                self._noise_ids.append(sid)
                self._handles[sid] = v
                noise = noise + v
        if bad_frame:
            error = self.pid.setpoint - (self.model.output(self.x) + noise)
            power = self.scenario.safe_power
            self.x = self.model.step(self.x, power)
        else:
            self.x, self.state, error, power = analysis.loop_step(self.model, self.pid, self.x, self.state,
                                                                  noise)
        self._owned.extend(range(n0, reg.n))
        out = TickValues(self.tick, error, power)
        self.tick += 1
        if merge:
            self.merge_if_due()
        return out

    def _merge_due(self) -> bool:
        per_tick = (self.noise is not None) + (self.pixel is not None)
        return bool(per_tick) and len(self._noise_ids) >= (self.window + self.merge_every) * per_tick

    def merge_if_due(self) -> bool:
        """Merge old sources if ``merge_every`` ticks have passed since the last merge (see the
        module docstring). Returns whether it merged."""
        if not self._merge_due():
            return False
        per_tick = (self.noise is not None) + (self.pixel is not None)
        self._merge(len(self._noise_ids) - self.window * per_tick)
        return True

    def evaluate(self, value):
        """The distribution of a tick's value with the twin's method and options (a seeded
        method's seed advances with the tick)."""
        return uq.evaluate(value, self.method, **self.options.reseeded(self.tick).params())

    # ------------------------------------------------------------------------------------------
    def state_values(self):
        return [v for v in (self.x, self.state.integral, self.state.prev_error) if uq.is_uncertain(v)]

    def tracked_sources(self) -> int:
        """Number of sources with a non-zero coefficient in the twin's state (bounded)."""
        vals = self.state_values()
        if not vals:
            return 0
        if all(v._o == vals[0]._o and v._a.shape == vals[0]._a.shape for v in vals):   # usual layout
            used = vals[0]._a != 0.0
            for v in vals[1:]:
                used |= v._a != 0.0
            return int(np.count_nonzero(used))
        return int(np.unique(np.concatenate([v._o + np.flatnonzero(v._a) for v in vals])).size)

    def coefficient_span(self) -> int:
        """Length of the state's coefficient vectors (what a tick's arithmetic costs)."""
        vals = self.state_values()
        if not vals:
            return 0
        lo = min(v._o for v in vals)
        hi = max(v._o + v._a.shape[0] for v in vals)
        return hi - lo

    def truncation_bound(self, value) -> float:
        """W1 bound on ``value``'s distribution from the merges so far (module docstring)."""
        if not uq.is_uncertain(value):
            return 0.0
        # a value computed just before the latest merge carries the previous merge's phantoms
        return self._phantom_sum(value, self._trunc_ids | self._prev_trunc_ids)

    def approximation_carry(self, value) -> float:
        if not uq.is_uncertain(value):
            return 0.0
        return self._phantom_sum(value, self._carry_ids | self._prev_carry_ids)

    @staticmethod
    def _phantom_sum(value, ids) -> float:
        a, o = value._a, value._o
        total = 0.0
        for sid in ids:
            i = sid - o
            if 0 <= i < a.shape[0]:
                total += abs(float(a[i])) * float(_sources.REGISTRY.err[sid])
        return total

    # ------------------------------------------------------------------------------------------
    def _merge(self, n_old_noise: int):
        """Keep the newest noise sources exactly; aggregate everything else (module docstring)."""
        reg = _sources.REGISTRY
        n0 = reg.n
        slots = [("x", self.x), ("integral", self.state.integral), ("prev_error", self.state.prev_error)]
        live = [(name, v) for name, v in slots if uq.is_uncertain(v)]
        if not live:
            return
        keep = self._noise_ids[n_old_noise:]
        dropped = self._noise_ids[:n_old_noise]
        keep_set = set(keep)
        lo = min(v._o for _, v in live)
        hi = max(v._o + v._a.shape[0] for _, v in live)
        A = np.zeros((len(live), hi - lo))
        for j, (_, v) in enumerate(live):
            A[j, v._o - lo:v._o - lo + v._a.shape[0]] = v._a
        ids = np.arange(lo, hi)
        kept_mask = np.isin(ids, np.fromiter(keep_set, dtype=np.int64, count=len(keep_set)))
        merged = (~kept_mask) & np.any(A != 0.0, axis=0)
        m_ids = ids[merged]
        Am = A[:, merged]
        var = reg.var[m_ids]
        err = reg.err[m_ids]
        kinds = reg.kind[m_ids]
        real = var > 0
        gauss = real & np.isin(kinds, _GAUSS_KINDS)
        nongauss = real & ~gauss
        # merged approximation errors (clip phantoms / residuals) and earlier bounds, per value
        # (column sums in column order: np.add.accumulate is a sequential scan)
        in_trunc = np.isin(m_ids, np.fromiter(self._trunc_ids, dtype=np.int64, count=len(self._trunc_ids)))
        trunc_prev = np.zeros(len(live))
        carry = np.zeros(len(live))
        for out, mask in ((trunc_prev, in_trunc), (carry, ~in_trunc & (err > 0))):
            if mask.any():
                out += np.add.accumulate(np.abs(Am[:, mask]) * err[mask], axis=1)[:, -1]
        # new representation of the merged part: c_j + sum terms over fresh sources
        terms: list[tuple[np.ndarray, object]] = []   # (coefficient per value, source handle)
        for part in (gauss, nongauss):
            if not part.any():
                continue
            Ap = Am[:, part] * np.sqrt(var[part])
            U, S, Wt = np.linalg.svd(Ap, full_matrices=False)
            rank = int(np.sum(S > 1e-14 * max(S[0], 1e-300)))
            for i in range(rank):
                w = Wt[i]
                coefs = U[:, i] * S[i]
                if part is gauss:
                    terms.append((coefs, uq.source(_STD_NORMAL, name="twin aggregate")))
                    continue
                pk = m_ids[part]
                k3 = float(np.sum(w ** 3 * reg.k3[pk]))
                k4 = float(np.sum(w ** 4 * reg.k4[pk]))
                for c, dist in aggregate_components(k3, k4):
                    src = uq.source(dist, name="twin aggregate")
                    mu, sd = _mean_std(dist)
                    # standardised piece Z = (src - mu) / sd, scaled by c
                    terms.append((coefs * (c / sd), src - mu))
        trunc = trunc_prev.copy()
        if nongauss.any():
            Ap = Am[:, nongauss]
            trunc += np.sqrt(2.0 * (Ap * Ap) @ var[nongauss])
        new_vals = []
        new_trunc, new_carry = set(), set()
        phantoms = []
        for j in range(len(live)):
            for amount, target, what in ((trunc[j], new_trunc, "twin truncation bound"),
                                         (carry[j], new_carry, "twin carried approximation")):
                if amount > 0:
                    coef, o, sid = _phantom(float(amount), what)
                    target.add(sid)
                    phantoms.append((j, (coef, o)))
        handles, ids, unit, sigma = [], [], [], []
        info = self._kept_info
        for sid in keep:
            kept = info.get(sid)
            if kept is None:   # first merge that keeps this source
                h = self._handles[sid]
                src = reg.sources[sid]
                # h - mu, shared by the state values (the core's "addc" node)
                kept = info[sid] = (_node(h._c - src.mu, "addc", h, -src.mu), float(h._a[sid - h._o]),
                                    src.sigma)
            handles.append(kept[0])
            unit.append(kept[1])
            sigma.append(kept[2])
        ids.extend(keep)
        for coefs, handle in terms:
            k = int(np.flatnonzero(handle._a)[0])
            handles.append(handle)
            ids.append(handle._o + k)
            unit.append(float(handle._a[k]))
        parts = _Parts(tuple(handles), np.array(ids, dtype=np.int64), np.array(unit),
                       np.array(sigma), np.array([c for c, _ in terms]).reshape(len(terms), len(live)),
                       np.array([h._c for h in handles]))
        for j, (name, v) in enumerate(live):
            acc = _rebuild(v, parts, j)
            extra = [ph for jj, ph in phantoms if jj == j]
            if extra and uq.is_uncertain(acc):
                acc = _with_terms(acc, extra)
            new_vals.append((name, acc))
        for name, val in new_vals:
            if name == "x":
                self.x = val
            elif name == "integral":
                self.state = PidState(integral=val, prev_error=self.state.prev_error)
            else:
                self.state = PidState(integral=self.state.integral, prev_error=val)
        # release what was merged away: the dropped noise handles now, the registry slots of
        # everything this twin created that the new state no longer uses one merge later (values
        # returned by advance() before the previous merge are then no longer evaluable)
        for sid in dropped:
            self._handles.pop(sid, None)
            info.pop(sid, None)
        _forms.release_sources(self._to_release)
        self._to_release = [sid for sid in self._owned if sid not in keep_set]
        self._owned = list(keep) + list(range(n0, reg.n))
        self._noise_ids = list(keep)
        self._prev_trunc_ids, self._prev_carry_ids = self._trunc_ids, self._carry_ids
        self._trunc_ids = new_trunc
        self._carry_ids = new_carry
        self.merges += 1
