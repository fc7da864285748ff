"""Discover missing physics: fit the nominal model, locate where it misses, rank the candidate
effects of :mod:`kneeid.effects`, model the best, and accept only what held-out tests support.

Pipeline (:func:`diagnose`; ``kneeid diagnose FILE --out DIR``):

1. **Nominal fit** -- the thesis model (with the thesis orifice model the vessel tests follow,
   :func:`kneeid.compare.select_flow_model`) plus sensor offsets (a nuisance of every model), fitted
   by :class:`kneeid.fit.SparseLM` to the training tests (multiple shooting, 1 s windows),
   from the free-rod tests' friction map and from the prior values; the better fit is kept.
2. **Mismatch** -- whole-test simulations; residuals in sliding windows scored against the
   noise level estimated from the data (:func:`kneeid.fit.noise_level`); each located window
   labelled with its operating regime (:func:`regime`).
3. **Ranking** -- one circuit carries every candidate. The Gauss-Newton score of each
   candidate is computed in a single pass: Jacobian at the candidates' probe magnitudes,
   residuals of the nominal fit, and the Schur complement over the low-dimensional nominal
   parameters (friction, dead volumes, sensor offsets) and window states -- what re-fitting
   them absorbs is not credited; the valve tables are held, since a free entry per visited
   command absorbs any valve effect to first order:
   s^T S^-1 s, the score (Lagrange-multiplier) statistic, approximately chi-square with k
   degrees of freedom at the null.
4. **Modelling** -- the top candidates, and the best-scored rival of the first (one acting
   in a regime it acts in, :func:`fitted_candidates`), are fitted alone (and the best two
   accepted together), the nominal parameters re-estimated with them: warm started from the
   nominal fit (along a profile of the magnitude, :func:`profile_start`) and, for each one
   alone, also from the nominal fit's start and the prior values (:func:`cold_start`); the
   better fit is kept.
   A nominal control fit runs the same iterations without any candidate.
5. **Acceptance** -- quasi-likelihood ratio tests at level ``alpha`` on the training
   windows and on the held-out tests' windows (every parameter fixed, only the windows'
   initial states re-estimated): 2 (L_nominal - L_candidate) / phi >= chi2_k(1 - alpha), with the
   over-dispersion phi the nominal loss per residual (McCullagh and Nelder 1989, sec 9.2).
   L_nominal is the better of the control fit and the nominal model re-fitted from the
   candidate's fit (the candidate at its null, its Gauss-Newton projection onto the nuisance
   parameters handed to them, :func:`null_refit`): the nominal model's best known point, so a
   gain carried by the re-estimated nuisance parameters (or by the candidate's extra
   iterations) is not credited to the effect. On the held-out and left-out tests the null is
   the best-predicting of the nominal fits the fitted tests cannot tell from that point (train
   LR below the 1-df critical value). Residuals within a window are autocorrelated
   (a misfit is a smooth curve), so each LR is divided by the long-run variance factor of the
   comparison (:func:`correlation_factor`, at least 1).
   Both must pass, the cross-validated LR also without its most influential fitted test
   (:func:`_without_largest`), the fitted magnitude must be one the data resolve, and the data
   must pin it away from its null with the nominal parameters free (the marginal Wald test,
   :func:`_wald_test`). When nothing passes the conclusion is ``none``.

The report follows ``docs/spec/diagnosis-report.md`` (``report.json``), with ``report.md``
and figures beside it.
"""

import dataclasses
import json
import time
from pathlib import Path

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from .batch import measured
from .circuit import Circuit, thesis_circuit
from .effects import LIBRARY, SensorOffsets, make_effect
from .fit import (FIT_SETTINGS, HUBER, Parametrisation, SparseLM, _sigmas, _write_json, chunk_windows,
                  estimate_initial_states, make_windows, metrics, noise_level, simulate_tests)
from .recording import Recording
from .signals import cycles_used, moving_average

#: Nominal parameters re-estimated in every fit of the diagnosis (the thesis's identified
#: quantities; u_neutral is held: freeing it is the valve_null_offset candidate). The
#: cracking ratio a is held at its appendix I values. Freed, it fits a clean rig whose valve
#: follows ISO 6358 (a = 1, the thesis's ISO tables) to the noise (nominal loss 2 731 against
#: 349 300 held, kneeid's own rig 2 566 at that seed; the whole diagnosis of that rig then
#: concludes none, as it does on the clean hb2_null_a), but on two small-opening vessel tests
#: it absorbs a concealed 0.03 V valve null offset (nominal loss 955 against 2.8e5 held), and
#: on the held-back +4 mV offset scenario the nominal fit reached 2 425.0 (held: 9 482.5; the
#: offset's accepted fit 2 374.8): a shift of the command moves every column of the tables,
#: and a held column is what makes the shift visible (``experiments/foreign_rig.py``;
#: README, "Scripts"). That ISO rig is now fitted by its own form instead (the nominal fit
#: takes the thesis orifice model the vessel tests follow: loss 2 332.7, a held, session 48).
#: Table columns the chosen flow function does not read are not trained (Parametrisation).
#: The stroke places the end stops (a rig whose stops are harder than this model's, or whose
#: stroke is not the catalogue's, leaves x off wherever the piston rests on them).
NOMINAL_GROUPS = ("valve.A_eff", "valve.b", "valve.beta", "friction", "cylinder.dead_volumes", "cylinder.stroke",
                  "effects")
_PIN = 1e12
#: Most LM iterations of a held-out prediction (window states and the parameters its prior
#: frees); it stops where converged. (8 left a nominal control's prediction at 1 820.2 where it
#: converged at 1 813.3 in 13.)
HELDOUT_STEPS = 20
#: Start of a candidate's fit: its probe magnitude and its score estimate times these factors,
#: walked while the loss falls, each with the nuisance parameters re-fitted, magnitude held,
#: before the best is released (:func:`profile_start`).
PROFILE_FACTORS = (1.0, 2.0, 4.0, 8.0, 16.0, 32.0, 64.0)
#: Version of :func:`score_candidates` a kept ranking was made with (2: signed probes mirrored);
#: a ranking kept by another is scored again.
_SCORE_METHOD = 2
SIGNAL_UNITS = {"p_vessel": "Pa", "p_A": "Pa", "p_B": "Pa", "x": "m", "F": "N"}


# ----------------------------------------------------------------------------- split

def diagnosis_split(rec: Recording) -> tuple[list, list]:
    """Deterministic cross-validation split across tests: per configuration, tests sorted by
    kind and id, every third (from the second) held out; a configuration with two tests
    holds out one, with one test none."""
    by_conf = {}
    for tid, t in rec.tests.items():
        by_conf.setdefault(t.configuration, []).append(tid)
    train, held = [], []
    for ids in by_conf.values():
        ids = sorted(ids, key=lambda i: (rec.tests[i].kind, i))
        h = ids[1::3] if len(ids) >= 3 else ids[1:]
        held += h
        train += [i for i in ids if i not in h]
    return sorted(train), sorted(held)


# ----------------------------------------------------------------------------- regimes

def regime(test, sl: slice) -> str:
    """Operating regime of the samples ``sl`` of a test, from the measured signals: command
    step / small or large opening / choked or subsonic (valve), rest / velocity reversal /
    acceleration / deceleration / near a stroke end / mid-stroke / high or low pressure
    (piston)."""
    d = test.data
    t = d["t"][sl]
    tags = []
    if "u" in d:
        u = d["u"][sl]
        if np.ptp(u) > 0.05:
            tags.append("command step")
        tags.append("small opening" if np.median(np.abs(u - 5.0)) < 1.0 else "large opening")
        if "p_supply" in d:
            p_s = np.median(d["p_supply"][sl])
            p = d.get("p_vessel", d.get("p_A"))
            if p is not None:
                pm = np.median(p[sl])
                ratio = min(pm / p_s, 1.0e5 / pm) if pm > 0 else 1.0
                tags.append("choked" if ratio < 0.528 else "subsonic")
                if np.ptp(p[sl]) < 2e3 and np.ptp(u) <= 0.05:
                    tags.append("rest")
    if "x" in d and test.configuration in ("cylinder_free", "cylinder_driven"):
        x = d["x"][sl]
        if len(x) >= 5:
            v = np.gradient(moving_average(x, 5), t)
            a = np.gradient(moving_average(v, 5), t)
            vmax = np.max(np.abs(v))
            if vmax < 2e-3:
                tags.append("rest")
            else:
                big = np.abs(v) > 0.1 * vmax
                if np.any(np.diff(np.sign(v[big])) != 0):
                    tags.append("velocity reversal")
                va = np.mean(v * a)
                tags.append("acceleration" if va > 0 else "deceleration")
            tags.append("near a stroke end" if np.max(np.abs(x)) > 0.07 else "mid-stroke")
        if "p_A" in d:
            pg = 0.5 * (np.mean(d["p_A"][sl]) + np.mean(d.get("p_B", d["p_A"])[sl])) - 1.0e5
            tags.append("high pressure" if pg > 3e5 else "low pressure" if pg < 1.5e5 else "medium pressure")
    seen = []
    for tg in tags:
        if tg not in seen:
            seen.append(tg)
    return ", ".join(seen)


def locate_mismatch(rec: Recording, sims: dict, window_s: float = 0.25, threshold: float = 2.0,
                    max_windows: int = 30) -> list[dict]:
    """Windows where the residual is structured rather than noise: the RMS residual of a
    window (``window_s``, half-overlapping) over the signal's noise level (estimated from the
    measured data) above ``threshold``; the highest-scoring windows of every test and signal,
    with their regimes, best first."""
    out = []
    for tid, s in sims.items():
        test = rec.tests[tid]
        t = test.data["t"]
        fs = 1.0 / float(np.median(np.diff(t)))
        n = max(5, int(round(window_s * fs)))
        for name, y in measured(test).items():
            if name not in s:
                continue
            r = np.asarray(s[name]) - y
            sigma = max(noise_level(y), 1e-12)
            for start in range(0, max(1, len(t) - n + 1), n // 2):
                sl = slice(start, start + n)
                score = float(np.sqrt(np.mean(r[sl] ** 2)) / sigma)
                if score > threshold:
                    out.append({"test": tid, "signal": name, "t_start": float(t[sl][0]), "t_end": float(t[sl][-1]),
                                "regime": regime(test, sl), "score": score})
    out.sort(key=lambda m: -m["score"])
    # Keep at most three windows per test and signal, so one bad test does not fill the list.
    kept, count = [], {}
    for m in out:
        key = (m["test"], m["signal"])
        if count.get(key, 0) < 3:
            kept.append(m)
            count[key] = count.get(key, 0) + 1
        if len(kept) >= max_windows:
            break
    return kept


# ----------------------------------------------------------------------------- fitting helpers

@dataclasses.dataclass
class _Problem:
    """The all-candidates circuit, its parametrisation and the windows of a set of tests."""

    base: Circuit
    param: Parametrisation
    names: list
    effect_slices: dict  # effect name -> indices into theta


def _all_candidates(circuit: Circuit, names) -> Circuit:
    """The circuit with its sensor offsets (added at zero if absent) and the named candidates
    at their null."""
    old = {e.name: e for e in circuit.effects}
    effects = (old.get("sensor_offsets", SensorOffsets()),) + tuple(make_effect(n) for n in names)
    return eqx.tree_at(lambda c: c.effects, circuit, effects)


def _problem(circuit: Circuit, candidates) -> _Problem:
    base = _all_candidates(circuit, candidates)
    param = Parametrisation(base, NOMINAL_GROUPS)
    names = param.names()
    sl = {}
    for e in base.effects:
        sl[e.name] = np.asarray([i for i, n in enumerate(names) if n.startswith(f"effects.{e.name}.")], int)
    return _Problem(base, param, names, sl)


def _only(circuit: Circuit, names) -> Circuit:
    """The circuit with only the sensor offsets and the named effects (the others, at their
    null, are dropped: same model, cheaper to simulate)."""
    keep = tuple(e for e in circuit.effects if e.name == "sensor_offsets" or e.name in names)
    return eqx.tree_at(lambda c: c.effects, circuit, keep)


def _theta_at(prob: _Problem, values: dict) -> np.ndarray:
    """theta of the problem's base circuit with the named effects set to ``values``
    (effect name -> field -> value)."""
    c = prob.base
    effects = list(c.effects)
    for k, e in enumerate(effects):
        if e.name in values:
            effects[k] = type(e)(**{f: jnp.asarray(v, dtype=float) for f, v in {**e.values(), **values[e.name]}.items()})
    return np.array(prob.param.pack(eqx.tree_at(lambda cc: cc.effects, c, tuple(effects))))


class _Fitter:
    """SparseLM runs on one set of windows with chosen candidates free and the rest pinned."""

    def __init__(self, prob: _Problem, rec, ids, sigmas, window, window_states=True, pin_globals=False):
        self.prob = prob
        self.pin_globals = pin_globals
        self.batches = chunk_windows(make_windows(rec, ids, window, residual_rate=50.0), prob.base, FIT_SETTINGS)
        self.sigmas = sigmas
        self.window_states = window_states
        self._lm = {}
        #: Entries always held at their start: the force sensor's offset when no test of the
        #: recording measures F with the rod at rest (cylinder_fixed). On a driven rod a
        #: constant offset o_F is the same as moving o_F from one direction's friction level to
        #: the other's (exactly, wherever |v| > epsilon), so the fit cannot tell them apart;
        #: measured on the Zillen PK recordings: o_F 3.7 N took the negative-direction friction
        #: down to its 1 mN bound and a pressure dependence then needed kappa_- = 47.
        confs = {rec.tests[t].configuration for t in rec.tests}
        self.held = np.asarray([i for i, n in enumerate(prob.names) if n == "effects.sensor_offsets.o_F"]
                               if "cylinder_fixed" not in confs else [], int)

    def lm(self, free: tuple) -> SparseLM:
        if free not in self._lm:
            pin = np.full(len(self.prob.names), _PIN if self.pin_globals else 0.0)
            for name, idx in self.prob.effect_slices.items():
                if name != "sensor_offsets" and name not in free:
                    pin[idx] = _PIN
            pin[self.held] = _PIN
            self._lm[free] = SparseLM(self.prob.param, self.prob.base, self.batches, self.sigmas, FIT_SETTINGS,
                                      self.window_states, table_prior=False, pin=pin)
        return self._lm[free]

    def full(self, theta, states: dict, free=()) -> jnp.ndarray:
        lm = self.lm(free)
        loc = np.array([float(states.get(n, 0.0)) for n in lm.local_names])
        return jnp.asarray(np.concatenate([np.asarray(theta), loc]))

    def windows(self, free=()) -> list:
        """The windows still in the fit of the candidates ``free`` (a mask per batch)."""
        return [a.copy() for a in self.lm(free).active]

    def loss(self, theta, states, free=(), over=None) -> float:
        """Data loss 1/2 sum r^2 (priors left out) over the windows ``over`` (a mask per batch,
        e.g. the control fit's :meth:`windows`), by default those still in this model's fit.
        Losses of different models are compared over the same windows: inf if any of those
        failed in this model's fit or fails at ``theta`` (a candidate whose solves fail has
        failed, not fitted well)."""
        lm = self.lm(free)
        over = self.windows(free) if over is None else over
        if any(np.any(o & ~a) for o, a in zip(over, lm.active)):
            return np.inf
        full = self.full(theta, states, free)
        return lm.loss(full, windows=over) - lm._prior(full)

    def n_residuals(self) -> int:
        return int(sum(b.mask.sum() * len(b.targets) for b in self.batches))

    def heldout_loss(self, theta, free=(), steps: int = HELDOUT_STEPS, states=None, over=None,
                     prior=None) -> float:
        """Loss on these (held-out) windows of the parameters ``theta`` fitted to other tests:
        prediction of tests the parameters never saw, judged like the fitted ones. The window
        initial states are re-estimated (LM iterations from the measured states, or from
        ``states``); with ``prior`` (:func:`posterior_precision` of the fit that gave
        ``theta``), so are the parameters not pinned in it, each held to ``theta`` by what the
        fitted tests know of it: the loss is then data + 1/2 (theta' - theta)^T prior
        (theta' - theta) at the re-fitted theta', the predictive fit of a model whose training
        has become its prior. Without ``prior``, every parameter stays at ``theta`` (globals
        are held only by a fitter made with ``pin_globals``)."""
        return self.heldout_fit(theta, free, steps, states, over, prior)[0]

    def heldout_fit(self, theta, free=(), steps: int = HELDOUT_STEPS, states=None, over=None,
                    prior=None) -> tuple:
        """(:meth:`heldout_loss`, the re-estimated window states, the re-estimated theta)."""
        th, st, _, _, _ = self.run(theta, states or {}, free, steps, lambda s: None, prior=prior)
        if prior is None:
            return self.loss(theta, st, free, over), st, np.asarray(theta)
        d = th - np.asarray(theta)
        soft = np.where(np.diag(prior) >= 1e10, 0.0, 1.0)  # the pins hold their entries exactly
        return self.loss(th, st, free, over) + 0.5 * float((soft * d) @ prior @ (soft * d)), st, th

    def residual_blocks(self, theta, states, free=(), over=None) -> list:
        """Normalised residuals at ``theta`` of the windows ``over`` (default: those in this
        model's fit), per batch: (key, r) with r of shape (windows, signals, samples), zero
        where a window has no sample; key (configuration, signals, samples) groups batches
        whose residuals share a correlation structure."""
        lm = self.lm(free)
        over = self.windows(free) if over is None else over
        te = jnp.concatenate([self.full(theta, states, free), jnp.zeros(1)])
        out = []
        for k, ((_, res, tg, mask, _, local), b) in enumerate(zip(lm.fns, self.batches)):
            act = np.asarray(over[k], bool)
            if not act.any():
                continue
            r, _ = res(te, lm.base, lm.sig, b.inputs, tg, mask, local)
            names = sorted(b.targets)
            T = np.asarray(b.mask).shape[1]
            out.append(((b.configuration, tuple(names), T), np.asarray(r)[act].reshape(-1, len(names), T)))
        return out

    def run(self, theta, states, free, max_steps, log, hold=None, prior=None):
        """``max_steps`` LM iterations from ``theta`` and window ``states`` with the candidates
        ``free`` trained; ``hold``: further entries of theta held at their start values;
        ``prior``: a precision (P x P) about ``theta`` in place of this fitter's pins."""
        lm = self.lm(free)
        lm.set_start(theta)  # pins hold the start values
        full = self.full(theta, states, free)
        Q = lm.Q
        if prior is not None:
            lm.Q = np.asarray(prior, float)
        if hold is not None and len(hold):
            lm.Q = Q.copy()
            lm.Q[hold, hold] += _PIN
        try:
            full, history, it, converged, _ = lm.run(full, max_steps, log)
        finally:
            lm.Q = Q
        P = len(self.prob.names)
        new_states = dict(zip(lm.local_names, np.asarray(full[P:]).tolist()))
        return np.asarray(full[:P]), new_states, history, it, converged


def _information(fitter: _Fitter, free, theta, states) -> SparseLM:
    """The SparseLM of ``fitter`` (candidates ``free`` trained) with its per-test
    information (:meth:`SparseLM.test_information`) taken at the point (``theta``, window
    ``states``) itself, not at the fit's last linearisation (usually the step before): a rerun
    that resumes the point from its checkpoint must give the same held-out losses."""
    lm = fitter.lm(tuple(free))
    full = np.asarray(fitter.full(theta, states, tuple(free)))
    last = lm.last_tests
    if last is None or len(last[0]) != len(full) or not np.array_equal(last[0], full):
        lm.normal_equations(jnp.asarray(full), prior=False, per_test=True)
    return lm


def _pinned(fitter: _Fitter, lm: SparseLM, pin=()) -> np.ndarray:
    """Entries held exactly: those pinned in the fit, and the effect parameters ``pin``."""
    pinned = np.diag(lm.Q) >= 1e10
    for n in pin:
        pinned[fitter.prob.effect_slices[n]] = True
    return pinned


def _scatter(info: dict, P: int) -> tuple:
    """The sum over tests of (H, g) of :meth:`SparseLM.test_information`, P x P and P."""
    H, g = np.zeros((P, P)), np.zeros(P)
    for ix, Hi, gi, _ in info.values():
        H[np.ix_(ix, ix)] += Hi
        g[ix] += gi
    return H, g


def posterior_precision(fitter: _Fitter, free, theta, states, pin=()) -> np.ndarray:
    """What the fitted tests know of each parameter near a fit (``theta``, window ``states``
    of ``fitter`` with the candidates ``free`` trained): the precision (P x P, theta units)
    J^T J of the data with the window states marginalised (the Schur complement of their
    block, their prior included), at the point. It is in the units of the loss 1/2 sum r^2
    it is added to, like the leave-one-out prediction's (:func:`loo_losses`): in the
    quasi-likelihood both the held-out data term and this prior carry the same 1/phi, which
    the likelihood-ratio tests apply to the sum. Entries pinned in the fit, and the effect
    parameters ``pin``, get the pin precision: the held-out prediction of :meth:`_Fitter.heldout_loss` holds them exactly,
    and re-estimates the rest only as far as the fitted tests left them undetermined (an
    orifice level only held-out tests use, a table entry a few free-rod windows brush)."""
    lm = _information(fitter, free, theta, states)
    H, _ = _scatter(lm.test_information(), len(fitter.prob.names))
    H = 0.5 * (H + H.T)
    pinned = _pinned(fitter, lm, pin)
    H[pinned, :] = 0.0
    H[:, pinned] = 0.0
    H[pinned, pinned] = _PIN
    return H


def loo_losses(fitter: _Fitter, free, theta, states, over=None, pin=()) -> dict:
    """Approximate leave-one-test-out prediction of each fitted test: {test: loss}, the loss
    the test would have as a held-out test (:meth:`_Fitter.heldout_loss` with its prior) of
    the model fitted to the other tests. From the Gauss-Newton expansion of each test's loss
    at the fit (``theta``, ``states``; L_i, g_i, H_i of :meth:`SparseLM.test_information`,
    its windows' states eliminated, so they are re-estimated on the test itself): the fit
    without test i is theta + D, D = -(H - H_i)^-1 (g - g_i) (one Newton step, the
    infinitesimal jackknife; Jaeckel 1972, Beirami et al. 2017); test i then re-estimates the
    entries not pinned and not in the effects ``pin``, held to theta + D by H - H_i: with
    u = r_i + J_i D, the loss is min_d 1/2 |u + J_i d|^2 + 1/2 d^T (H - H_i) d
    = 1/2 |u|^2 - 1/2 b^T H^-1 b, b = g_i + H_i D, |u|^2 = 2 L_i + 2 g_i.D + D^T H_i D.
    What only test i determines the others cannot predict: a ridge (1e-9 of the largest
    curvature) keeps H - H_i invertible, and on the effect parameters a weak prior
    (1e-6 of their curvature) at their null takes an effect no other test informs back to
    it. Every test is predicted by every model alike, so a candidate's cross-validated gain
    over the null model is the sum of these differences; losses over the windows ``over``
    (inf where this model lost one of them). A test that alone carries 90 % or more of the
    effects' information (mean over their entries) gets nan: the others cannot predict the
    effect there, and its comparison is left to the held-out tests (measured on a null
    scenario with one fitted free-rod test: presliding, which acts on it alone, predicted
    from the others at 5 063 against the control's 2 721)."""
    lm = _information(fitter, free, theta, states)
    if over is not None and any(np.any(o & ~a) for o, a in zip(over, lm.active)):
        return {t: np.inf for t in {b.test_ids[w] for b in fitter.batches for w in range(len(b.test_ids))}}
    info = lm.test_information(over)
    P = len(fitter.prob.names)
    H, g = _scatter(info, P)
    F = ~_pinned(fitter, lm)
    E = np.zeros(P, bool)
    for n in pin:
        E[fitter.prob.effect_slices[n]] = True
    E &= F
    dH = np.diag(H)
    ridge = np.where(F, 1e-9 * max(dH[F].max(initial=0.0), 1e-300), 0.0)
    ridge[E] = np.maximum(ridge[E], 1e-6 * dH[E])
    pull = np.zeros(P)
    if pin:
        centre = _theta_at(fitter.prob, {n: LIBRARY[n].null for n in pin})
        pull[E] = ridge[E] * (np.asarray(theta, float)[E] - centre[E])
    f = np.flatnonzero(F)
    nf = np.flatnonzero(F & ~E)
    pos = -np.ones(P, int)
    pos[f] = np.arange(len(f))
    HF = H[np.ix_(f, f)] + np.diag(ridge[f])
    M = HF[np.ix_(pos[nf], pos[nf])]
    out = {}
    for t, (ix, Hi, gi, Li) in info.items():
        keep = F[ix]
        j = pos[ix[keep]]
        Hm = HF.copy()
        Hm[np.ix_(j, j)] -= Hi[np.ix_(keep, keep)]
        gm = g[f] + pull[f]
        gm[j] -= gi[keep]
        D = -_solve(Hm, gm)
        Dt = D[j]
        HD = Hi[np.ix_(keep, keep)] @ Dt
        uu = 2.0 * Li + 2.0 * float(gi[keep] @ Dt) + float(Dt @ HD)
        bF = np.zeros(len(f))
        bF[j] = gi[keep] + HD
        b = bF[pos[nf]]
        out[t] = 0.5 * uu - 0.5 * float(b @ _solve(M, b))
        e = E[ix]
        if e.any() and np.mean(np.diag(Hi)[e] / np.maximum(dH[ix[e]], 1e-300)) >= 0.9:
            out[t] = np.nan
    return out


def _loo_against(alt: dict, null: dict) -> float:
    """Sum of ``alt``'s leave-one-test-out losses (:func:`loo_losses`), with ``null``'s in
    place of the tests where ``alt``'s effects cannot be predicted from the others (nan): no
    credit and no charge there."""
    return float(sum(null[t] if np.isnan(v) and t in null else v for t, v in alt.items()))


def _loo_shares(alt: dict, null: dict, scale: float) -> dict:
    """Each fitted test's share 2 (null_i - alt_i) / scale of a leave-one-out LR (tests where
    ``alt`` cannot be predicted, nan, left out: they carry no share)."""
    return {t: 2.0 * (null[t] - v) / scale for t, v in alt.items() if t in null and not np.isnan(v)}


def _without_largest(lr_cv: float, shares: dict) -> float:
    """A cross-validated LR less the share of its most influential fitted test (if that share
    is a gain): the influence check on the unit of cross-validation. One test that a candidate
    fits much better than the null model -- the smallest valve opening, where a leak of
    1.2e-13 kg/(s Pa) stands in for a table entry's misfit (76.5 of a leave-one-out LR of 77.2
    on the clean bundled data) -- is a finding about that test, not evidence of physics every
    test shares; a true effect's gain survives the loss of any one test (frictional lag on the
    2 Hz walk-through: largest share 310 of 1 245)."""
    top = max(shares.values(), default=0.0)
    return float(lr_cv - max(top, 0.0)) if np.isfinite(top) else float(lr_cv)


def _solve(A, b):
    """A^-1 b for a symmetric positive (semi-)definite A: Cholesky, least squares if singular."""
    try:
        c = np.linalg.cholesky(A)
        return np.linalg.solve(c.T, np.linalg.solve(c, b))
    except np.linalg.LinAlgError:
        return np.linalg.lstsq(A, b, rcond=1e-12)[0]


def _cached(path: Path | None, key: np.ndarray, compute, log=print) -> list:
    """Points (theta, window states) of a long step of the diagnosis, kept in ``path`` so a
    rerun into the same folder (after a crash, or with other acceptance settings) does not
    refit them: loaded when the file's ``key`` (what the step started from and its settings)
    equals ``key``, else ``compute()`` (a list of (theta, states)) and saved atomically."""
    key = np.asarray(key, float)
    if path is not None and path.exists():
        z = np.load(path)
        if z["key"].shape == key.shape and np.array_equal(z["key"], key):
            log(f"  resumed from {path}")
            return [(np.asarray(z[f"theta{i}"]), dict(zip([str(n) for n in z[f"names{i}"]], z[f"values{i}"].tolist())))
                    for i in range(int(z["n"]))]
    points = compute()
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        arrays = {"key": key, "n": len(points)}
        for i, (th, st) in enumerate(points):
            arrays |= {f"theta{i}": np.asarray(th), f"names{i}": np.asarray(list(st), dtype=str),
                       f"values{i}": np.asarray(list(st.values()), float)}
        tmp = path.with_name(path.stem + ".tmp.npz")
        np.savez(tmp, **arrays)
        tmp.replace(path)
    return points


def _cached_ranking(path: Path | None, key: np.ndarray, candidates, compute, log=print) -> list:
    """The candidate ranking (:func:`score_candidates`), kept in ``path`` (``ranking.json``)
    with the point it was scored at and the candidates, so that a rerun into the same folder
    from the same nominal fit skips the score pass; otherwise ``compute()``, written atomically."""
    key = [float(v) for v in np.asarray(key, float)]
    if path is not None and path.exists():
        doc = json.loads(path.read_text())
        if doc.get("start") == key and doc.get("candidates") == list(candidates) and doc.get("method") == _SCORE_METHOD:
            # JSON keeps non-finite numbers as null; every field here is numeric, bool or str.
            nan = lambda v: [nan(x) for x in v] if isinstance(v, list) else (float("nan") if v is None else v)
            log(f"  resumed the ranking from {path}")
            return [{k: nan(v) for k, v in r.items()} for r in doc["ranking"]]
    ranking = compute()
    if path is not None:
        _write_json(path, {"ranking": ranking, "candidates": list(candidates), "start": key, "method": _SCORE_METHOD})
    return ranking


def _transfer(theta_src, names_src, names_dst, theta_dst) -> np.ndarray:
    """``theta_dst`` with every entry whose name it shares with ``names_src`` taken from
    ``theta_src``."""
    out = np.asarray(theta_dst, float).copy()
    pos = {n: i for i, n in enumerate(names_src)}
    for j, n in enumerate(names_dst):
        if n in pos:
            out[j] = float(theta_src[pos[n]])
    return out


def correlation_factor(r_alt: list, r_null: list, huber: float | None = HUBER) -> float:
    """Long-run variance factor tau of a likelihood-ratio comparison whose residuals are
    autocorrelated: the quasi-LR 2 (L_0 - L_1) / phi counts every residual as independent, but
    a misfit left in a window is a smooth curve, not white noise, and the residuals of
    neighbouring samples (and of the signals of one window) move together. For a linear model
    the LR along the fitted change d = r_0 - r_1 of the residuals has the null variance
    d^T Omega d / d^T d instead of phi (the Wald statistic with a heteroskedasticity and
    autocorrelation consistent covariance, Newey and West 1987); Omega is estimated by the
    pooled (biased, hence positive semi-definite) auto- and cross-covariances of the
    alternative's residuals ``r_alt`` within windows, all lags of a window, per group of
    batches with one configuration, signal set and window length; the residuals are
    Huber-clipped as in the loss. Windows are taken as independent of each other.
    ``r_alt``, ``r_null``: :meth:`_Fitter.residual_blocks` of the two models over the same
    windows. Returns tau = d^T Omega d / (phi d^T d), phi the pooled variance (1: white
    residuals; the LR to test is LR / max(tau, 1))."""
    groups = {}
    for (key, r1), (key0, r0) in zip(r_alt, r_null):
        if key != key0 or r1.shape != r0.shape:
            raise ValueError("correlation_factor: the two models' residuals are not over the same windows")
        groups.setdefault(key, []).append((r1, r0))
    num = den = ss = n = 0.0
    for key, pairs in groups.items():
        R = np.concatenate([p[0] for p in pairs])
        D = np.concatenate([p[1] - p[0] for p in pairs])
        if huber is not None:
            R = np.clip(R, -huber, huber)
        n_obs = max(float(np.count_nonzero(R)) / R.shape[1], 1.0)  # samples per signal
        T = R.shape[2]
        for lag in range(T):
            g = np.einsum("wst,wut->su", R[:, :, :T - lag], R[:, :, lag:]) / n_obs
            c = np.einsum("wst,wut->su", D[:, :, :T - lag], D[:, :, lag:])
            num += (1.0 if lag == 0 else 2.0) * float(np.sum(g * c))
        den += float(np.sum(D**2))
        ss += float(np.sum(R**2))
        n += float(np.count_nonzero(R))
    if den <= 0.0 or n == 0.0:
        return 1.0
    phi = ss / n
    return float(num / (phi * den)) if phi > 0 else 1.0


def equivalent_null(nulls: list, phi: float, critical: float) -> dict:
    """The null model of the acceptance tests from the nominal-model fits at hand (dicts with
    ``model``, ``loss``, ``loss_held``, ``loss_loo``, ``loo``, ``r``, ``r_held``): on the fitted
    tests the best of them; on the held-out and the left-out tests the best-predicting of those
    the fitted tests cannot tell from it (train LR 2 (L - L_best) / phi below ``critical``, the
    1-df critical value). A null picked on the fitted tests by a hair can predict the held-out
    tests worse than its equals, and that gap would be credited to every candidate (hb_null,
    session 32: a null 0.4 lower on the fitted tests and 17 higher held out than the control
    fit gave two spurious candidates cross-validated LRs of 13.9 and 18.0 against a critical
    13.8). ``n_equal``: how many fits were equal."""
    best = min(nulls, key=lambda m: m["loss"])
    equal = [m for m in nulls if 2.0 * (m["loss"] - best["loss"]) / phi < critical] or [best]
    held = min(equal, key=lambda m: m["loss_held"])
    loo = min((m for m in equal if np.isfinite(m["loss_loo"])), key=lambda m: m["loss_loo"], default=best)
    label = best["model"]
    if held is not best:
        label += f"; held out: the {held['model']}"
    if loo is not best:
        label += f"; left out one by one: the {loo['model']}"
    return best | {"model": label, "loss_held": held["loss_held"], "r_held": held["r_held"],
                   "loss_loo": loo["loss_loo"], "loo": loo["loo"], "n_equal": len(equal)}


def null_refit(tr: _Fitter, cp: _Problem, combo, theta, states, steps: int, log=print, keep=()) -> tuple:
    """The nominal model's best point near a candidate's fit: (theta, states) with the
    candidates ``combo`` at their null and the nuisance parameters (and window states) first
    moved by the Gauss-Newton projection of the effect onto them -- d_n = -A_nn^-1 A_ne d_e at
    the fit's last linearisation, what of the effect the nominal model can express (a uniform
    friction scale by the Stribeck levels, say) -- then re-fitted for ``steps`` LM iterations.
    Setting the effect to its null with the nuisance where the candidate's fit left them
    credits the effect with whatever the nuisance moved to compensate for it; measured on
    the bundled (null) recording, a 7-node position table fitted a uniform 0.5 % friction
    scale and its removal raised the loss from 18 846 to 20 607. ``keep``: effects of the fit
    that stay (at their fitted values, trained in the re-fit, and part of the nuisance the
    projection moves): the first effect re-fitted from a pair's fit without the second.

    The projection is a linearisation; where it fits worse than the effect set to its null
    with the nuisance left as they are (both by one loss evaluation), the re-fit starts from
    the latter (measured on a rig with a 30 ms frictional lag: from presliding's fit the
    projected start had a loss of 1.48e7 against the control fit's 16 707, its free-rod
    windows ran to the solver's step budget, and 8 re-fit iterations took ~1 000 s to 1.30e7)."""
    lm = tr.lm(tuple(keep) + tuple(n for n in combo if n not in keep))
    P = len(cp.names)
    th = np.asarray(theta, float).copy()
    full = np.array(tr.full(th, states, tuple(combo)))
    eff = np.concatenate([cp.effect_slices[n] for n in combo])
    null = _theta_at(cp, {n: LIBRARY[n].null for n in combo})
    d_e = null[eff] - th[eff]
    lo, hi = cp.param.bounds()
    plain = full.copy()
    plain[eff] = null[eff]
    plain[:P] = np.clip(plain[:P], lo, hi)
    if lm.last_data is not None and len(lm.last_data[2]) == len(full):
        A = lm.last_data[2].copy()
        A[P:, P:] += np.diag(lm.prior_w)
        held = np.zeros(len(full), bool)
        held[:P] = np.diag(lm.Q) >= 1e10
        held[eff] = True
        nuis = np.flatnonzero(~held)
        Ann = A[np.ix_(nuis, nuis)]
        dg = np.diag(Ann).copy()
        ok = dg > 1e-12 * max(dg.max(initial=0.0), 1e-300)
        d_n = np.zeros(len(nuis))
        if ok.any():
            sub = nuis[ok]
            # Damped as a Levenberg-Marquardt step (lambda 1e-3): the nuisance block is
            # ill-conditioned (window states, sparsely visited table entries), and the
            # undamped projection moves them far beyond where the linearisation holds
            # (measured on two free-rod tests: loss 3 973 undamped, 571 damped, 409 the fit).
            Ass = A[np.ix_(sub, sub)] + np.diag(1e-9 * dg[ok].max() + 1e-3 * dg[ok])
            d_n[ok] = -np.linalg.solve(Ass, A[np.ix_(sub, eff)] @ d_e)
        full[nuis] += d_n
    full[eff] = null[eff]
    full[:P] = np.clip(full[:P], lo, hi)
    if not np.array_equal(full, plain):
        L_proj, L_plain = lm.loss(jnp.asarray(full)), lm.loss(jnp.asarray(plain))
        if not L_proj <= L_plain:  # inf or nan too
            log(f"projected start {L_proj:.1f} worse than the effect dropped with the nuisance as fitted "
                f"{L_plain:.1f}: starting from the latter")
            full = plain
    th0 = full[:P]
    st0 = dict(zip(lm.local_names, full[P:].tolist()))
    if steps > 0:
        th0, st0, _, _, _ = tr.run(th0, st0, tuple(keep), steps, log)
    return th0, st0


def _pair_fit(tr: _Fitter, cp: _Problem, combo: tuple, theta, states, steps: int, drop_steps: int, over,
              log=print) -> list:
    """A pair's fit from (``theta``, ``states``) and its two nulls: [(theta, states) of the
    pair, the nominal model re-fitted from it, ``combo[0]`` alone re-fitted from it]
    (:func:`null_refit`, ``drop_steps`` iterations each).

    The pair runs until the LM iterations converge, at most ``steps``: its second effect is
    tested against the first alone re-fitted from the pair's fit, and with a fixed budget of
    iterations that null wins on the iterations it adds whenever the pair had not converged
    (measured on a rig with a 12 mV null offset and a 5 ms p_B delay, 6 pair iterations:
    pair 38 085.1, the delay alone re-fitted from it 37 307.9). Where a null still ends below
    the pair (on the windows ``over``), the pair's basin is a worse one than the null's, and
    the pair is fitted again from that null's point, the effects it dropped at their null or
    at their fitted values, whichever start fits better (from the null itself the re-fit ends
    at or below it: the pair nests it); the better of the two pair fits is kept."""
    th, st, _, it, conv = tr.run(theta, states, combo, steps, lambda s: log("    " + s))
    log(f"    {'+'.join(combo)}: {it} iterations, " + ("converged" if conv else "not converged"))
    nulls = [null_refit(tr, cp, combo, th, st, drop_steps, lambda s: log("    drop: " + s)),
             null_refit(tr, cp, combo[1:], th, st, drop_steps, lambda s: log(f"    {combo[0]} alone: " + s),
                        keep=combo[:1])]
    L = tr.loss(th, st, combo, over=over)
    L_nulls = [tr.loss(*nulls[0], (), over=over), tr.loss(*nulls[1], combo[:1], over=over)]
    j = int(np.argmin(np.where(np.isfinite(L_nulls), L_nulls, np.inf)))
    if np.isfinite(L_nulls[j]) and L_nulls[j] < L:
        kept = () if j == 0 else combo[:1]
        th_s = np.array(nulls[j][0], float, copy=True)
        for n in combo:
            if n not in kept:
                th_s[cp.effect_slices[n]] = np.asarray(th)[cp.effect_slices[n]]
        if not tr.loss(th_s, nulls[j][1], combo, over=over) < L_nulls[j]:  # inf or nan too
            th_s = np.asarray(nulls[j][0], float)
        th_p, st_p, _, it, conv = tr.run(th_s, nulls[j][1], combo, steps, lambda s: log("    again: " + s))
        L_p = tr.loss(th_p, st_p, combo, over=over)
        log(f"    {'+'.join(combo)}: a null re-fitted from the fit ended lower ({L_nulls[j]:.1f} against {L:.1f}); "
            f"the pair fitted again from its point: {L_p:.1f} ({it} iterations, "
            + ("converged)" if conv else "not converged)"))
        if np.isfinite(L_p) and L_p < L:
            th, st = th_p, st_p
    return [(th, st)] + nulls


def _pair_starts(combo, fits: dict, cp: _Problem, theta_null: np.ndarray) -> list:
    """Starts (theta, window states) of a combination's fit from its members' single fits
    (``fits[(name,)]`` with "theta", "states" and "problem"): for each member, its own fit
    (nuisance parameters and magnitude) with the others at their null (``theta_null``), and
    the same with the others at their own fitted magnitudes."""
    starts = []
    for lead in combo:
        src = fits[(lead,)]
        base = _transfer(src["theta"], src["problem"].names, cp.names, theta_null)
        starts.append((base, src["states"]))
        both = base.copy()
        for n in combo:
            if n != lead:
                o = fits[(n,)]
                both[cp.effect_slices[n]] = np.asarray(o["theta"])[o["problem"].effect_slices[n]]
        starts.append((both, src["states"]))
    return starts


def _chi2_sf(x, k):
    """Upper tail of the chi-square distribution with k degrees of freedom."""
    from jax.scipy.special import gammaincc

    return float(gammaincc(0.5 * k, 0.5 * max(float(x), 0.0)))


def _chi2_quantile(p, k):
    """x with P(chi2_k > x) = 1 - p, by bisection on the upper tail."""
    lo, hi = 0.0, 10.0 * k + 100.0
    for _ in range(100):
        mid = 0.5 * (lo + hi)
        if _chi2_sf(mid, k) > 1.0 - p:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)


def _truncated_solve(A, rcond: float = 1e-10):
    """B -> A^+ B for a symmetric positive semi-definite ``A``: one eigendecomposition of the
    Jacobi-scaled matrix, relative eigenvalues below ``rcond`` left out (directions the data
    do not determine get no weight, not an unbounded one)."""
    A = np.asarray(A, float)
    dn = np.sqrt(np.maximum(np.diag(A), 1e-300))
    w, V = np.linalg.eigh(0.5 * (A + A.T) / np.outer(dn, dn))
    ok = w > rcond * max(w.max(initial=0.0), 1e-300)
    V, w = V[:, ok], w[ok]

    def solve(B):
        Bs = np.asarray(B, float) / dn[:, None]
        return (V @ ((V.T @ Bs) / w[:, None])) / dn[:, None]

    return solve


def _schur_scores(A, g, nuis, blocks, nonneg, rcond: float = 1e-10):
    """Score statistics s^T S^+ s of candidate blocks against a nuisance set, from the
    Gauss-Newton matrix ``A`` and gradient ``g`` of the loss at the null: s = g_e - A_en
    A_nn^+ g_n and S = A_ee - A_en A_nn^+ A_ne (the Schur complement: what re-fitting the
    nuisance absorbs is not credited). A_nn^+ is one truncated eigendecomposition of the
    Jacobi-scaled nuisance block (relative eigenvalues below ``rcond`` left out), shared by
    every candidate, so no two large gains are subtracted. For a linear least-squares problem
    the statistic is twice the loss decrease from adding the block (with the nuisance
    re-fitted) to first order. ``nonneg`` (bool per parameter): entries whose null is their
    lower bound; one whose step would go below it is held (active set). Returns per block
    (stat, step, confounded, df): the Gauss-Newton step of the block, whether the nuisance
    spans it (relative Schur curvature below 1e-8), and the statistic's degrees of freedom,
    the rank of the block's Schur complement (a sensor delay of a signal no test records adds
    no curvature and no degree of freedom)."""
    A = np.asarray(A, float)
    g = np.asarray(g, float)
    nuis = np.asarray(nuis, int)
    nn_solve = _truncated_solve(A[np.ix_(nuis, nuis)], rcond)
    y = nn_solve(g[nuis][:, None])[:, 0]
    out = []
    for idx in blocks:
        idx = np.asarray(idx, int)
        X = nn_solve(A[np.ix_(nuis, idx)])
        s_full = g[idx] - A[np.ix_(idx, nuis)] @ y
        S_full = A[np.ix_(idx, idx)] - A[np.ix_(idx, nuis)] @ X
        S_full = 0.5 * (S_full + S_full.T)
        rel = np.diag(S_full) / np.maximum(np.diag(A)[idx], 1e-300)
        keep = rel > 1e-8
        confounded = not keep.any()
        df = 0
        if keep.any():
            k0 = np.flatnonzero(keep)
            d0 = np.sqrt(np.maximum(np.diag(S_full)[k0], 1e-300))
            w0 = np.linalg.eigvalsh(S_full[np.ix_(k0, k0)] / np.outer(d0, d0))
            df = int(np.sum(w0 > rcond * max(w0.max(initial=0.0), 1e-300)))
        stat, step = 0.0, np.zeros(len(idx))
        nn = np.asarray(nonneg, bool)[idx] if np.ndim(nonneg) else np.zeros(len(idx), bool)
        for _ in range(len(idx) + 1):
            if not keep.any():
                stat, step = 0.0, np.zeros(len(idx))
                break
            k = np.flatnonzero(keep)
            d = np.sqrt(np.maximum(np.diag(S_full)[k], 1e-300))
            ws, Vs = np.linalg.eigh(S_full[np.ix_(k, k)] / np.outer(d, d))
            oks = ws > rcond * max(ws.max(initial=0.0), 1e-300)
            c = Vs[:, oks].T @ (s_full[k] / d)
            stat = float(np.sum(c * c / ws[oks]))
            step = np.zeros(len(idx))
            step[k] = -(Vs[:, oks] @ (c / ws[oks])) / d
            neg = keep & nn & (step < 0)
            if not neg.any():
                break
            keep &= ~neg
        out.append((stat, step, bool(confounded), df))
    return out


def _signed(name: str) -> bool:
    """Whether a candidate has a signed parameter (``affine0``): its probe is one side of the
    null, and an effect of the other sign can leave residuals its Jacobian there misses."""
    return any(kind == "affine0" for kind, _ in LIBRARY[name].parameters.values())


def score_candidates(prob: _Problem, fitter: _Fitter, theta_nom, states, candidates, log=print,
                     hold_tables: bool = True) -> list[dict]:
    """Gauss-Newton (score) statistic of every candidate, from one Jacobian pass at the
    candidates' probe magnitudes and the residuals of the nominal fit (see the module doc);
    no candidates, no ranking.

    A candidate with a signed parameter is also scored from a second pass with its probe
    mirrored about the null (the others at their probes), and keeps the larger statistic with
    its p-value doubled (Bonferroni over the two sides; ``probe_side`` +1 or -1,
    ``score_by_side`` each side's statistic). The probe
    is where the Jacobian is taken, and an effect with a kink at its null is not linear across
    it: a valve null offset of -12 mV scored from the +0.02 V probe, where the table entries
    on the other side of the neutral command carry the flow, gave z = 2.3 and a step of
    -0.43 mV, fifth, and was never fitted (held-back scenario, session 26)."""
    if not candidates:
        return []
    probe = {n: LIBRARY[n].probe for n in candidates}
    theta_probe = _theta_at(prob, probe)
    theta_probe[prob.effect_slices["sensor_offsets"]] = np.asarray(theta_nom)[prob.effect_slices["sensor_offsets"]]
    nominal_idx = np.ones(len(prob.names), bool)
    for n in candidates:
        nominal_idx[prob.effect_slices[n]] = False
    theta_probe[nominal_idx] = np.asarray(theta_nom)[nominal_idx]
    signed = [n for n in candidates if _signed(n)]
    points = [(+1, theta_probe)]
    if signed:
        th_m = theta_probe.copy()
        for n in signed:
            idx = prob.effect_slices[n]
            th_m[idx] = 2.0 * np.asarray(theta_nom)[idx] - theta_probe[idx]
        points.append((-1, th_m))
    lm = fitter.lm(tuple(candidates))
    full_0 = fitter.full(theta_nom, states, tuple(candidates))
    P = len(prob.names)
    lower = prob.param.bounds()[0]
    n_res = fitter.n_residuals()
    eff_idx = np.concatenate([prob.effect_slices[n] for n in candidates])
    by_side = {}
    for side, th_p in points:
        t0 = time.time()
        f0, A, g = lm.normal_equations(fitter.full(th_p, states, tuple(candidates)), prior=False, residual_at=full_0)
        log(f"  score pass{' (signed probes mirrored)' if side < 0 else ''}: {len(prob.names)} parameters + "
            f"{lm.L} window states, {time.time() - t0:.1f} s")
        for fl in lm.failures:
            log(f"  score pass: the solve of {fl['window']} failed ({fl['solver']}); window left out")
        # Window-state prior (as in every fit) on the nuisance block.
        A = A.copy()
        loc = np.arange(P, P + lm.L)
        A[loc, loc] += lm.prior_w
        g = g.copy()
        g[loc] += lm.prior_w * np.asarray(full_0)[P:]
        nuis = np.setdiff1d(np.arange(P + lm.L), np.concatenate([eff_idx, fitter.held]))
        # The valve tables are held, not treated as nuisance: with a free entry at every
        # visited command, a table absorbs to first order anything that acts through the
        # command or the flow (a null offset is a shift of the visited entries), and the
        # score would credit no valve effect. The candidate fits re-estimate them; the
        # held-out tests then separate real physics from table slack.
        if hold_tables:
            tables = np.asarray([i for i, nm in enumerate(prob.names) if nm.startswith("valve.")], int)
            nuis = np.setdiff1d(nuis, tables)
        # Nuisance parameters with no curvature (entries no window informs) are left out.
        d = np.diag(A)
        nuis = nuis[d[nuis] > 1e-12 * max(d.max(), 1e-300)]
        phi = max(2.0 * f0 / n_res, 1e-12)
        names = candidates if side > 0 else signed
        scores = _schur_scores(A, g, nuis, [prob.effect_slices[n] for n in names], lower == 0.0)
        by_side[side] = (phi, dict(zip(names, scores)))
    out = []
    for n in candidates:
        sides = [s for s in by_side if n in by_side[s][1]]
        side = max(sides, key=lambda s: by_side[s][1][n][0])
        phi, (stat, step_e, confounded, df) = by_side[side][0], by_side[side][1][n]
        idx = prob.effect_slices[n]
        k = max(df, 1)
        estimate = np.asarray(theta_nom)[idx] + step_e
        out.append({"effect": n, "score": stat, "score_quasi": stat / phi, "df": k,
                    "p_value": min(1.0, len(sides) * _chi2_sf(stat / phi, k)), "z": (stat / phi - k) / np.sqrt(2.0 * k),
                    "confounded": confounded, "estimate": estimate.tolist(), "probe_side": side,
                    "score_by_side": {str(s): by_side[s][1][n][0] for s in sides}})
    out.sort(key=lambda r: -r["z"])
    for rank, r in enumerate(out, 1):
        r["rank"] = rank
    return out


def _log_ranking(ranking: list, log=print) -> None:
    for r in ranking:
        log(f"  {r['rank']:2d}. {r['effect']:30s} score {r['score']:12.1f}  z {r['z']:10.1f}  (df {r['df']})"
            + ("  (mirrored probe)" if r.get("probe_side", 1) < 0 else ""))


# ----------------------------------------------------------------------------- the pipeline

def fitted_candidates(ranking: list, top: int, rivals: int = 1) -> list:
    """The candidates a diagnosis fits: the ``top`` best-scored, then up to ``rivals`` more,
    best-scored first, among those whose regimes (:attr:`AbstractEffect.regimes`) share one
    with the best-scored candidate's. The score is a linearisation at the probe magnitude;
    effects that act in the same regime leave similar residuals there, and the one whose
    nonlinear shape matches the recording need not score best: measured on a rig whose seal is
    three Maxwell-slip elements, frictional lag (velocity reversal, acceleration) scored
    z = 30.6 and presliding (velocity reversal, rest) 1.6, sixth. Fitting the rival lets the
    cross-validated criterion choose between them."""
    chosen = [r["effect"] for r in ranking[:top]]
    if not chosen:
        return chosen
    lead = set(LIBRARY[chosen[0]].regimes)
    extra = [r["effect"] for r in ranking[top:] if lead & set(LIBRARY[r["effect"]].regimes)]
    return chosen + extra[:max(rivals, 0)]


def further_candidates(ranking: list, fitted, alpha: float) -> list:
    """The candidates a diagnosis fits one at a time, in the ranking's order, where none of
    the ``fitted`` ones is accepted: the others whose score test passes at ``alpha``."""
    return [r["effect"] for r in ranking if r["effect"] not in set(fitted) and r["p_value"] < alpha]


def profile_start(tr: _Fitter, cp: _Problem, name: str, states: dict, estimate, over, steps: int,
                  log=print, base=None) -> list:
    """Profile of a candidate's magnitude, the start of its fit: list of dicts (start, loss,
    theta, states, parameters), the first the null (theta of ``cp``'s base circuit, the
    control fit, or ``base`` where given -- another effect's fit, the candidate at its null
    -- with its window ``states``).

    The nominal fit has absorbed what it could of the effect into the nuisance parameters (a
    frictional lag into the Stribeck curve, say), so at those values the effect at its true
    magnitude makes the fit worse and a local search from a small probe stays small (measured
    on a 30 ms lag: 6 steps from 10 ms -> 5 ms). So the magnitude is walked along two rays from
    the null -- the library probe's and the score step's linearised ``estimate`` (theta of the
    candidate's entries), each times 1, 2, 4, ... 64 (``PROFILE_FACTORS``) -- each point with
    the nuisance parameters re-fitted for up to ``steps`` LM iterations with the magnitude
    held, warm-started from the previous point of its ray (continuation: re-fitting from the
    nominal values at every point needs many more iterations; measured on a
    pressure-dependent friction at kappa 0.1, 2 held iterations from the nominal values left
    the loss at 2.4x the null's, 9 took it 10 % below).
    Beyond its first point a ray stops at the first point worse than the previous one (the
    profile has turned up), and where the bounds leave the magnitude where the previous point
    had it. A ray whose first point is worse than the null still walks on while its loss falls:
    a magnitude shape that hurts at the probe can fit far better further out (measured on the
    presliding scenario: phi 0.3 loss 19 326, 0.6 17 047, the null 11 423; the rule before
    stopped at 0.6). A ray that still falls walks on to x 64: the estimate linearises at the
    null and can fall far short (measured on a -12 mV null offset: the estimate -0.85 mV, x 1,
    2, 4 losses 36 392, 36 110, 35 548, still falling where a cap at x 4 stopped it, the fit
    -11.2 mV). Where the least point has a walked point to either side on its ray, one more is
    taken at the vertex of the parabola through the three (the doubling factors leave the
    profile's minimum anywhere between them). Losses are over the windows ``over``."""
    cls = LIBRARY[name]
    idx = cp.effect_slices[name]
    lo, hi = cp.param.bounds()
    th_null = _theta_at(cp, {}) if base is None else np.asarray(base, float)
    free = (name,)

    def point(label, th, st):
        L = float(tr.loss(th, st, free, over=over))
        c = cp.param.unpack(jnp.asarray(th), cp.base)
        log(f"    profile {name} {label:18s} loss {L:.1f}")
        return {"start": label, "loss": L, "theta": th, "states": st,
                "parameters": next(e.values() for e in c.effects if e.name == name)}

    profile = [point("null", th_null, states)]
    rays = [("probe", _theta_at(cp, {name: cls.probe})[idx] - th_null[idx], PROFILE_FACTORS),
            ("score estimate", np.clip(np.asarray(estimate, float), lo[idx], hi[idx]) - th_null[idx],
             PROFILE_FACTORS)]
    walked = []  # (ray, direction, [(factor, point)], the null at factor 0)
    for ray, direction, factors in rays:
        if not np.any(direction):
            continue
        prev, planned = profile[0], None
        walked.append((ray, direction, [(0.0, profile[0])]))
        for f in factors:
            th = np.asarray(prev["theta"]).copy()
            th[idx] = th_null[idx] + f * direction
            th = np.clip(th, lo, hi)
            if planned is not None and np.array_equal(th[idx], planned):
                break  # the bounds hold the magnitude where it was
            planned = th[idx].copy()
            st = prev["states"]
            if steps > 0:
                th, st, _, _, _ = tr.run(th, st, free, steps, lambda s: None, hold=idx)
            profile.append(point(f"{ray} x {f:g}", th, st))
            walked[-1][2].append((f, profile[-1]))
            if not np.isfinite(profile[-1]["loss"]) or (f != factors[0] and profile[-1]["loss"] > prev["loss"]):
                break
            prev = profile[-1]
    # The factors double, so the least point can sit far from the profile's minimum (measured
    # on a rig with a +12 mV null offset and a 5 ms p_B delay, from the delay's fit: probe ray
    # 0, 20, 40 mV, losses 38 171, 31 390, 133 795; the pair fitted from 20 mV stopped at 19.6
    # mV, 19 381, while held at 12 mV and released it reached 14 602.0 at 11.99 mV).
    best = min(profile, key=lambda p: p["loss"] if np.isfinite(p["loss"]) else np.inf)
    at = [(ray, d, pts[k - 1:k + 2]) for ray, d, pts in walked for k in range(1, len(pts) - 1) if pts[k][1] is best]
    if at:
        ray, direction, ((f0, p0), (f1, p1), (f2, p2)) = at[0]
        L0, L1, L2 = p0["loss"], p1["loss"], p2["loss"]
        den = (f1 - f0) * (L1 - L2) - (f1 - f2) * (L1 - L0)
        fv = f1 - 0.5 * ((f1 - f0) ** 2 * (L1 - L2) - (f1 - f2) ** 2 * (L1 - L0)) / den if den else f1
        if np.isfinite([L0, L1, L2]).all() and f0 < fv < f2 and abs(fv - f1) >= 0.05 * (f2 - f0):
            th = np.asarray(p1["theta"]).copy()
            th[idx] = th_null[idx] + fv * direction
            th = np.clip(th, lo, hi)
            st = p1["states"]
            if steps > 0:
                th, st, _, _, _ = tr.run(th, st, free, steps, lambda s: None, hold=idx)
            profile.append(point(f"parabola {ray} x {fv:.3g}", th, st))
    return profile


def cold_start(tr: _Fitter, cp: _Problem, name: str, theta_starts, starts, screen_steps: int,
               steps: int, over, log=print) -> tuple:
    """The candidate's fit from where the nominal fit started: (theta, states, screen).
    ``theta_starts``: (label, theta of ``cp``) pairs, the nuisance parameters' starts; at each,
    the effect at each of ``starts`` (field -> value) is re-fitted with its magnitude held for
    ``screen_steps`` LM iterations, and the best of these points released for ``steps`` more;
    ``screen``: list of (start, loss) of the held points. Losses are over the windows
    ``over``.

    The warm start (:func:`profile_start`) begins where the nominal fit has absorbed what it
    could of the effect, and from there an effect of the right shape can be uphill all the way:
    measured on a rig whose seal is three Maxwell-slip elements, presliding phi 1 / k 4e5 N/m
    held from the control fit 18 872 (free 16 432 after 8 iterations), the null 11 423, while
    from the thesis values the same candidate fitted 4 441. The quasi-static friction map
    (:func:`kneeid.classic.initial_friction_from_map`) the nominal fit starts from is itself
    bent by such an effect: from it the same start fitted 14 230. So the starts are the
    nominal fit's and the prior values it was made from; the nominal model re-fitted from the
    released fit (:func:`null_refit`) is one more null."""
    idx = cp.effect_slices[name]
    lo, hi = cp.param.bounds()
    free = (name,)
    screen, best = [], None
    for where, theta_start in theta_starts:
        for values in starts:
            th = np.asarray(theta_start, float).copy()
            th[idx] = _theta_at(cp, {name: values})[idx]
            th = np.clip(th, lo, hi)
            st = {}
            if screen_steps > 0:
                th, st, _, _, _ = tr.run(th, st, free, screen_steps, lambda s: None, hold=idx)
            L = float(tr.loss(th, st, free, over=over))
            label = where + ": " + ", ".join(f"{k} {v:g}" if np.ndim(v) == 0 else f"{k} {np.round(v, 6).tolist()}"
                                             for k, v in values.items())
            log(f"    cold start {name} {label:50s} loss {L:.1f}")
            screen.append({"start": label, "loss": L})
            if np.isfinite(L) and (best is None or L < best[0]):
                best = (L, th, st)
    if best is None:
        return None, None, screen
    th, st, _, _, _ = tr.run(best[1], best[2], free, steps, lambda s: log("    cold: " + s))
    return th, st, screen


@dataclasses.dataclass
class NominalFit:
    """Step 1 of :func:`diagnose`: the nominal model (thesis circuit + sensor offsets) fitted to
    the fitted tests ``train`` (``held`` held out, :func:`diagnosis_split`). ``problem``,
    ``fitter``: its parametrisation and LM fitter; ``theta``, ``states``: the fit (and its window
    states); ``theta_starts``: (label, theta) of where it started and of the prior values the
    start was made from; ``sigmas``: the noise levels the residuals are scaled by."""

    problem: _Problem
    fitter: _Fitter
    theta: np.ndarray
    states: dict
    iterations: int
    converged: bool
    theta_starts: list
    train: list
    held: list
    sigmas: dict
    #: The orifice model fitted ("flow function/discharge coefficient") and, where it was
    #: chosen by :func:`kneeid.compare.select_flow_model`, every thesis model's score.
    orifice_model: str = "extended/constant"
    orifice_scores: dict = dataclasses.field(default_factory=dict)

    @property
    def circuit(self) -> Circuit:
        return self.problem.param.unpack(jnp.asarray(self.theta), self.problem.base)


def nominal_fit(rec: Recording, out: Path | None = None, *, max_steps: int = 20, window: float = 1.0,
                start: Circuit | None = None, log=print) -> NominalFit:
    """The nominal fit of :func:`diagnose` (its step 1): the thesis circuit (or ``start``) with
    the orifice model the fitted vessel tests follow among the thesis's (Tables I.4-I.15,
    :func:`kneeid.compare.select_flow_model`; the extended flow function with a constant Cd
    unless another fits them far better), the free-rod friction levels started from the quasi-static friction map, fitted with its
    sensor offsets to the fitted tests for up to ``max_steps`` LM iterations, and again from the
    prior values; the better fit is kept (and saved to ``out/nominal.npz``, reused by a rerun)."""
    out = Path(out) if out is not None else None
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
    train, held = diagnosis_split(rec)
    scores = {}
    if start is None:
        # A rig whose valve follows another of the thesis's models (ISO 6358, the theoretical
        # function, Pugi's Cd) is not fitted from the extended one's form: with it, a clean ISO
        # rig's nominal fit stopped at 349 300, 136x its own rig's (session 47).
        from .compare import select_flow_model

        model, circuit, scores = select_flow_model(rec, train, log=log,
                                                   cache=out / "orifice_model.json" if out is not None else None)
    else:
        circuit, model = start, f"{start.valve.flow.name}/{start.valve.cd.name}"
    prior_circuit = circuit
    sigmas = _sigmas(rec, list(rec.tests))
    free_rod = [t for t in train if rec.tests[t].configuration == "cylinder_free"]
    if free_rod:
        from .classic import initial_friction_from_map

        try:
            circuit, _ = initial_friction_from_map(circuit, rec, free_rod, log=lambda s: None)
        except Exception as e:  # noqa: BLE001 - the map is only a start
            log(f"  friction map skipped: {e}")
    # The nominal model is fitted as its own (cheaper) circuit: thesis + sensor offsets.
    nom_prob = _problem(circuit, [])
    nom_train = _Fitter(nom_prob, rec, train, sigmas, window)
    log(f"step 1: nominal fit (thesis model, {model}, + sensor offsets)")
    saved = out / "nominal.npz" if out is not None else None
    # Where the nominal fit starts, and the values it was made from (before the map).
    theta_starts = [("nominal start", _theta_at(nom_prob, {}))]
    th_prior = np.array(nom_prob.param.pack(_all_candidates(prior_circuit, [])))
    if not np.allclose(th_prior, theta_starts[0][1]):
        theta_starts.append(("prior values", th_prior))
    if saved is not None and saved.exists() and list(np.load(saved)["names"]) == nom_prob.names:
        z = np.load(saved)
        th_n, it, conv = np.asarray(z["theta"]), int(z["iterations"]), bool(z["converged"])
        states = dict(zip([str(k) for k in z["state_names"]], z["state_values"].tolist()))
        log(f"  resumed the nominal fit from {saved}")
    else:
        th_n, states, _, it, conv = nom_train.run(theta_starts[0][1], {}, (), max_steps, log)
        if len(theta_starts) > 1:
            # The friction map is a start, not a finding: an effect the nominal model lacks
            # bends it (measured on a clean rig, null_b: from the map the nominal fit stopped
            # at 3 628, while the nominal model re-fitted from a fit started at the thesis
            # values reached 2 458, held out 1 053 against 2 262). So the nominal model is
            # fitted from the prior values too, and the better fit kept.
            log("  and from the prior values, before the friction map")
            th_2, st_2, _, it_2, conv_2 = nom_train.run(th_prior, {}, (), max_steps, log)
            L_map, L_prior = nom_train.loss(th_n, states), nom_train.loss(th_2, st_2)
            log(f"  nominal fit from the friction map {L_map:.1f}, from the prior values {L_prior:.1f}")
            if L_prior < L_map:
                th_n, states, it, conv = th_2, st_2, it_2, conv_2
        if saved is not None:  # kept: a rerun (or a crash after this point) does not refit
            tmp = saved.with_name("nominal.tmp.npz")
            np.savez(tmp, theta=th_n, names=np.asarray(nom_prob.names), iterations=it, converged=conv,
                     state_names=np.asarray(list(states)), state_values=np.asarray(list(states.values())))
            tmp.replace(saved)
    return NominalFit(nom_prob, nom_train, th_n, states, it, conv, theta_starts, train, held, sigmas, model, scores)


def diagnose(rec: Recording, out: Path | None = None, *, candidates=None, top: int = 3, rivals: int = 1,
             alpha: float = 1e-3,
             max_steps: int = 20, candidate_steps: int = 8, profile_steps: int = 8, drop_steps: int = 8,
             pair_steps: int = 40, screen_steps: int = 3, cold: bool = True, window: float = 1.0, log=print,
             plots: bool = True, start: Circuit | None = None) -> dict:
    """Run the whole diagnosis on a recording; returns the report (and writes it, with
    figures and ``report.md``, to ``out`` when given). ``candidates``: effect names to
    consider (default: every effect of the library that acts in a configuration the
    recording has). ``top``: candidates fitted in the order of their scores; ``rivals``: how
    many more are fitted among those that act in a regime of the best-scored one
    (:func:`fitted_candidates`); where none of these is accepted, the next candidates whose
    score test passes at ``alpha`` are fitted one at a time until one is
    (:func:`further_candidates`). ``cold``: each candidate is also fitted from the nominal
    fit's start and from the prior values it was made from (:func:`cold_start`,
    ``screen_steps`` held iterations per start, then ``max_steps``), and the better fit of the
    warm and the cold one kept. ``pair_steps``: most LM iterations of a pair's fit, which
    runs until converged (the test of its second effect compares two fits of many more
    nuisance parameters than effect parameters; see :func:`_pair_fit`)."""
    t_start = time.time()
    out = Path(out) if out is not None else None
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
    train, held = diagnosis_split(rec)
    confs = {rec.tests[t].configuration for t in rec.tests}
    if candidates is None:
        candidates = [n for n, cls in LIBRARY.items() if set(cls.configurations) & confs]
    candidates = list(candidates)
    log(f"kneeid diagnose: {len(rec.tests)} tests ({len(train)} fitted, {len(held)} held out); "
        f"{len(candidates)} candidate effects")
    # 1. nominal fit ----------------------------------------------------------------
    nf = nominal_fit(rec, out, max_steps=max_steps, window=window, start=start, log=log)
    nom_prob, nom_train, th_n, states, it, conv, theta_starts, sigmas = (
        nf.problem, nf.fitter, nf.theta, nf.states, nf.iterations, nf.converged, nf.theta_starts, nf.sigmas)
    nominal = nf.circuit
    prob = _problem(nominal, candidates)
    theta_nom = _theta_at(prob, {})
    fit_train = _Fitter(prob, rec, train, sigmas, window)
    nom_held = _Fitter(nom_prob, rec, held, sigmas, window, pin_globals=True) if held else None
    L_nom = nom_train.loss(th_n, states)
    n_train = nom_train.n_residuals()
    phi = max(2.0 * L_nom / max(n_train, 1), 1e-12)
    # Held-out predictions re-estimate what the fitted tests leave undetermined, held to the
    # fit by what they do determine (posterior_precision).
    L_held_nom = (nom_held.heldout_loss(th_n, prior=posterior_precision(nom_train, (), th_n, states))
                  if nom_held else 0.0)
    if nom_train.lm(()).failures:
        log(f"  nominal fit: {len(nom_train.lm(()).failures)} window(s) left out (solve failed); every model is "
            "compared over the windows left")

    # 2. mismatch ---------------------------------------------------------------------
    log("step 2: locating the mismatch")
    ids = [t for t in rec.tests]
    sims_nom = simulate_whole(nominal, rec, ids, log)
    m_nom = metrics(rec, sims_nom)
    mismatch = locate_mismatch(rec, sims_nom)
    log(f"  {len(mismatch)} windows with structured residuals"
        + (f"; worst {mismatch[0]['test']} {mismatch[0]['signal']} at {mismatch[0]['t_start']:.2f} s "
           f"({mismatch[0]['regime']}), {mismatch[0]['score']:.1f}x noise" if mismatch else ""))

    # 3. ranking ----------------------------------------------------------------------
    log("step 3: ranking candidate physics by their Gauss-Newton score")
    ranking = _cached_ranking(out / "ranking.json" if out is not None else None,
                              np.concatenate([np.asarray(theta_nom, float), np.asarray(list(states.values()), float)]),
                              candidates, lambda: score_candidates(prob, fit_train, theta_nom, states, candidates, log=log),
                              log)
    _release_compiled()
    _log_ranking(ranking, log)

    # 4. modelling --------------------------------------------------------------------
    log("step 4: fitting the top candidates, warm-started from the nominal fit")
    n_held = nom_held.n_residuals() if nom_held else 0
    phi_h = max(2.0 * L_held_nom / max(n_held, 1), 1e-12) if n_held else 1.0
    log("  nominal control fit (no candidate) for the same iterations")
    [(th_c, st_c)] = _cached(out / "fits" / "control.npz" if out is not None else None,
                             np.concatenate([th_n, [candidate_steps]]),
                             lambda: [nom_train.run(th_n, states, (), candidate_steps, lambda s: log("    " + s))[:2]],
                             log)
    L_held_ctrl, sh_ctrl, thh_ctrl = (nom_held.heldout_fit(th_c, prior=posterior_precision(nom_train, (), th_c, st_c))
                                      if nom_held else (0.0, {}, th_c))
    # Every model's loss is taken over the windows the control fit kept.
    ref = nom_train.windows()
    ref_h = nom_held.windows() if nom_held else None
    L_ctrl = nom_train.loss(th_c, st_c, over=ref)
    # Every fitted test predicted by the model fitted to the others (loo_losses): with the
    # held-out tests, a cross-validation over all tests.
    loo_ctrl = loo_losses(nom_train, (), th_c, st_c, over=ref)
    D_ctrl = sum(loo_ctrl.values())
    control = nom_prob.param.unpack(jnp.asarray(th_c), nom_prob.base)
    fits = {}
    #: The nominal-model fits a candidate can be judged against (see below).
    nulls = [{"model": "nominal control fit", "loss": L_ctrl, "loss_held": L_held_ctrl, "loss_loo": D_ctrl, "loo": loo_ctrl,
              "r": nom_train.residual_blocks(th_c, st_c, (), over=ref),
              "r_held": nom_held.residual_blocks(thh_ctrl, sh_ctrl, (), over=ref_h) if held else None}]
    chosen = fitted_candidates(ranking, top, rivals)
    if len(chosen) > top:
        log(f"  also fitted, acting in a regime of {chosen[0]}: {', '.join(chosen[top:])}")
    by_name = {r["effect"]: r for r in ranking}
    #: Score estimates of the candidates scored given an accepted one (step 4b).
    estimates = {}
    given = []
    done = []

    def fit_combo(combo):
        # Each candidate (or pair) is fitted as its own circuit: control fit + the candidates,
        # started at their probe magnitudes (several have no gradient at the null).
        cp = _problem(control, list(combo))
        tr = _Fitter(cp, rec, train, sigmas, window)
        profile, screen, origin = [], [], "warm"

        def fit():
            nonlocal profile, screen, origin
            if len(combo) == 1:
                n = combo[0]
                profile = profile_start(tr, cp, n, st_c, by_name[n]["estimate"], ref, profile_steps, log)
                ok = [p for p in profile if np.isfinite(p["loss"])]
                best = min(ok, key=lambda p: p["loss"]) if ok else profile[0]
                th0, st0 = best["theta"], best["states"]
                th, st, _, _, _ = tr.run(th0, st0, tuple(combo), candidate_steps, lambda s: log("    " + s))
                points = [(th, st)]
                if cold:
                    th_s = [(w, _transfer(th_w, nom_prob.names, cp.names, _theta_at(cp, {}))) for w, th_w in theta_starts]
                    th_k, st_k, screen = cold_start(tr, cp, n, th_s, (LIBRARY[n].probe,) + tuple(LIBRARY[n].starts),
                                                    screen_steps, max_steps, ref, log)
                    if th_k is not None:
                        L_w, L_k = tr.loss(th, st, tuple(combo), over=ref), tr.loss(th_k, st_k, tuple(combo), over=ref)
                        log(f"    {n}: warm-started fit {L_w:.1f}, cold-started {L_k:.1f}")
                        points = [(th_k, st_k), (th, st)] if L_k < L_w else [(th, st), (th_k, st_k)]
                        ok = [p for p in screen if np.isfinite(p["loss"])]
                        origin = ("cold start at " + min(ok, key=lambda p: p["loss"])["start"]) if L_k < L_w else "warm"
                if kept is not None:
                    _write_json(kept.with_suffix(".profile.json"), {
                        "profile": [{k: v for k, v in p.items() if k in ("start", "loss", "parameters")} for p in profile],
                        "cold_start": screen, "origin": origin})
                # The null model re-fitted from each fit (see below), the kept one's first.
                return points[:1] + [null_refit(tr, cp, combo, th_p, st_p, drop_steps, lambda s: log("    drop: " + s))
                                     for th_p, st_p in points]
            else:
                # A pair starts from its members' own fits: one member's fit (nuisance
                # parameters and magnitude) with the other at its null or at its own fitted
                # magnitude, whichever start fits best (fitted alone, each may have absorbed
                # part of the other). A member never fitted alone (one scored given the
                # other, :func:`score_candidates` at the other's fit) starts along the profile
                # of its magnitude from the other's fit.
                # The second also starts along the profile of its magnitude from the first's
                # fit where it was fitted alone too: alone it may have fitted something else
                # (measured on a rig with a +12 mV null offset and a 5 ms p_B delay: the
                # offset alone 6.2 mV; from the delay's fit with the offset at null the pair
                # stayed at 0.002 mV, loss 37 226.6, while the offset held at 12 mV and
                # released reached 14 602.0 at 11.99 mV).
                lone = [m for m in combo if (m,) not in fits]
                starts = _pair_starts(combo, fits, cp, _theta_at(cp, {})) if not lone else []
                losses = [tr.loss(th_s, st_s, tuple(combo), over=ref) for th_s, st_s in starts]
                walk = lone or ([combo[1]] if (combo[0],) in fits else [])
                for m in walk:
                    src = fits[(next(o for o in combo if o != m),)]
                    base = _transfer(src["theta"], src["problem"].names, cp.names, _theta_at(cp, {}))
                    est = estimates[m] if m in estimates else by_name[m]["estimate"]
                    profile = profile_start(tr, cp, m, src["states"], est, ref, profile_steps, log, base=base)
                    starts += [(pt["theta"], pt["states"]) for pt in profile]
                    losses += [pt["loss"] for pt in profile]
                k_best = int(np.argmin(np.where(np.isfinite(losses), losses, np.inf)))
                th0, st0 = starts[k_best]
            # The pair, the null model re-fitted from its fit (see below), and the first
            # effect alone re-fitted from it (the second's null for its test, second_effect).
            return _pair_fit(tr, cp, tuple(combo), th0, st0, pair_steps, drop_steps, ref, log)

        kept = out / "fits" / ("+".join(combo) + ".npz") if out is not None else None
        key = np.concatenate([th_c, [candidate_steps, profile_steps, drop_steps, PROFILE_FACTORS[-1], 2.0]]  # 2: parabola
                             + ([[max_steps, screen_steps, float(cold), len(theta_starts)]] if len(combo) == 1 else [])
                             + ([fits[(m,)]["theta"] if (m,) in fits else np.asarray(estimates[m], float)
                                 for m in combo] + [[4.0, pair_steps]] if len(combo) > 1 else []))  # 4: the second's profile walked
        [(th, st), (th_null, st_null), *more_nulls] = _cached(kept, key, fit, log)
        if not profile and kept is not None and kept.with_suffix(".profile.json").exists():
            doc = json.loads(kept.with_suffix(".profile.json").read_text())
            profile, screen, origin = doc["profile"], doc.get("cold_start", []), doc.get("origin", "warm")
        L = tr.loss(th, st, tuple(combo), over=ref)
        held_fitter = _Fitter(cp, rec, held, sigmas, window, pin_globals=True) if held else None
        Lh, sh, thh = (held_fitter.heldout_fit(th, tuple(combo), over=ref_h,
                                               prior=posterior_precision(tr, combo, th, st, pin=combo))
                       if held else (L_held_ctrl, {}, th))
        # The nominal model re-fitted from the candidate's fit, the effect set back to its null
        # and its projection onto the nuisance parameters taken over by them (null_refit): a
        # candidate fit also moves the nuisance parameters (and runs more iterations than the
        # control fit); a gain that stays when the effect itself is removed is not the effect's.
        def null_model(label, th_0, st_0, L_0=None, free=()):
            free = tuple(free)
            L_0 = tr.loss(th_0, st_0, free, over=ref) if L_0 is None else L_0
            loo_0 = loo_losses(tr, free, th_0, st_0, over=ref, pin=free)
            Lh_0, sh_0, thh_0 = (held_fitter.heldout_fit(th_0, free, over=ref_h,
                                                         prior=posterior_precision(tr, free, th_0, st_0, pin=free))
                                 if held else (L_held_ctrl, {}, th_0))
            ok = np.isfinite(L_0) and np.isfinite(Lh_0) and np.isfinite(sum(loo_0.values()))
            return {"model": label, "loss": L_0, "loss_held": Lh_0, "loss_loo": sum(loo_0.values()), "loo": loo_0,
                    "r": tr.residual_blocks(th_0, st_0, free, over=ref) if ok else None,
                    "r_held": held_fitter.residual_blocks(thh_0, sh_0, free, over=ref_h) if held and ok else None}

        drop = null_model("nominal re-fitted from the " + "+".join(combo) + " fit", th_null, st_null)
        L_drop, Lh_drop, D_drop = drop["loss"], drop["loss_held"], drop["loss_loo"]
        # The nominal model re-fitted from the other start's fit: a null only where it fits
        # the training tests better than this one (the null model is the best on them).
        extra, first_alone = [], None
        if len(combo) > 1 and more_nulls:  # a pair: its first effect alone, re-fitted from the pair's fit
            (th_1, st_1), more_nulls = more_nulls[0], more_nulls[1:]
            first_alone = null_model(f"{combo[0]} re-fitted from the {'+'.join(combo)} fit", th_1, st_1,
                                     free=combo[:1])
        for th_o, st_o in more_nulls:
            L_o = tr.loss(th_o, st_o, (), over=ref)
            if np.isfinite(L_o) and L_o < L_drop:
                extra.append(null_model("nominal re-fitted from the " + "+".join(combo) + " fit's other start",
                                        th_o, st_o, L_o))
        loo = loo_losses(tr, combo, th, st, over=ref, pin=combo)
        # A test that alone informs the effect (nan) counts with the control's loss here; the
        # comparison with the null model (judge) substitutes the null's.
        left = sorted(t for t, v in loo.items() if np.isnan(v))
        D = _loo_against(loo, loo_ctrl)
        k = int(sum(len(cp.effect_slices[n]) for n in combo))
        finite = np.isfinite(L) and np.isfinite(Lh) and np.isfinite(D)
        c_fit = cp.param.unpack(jnp.asarray(th), cp.base)
        # A magnitude below what the data resolve (e.g. a delay of a hundredth of a sample) is
        # not a finding, whatever it does to the loss.
        resolved = all(e.resolved() for e in c_fit.effects if e.name in combo)
        # How far the data pin each effect's magnitude away from its null with everything
        # else the fit re-estimated free (the marginal Wald statistic, scaled in judge).
        wald = _effect_wald(tr, cp, th, st, combo) if finite else {n: (0.0, 0) for n in combo}
        failures = tr.lm(tuple(combo)).failures + (held_fitter.lm(tuple(combo)).failures if held else [])
        if not finite:
            log(f"  {'+'.join(combo)}: the fit failed on windows the control fit kept ("
                + "; ".join(f"{f['window']}: {f['solver']}" for f in failures[:3]) + ("; ..." if len(failures) > 3 else "")
                + "); rejected")
        # Residuals (for the correlation of each comparison), taken now: the compiled
        # functions are released after each fit.
        res = {"failures": failures, "combo": list(combo), "theta": th, "states": st, "loss": L, "loss_held": Lh, "k": k,
               "loss_loo": D, "loo": loo, "loo_left": left, "loss_effect_removed": L_drop, "loss_held_effect_removed": Lh_drop,
               "loss_loo_effect_removed": D_drop,
               "critical": _chi2_quantile(1.0 - alpha, k), "problem": cp, "fitter": tr, "circuit": c_fit,
               "resolved": resolved, "finite": finite, "wald": wald,
               "r": tr.residual_blocks(th, st, tuple(combo), over=ref) if finite else None,
               "r_held": (held_fitter.residual_blocks(thh, sh, tuple(combo), over=ref_h) if held and finite else None),
               "profile": [{k: v for k, v in p.items() if k in ("start", "loss", "parameters")} for p in profile],
               "cold_start": screen, "origin": origin, "first_alone": first_alone}
        if len(combo) == 1:  # the null model is chosen among these before any pair is fitted
            nulls.extend([drop] + extra)
        log(f"  {'+'.join(combo):40s} loss {L:.1f} (control {L_ctrl:.1f}, effect removed {L_drop:.1f}); "
            f"held out {Lh:.1f} ({L_held_ctrl:.1f}, {Lh_drop:.1f}); left out one by one {D:.1f} "
            f"({D_ctrl:.1f}, {D_drop:.1f})" + (f"; {', '.join(left)} left to the held-out comparison" if left else ""))
        _release_compiled()
        return res

    def judge(res, null):
        """The likelihood-ratio tests of a fitted candidate against the null model ``null``."""
        combo, L, Lh = res["combo"], res["loss"], res["loss_held"]
        tau = correlation_factor(res["r"], null["r"]) if res["finite"] else 1.0
        tau_h = correlation_factor(res["r_held"], null["r_held"]) if held and res["finite"] else 1.0
        lr_iid = 2.0 * (null["loss"] - L) / phi
        lr_h_iid = 2.0 * (null["loss_held"] - Lh) / phi_h
        lr, lr_h = lr_iid / max(tau, 1.0), lr_h_iid / max(tau_h, 1.0)
        # Cross-validated: every fitted test predicted by the fit to the others (loo_losses),
        # with the held-out tests predicted by the fit to all fitted ones.
        D = _loo_against(res["loo"], null["loo"])
        lr_loo = 2.0 * (null["loss_loo"] - D) / phi / max(tau, 1.0)
        # Where the cross-validated gain comes from: each fitted test's share of lr_loo.
        share = _loo_shares(res["loo"], null["loo"], phi * max(tau, 1.0))
        by_test = dict(sorted(share.items(), key=lambda kv: -kv[1])[:5]) if np.isfinite(lr_loo) else {}
        lr_cv = lr_loo + (lr_h if held else 0.0)
        lr_cv_robust = _without_largest(lr_cv, share)
        crit = res["critical"]
        # The Wald test's variance is the fitted model's own (its residuals' over-dispersion),
        # not the null's: the nominal fit's phi holds the effect's misfit (on the PK seal's
        # real recordings 3.4x the pressure dependence's, which scaled its Wald 30.0 to 8.6).
        wald = _wald_test(res["wald"], max(2.0 * L / max(n_train, 1), 1e-12) * max(tau, 1.0), alpha)
        res |= {"loss_loo": D, "lr_train": lr, "lr_held": lr_h, "lr_train_independent": lr_iid, "lr_held_independent": lr_h_iid,
                "lr_loo": lr_loo, "lr_cv": lr_cv, "lr_cv_without_largest": lr_cv_robust, "loo_lr_by_test": by_test,
                "tests_improved": [int(sum(v > 0 for v in share.values())), len(share)],
                "correlation_train": tau, "correlation_heldout": tau_h, "null_model": null["model"],
                "null_loss": null["loss"], "null_loss_heldout": null["loss_held"], "null_loss_loo": null["loss_loo"],
                # The cross-validated deviance (every test predicted, nothing to penalise):
                # how accepted candidates that are not nested in each other are ranked.
                "criterion": 2.0 * D / phi + (2.0 * Lh / phi_h if held else 0.0),
                "wald_marginal": wald,
                "accepted": bool(res["finite"] and lr >= crit and lr_cv >= crit and lr_cv_robust >= crit
                                 and (lr_h >= 0.0 if held else True) and res["resolved"]
                                 and all(w["determined"] for w in wald.values()))}
        log(f"  {'+'.join(combo):40s} against the {null['model']} (loss {null['loss']:.1f}, held out "
            f"{null['loss_held']:.1f}): correlation factor tau {tau:.2f} (fitted), {tau_h:.2f} (held out); "
            f"LR as if independent {lr_iid:.1f}, {lr_h_iid:.1f}")
        log(f"  {'':40s} train LR {lr:10.1f}  held-out LR {lr_h:10.1f}  cross-validated LR {lr_cv:10.1f} "
            f"(left out one by one {lr_loo:.1f}; {lr_cv_robust:.1f} without its largest test)  (chi2 crit {crit:.1f}, "
            f"k {res['k']}){'' if res['resolved'] else ', magnitude below resolution'} -> "
            f"{'accepted' if res['accepted'] else 'rejected'}")
        log(f"  {'':40s} magnitude from its null, the nominal parameters free: " + _wald_line(wald))
        if out is not None:  # partial results of a long run are kept (a candidate judged again replaces its entry)
            done[:] = [d for d in done if d["combo"] != list(combo)]
            done.append({k: res[k] for k in ("combo", "loss", "loss_held", "loss_loo", "loss_effect_removed",
                                              "loss_held_effect_removed", "loss_loo_effect_removed", "k", "lr_train",
                                              "lr_held", "lr_loo", "lr_cv", "lr_cv_without_largest", "lr_train_independent",
                                              "lr_held_independent", "correlation_train", "correlation_heldout", "critical",
                                              "null_model", "null_loss", "null_loss_heldout", "null_loss_loo", "criterion",
                                              "loo_lr_by_test", "tests_improved", "loo_left",
                                              "resolved", "wald_marginal", "accepted", "profile", "cold_start", "origin",
                                              "failures")} | {"parameters": {
                e.name: e.values() for e in res["circuit"].effects if e.name in combo}})
            _write_json(out / "candidate_fits.json", {"control_loss": L_ctrl, "control_loss_heldout": L_held_ctrl,
                                                      "fits": done})

    def judge_all():
        # One null model for every candidate, from the nominal-model fits at hand (the control
        # fit and each candidate's null refit; equivalent_null): the best on the fitted tests,
        # and on held-out tests the best of its equals there. Each candidate judged against
        # its own refit would be judged against a different (and often a worse) nominal model
        # than its rivals.
        finite_nulls = [m for m in nulls if np.isfinite(m["loss"]) and np.isfinite(m["loss_held"]) and m["r"] is not None]
        null = equivalent_null(finite_nulls or nulls[:1], phi, _chi2_quantile(1.0 - alpha, 1))
        log(f"  null model: the {null['model']} (loss {null['loss']:.1f}, held out {null['loss_held']:.1f}, "
            f"left out one by one {null['loss_loo']:.1f}; {null['n_equal']} of {len(finite_nulls)} nominal fits "
            f"equal on the fitted tests)")
        for n in chosen:
            judge(fits[(n,)], null)
        return null, [n for n in chosen if fits[(n,)]["accepted"]]

    for n in chosen:
        fits[(n,)] = fit_combo((n,))
    null, acc = judge_all()
    # Where none of them is accepted, the next candidates whose score test passes at alpha are
    # fitted one at a time, in the order of their scores, until one is: the score is a
    # linearisation, and an effect the nominal fit has largely absorbed can rank below
    # candidates that only fit its remainder (measured on a rig with a -12 mV valve null
    # offset: supply droop, tube dynamics and heat transfer ranked above it, all fitted and
    # rejected; no candidate of a clean rig's ranking has passed the score test).
    for n in further_candidates(ranking, chosen, alpha):
        if acc:
            break
        log(f"  none accepted: fitting {n}, the next candidate whose score test passes at alpha = {alpha:g}")
        chosen.append(n)
        fits[(n,)] = fit_combo((n,))
        null, acc = judge_all()
    acc.sort(key=lambda n: fits[(n,)]["criterion"])
    conclusion_effects = acc[:1]

    def second_given(first, exclude=()):
        """Step 4b: the other candidates scored again at the accepted one's fit (its magnitude
        and the nominal parameters re-fitted as nuisance). A second effect that the first
        pass ranked low -- its signature was masked by the larger first one (measured on a
        rig with a 20 ms frictional lag and a pressure-dependent friction: the pressure
        dependence fourth, never fitted) -- is then ranked on what the first leaves.
        Returns the pairs to fit, in the order of the scores: the first with each other
        candidate whose score test passes at ``alpha``, fitted one at a time until one is
        accepted."""
        f1 = fits[(first,)]
        rest = [n for n in candidates if n != first]
        if not rest:
            return []
        log(f"step 4b: the other candidates scored again, given {first}")
        cp2 = _problem(f1["circuit"], [first] + rest)
        th2 = _transfer(f1["theta"], f1["problem"].names, cp2.names, _theta_at(cp2, {}))
        tr2 = _Fitter(cp2, rec, train, sigmas, window)
        key2 = np.concatenate([th2, np.asarray(list(f1["states"].values()), float)])
        rank2 = _cached_ranking(out / f"ranking_given_{first}.json" if out is not None else None, key2, rest,
                                lambda: score_candidates(cp2, tr2, th2, f1["states"], rest, log=log), log)
        del tr2
        _release_compiled()
        _log_ranking(rank2, log)
        given.append({"given": first, "ranking": rank2})
        passing = [r for r in rank2 if r["effect"] not in exclude  # a pair already fitted is not refitted
                   and r["p_value"] < alpha]
        if not passing:
            log(f"  no second candidate passes its score test at alpha = {alpha:g}")
        for r in passing:
            estimates[r["effect"]] = r["estimate"]
        return [(first, r["effect"]) for r in passing]

    def second_effect(pair) -> dict:
        """Fit ``pair`` (the concluded effect first) and test the second given the first."""
        fits[pair] = fit_combo(pair)
        judge(fits[pair], null)
        single = fits[(pair[0],)]
        # The first effect's fit the second is tested against: its own, or the first re-fitted
        # from the pair's fit with the second set to its null and its projection onto the
        # nuisance parameters handed to them (null_refit), whichever fits the fitted tests
        # better, as a single effect is tested against the nominal model re-fitted from its
        # fit: a gain the nuisance parameters can carry is not the second effect's. (On a rig
        # with a 30 ms second-order frictional lag a 7-node position table fitted a +24 %
        # friction scale with the lag, train LR 153.8 against the lag's own fit; the lag
        # re-fitted from the pair's fit reached 4 998.7 against the own fit's 4 916.2, so that
        # verdict stood. The uniform part is the Stribeck levels' exactly -- moved onto them,
        # the pair's loss 4 342.06 stays 4 342.06 -- and the gain is the nodes' +-1.3 %
        # spread: without it 5 381.9. On a 2 Hz sine x and v are in quadrature, so a friction
        # that varies along the stroke also differs between acceleration and deceleration,
        # as a lag's does: it patches the first-order candidate's form.)
        alone = fits[pair].get("first_alone")
        if (alone is not None and alone["r"] is not None and np.isfinite(alone["loss"])
                and np.isfinite(alone["loss_held"]) and alone["loss"] < single["loss"]):
            log(f"  second effect tested against the {alone['model']} (loss {alone['loss']:.1f}, held out "
                f"{alone['loss_held']:.1f}; {pair[0]}'s own fit {single['loss']:.1f}, {single['loss_held']:.1f})")
            single = {**single, **{k: alone[k] for k in ("loss", "loss_held", "loo", "r", "r_held")},
                      "model": alone["model"]}
        k2 = fits[pair]["k"] - single["k"]
        crit2 = _chi2_quantile(1.0 - alpha, k2)
        fp = fits[pair]
        tau2 = tau2_h = 1.0
        if fp["finite"]:
            tau2 = correlation_factor(fp["r"], single["r"])
            if held:
                tau2_h = correlation_factor(fp["r_held"], single["r_held"])
        # The over-dispersion of this comparison's null, the first effect's fit, as the first
        # is judged with the nominal fit's: the nominal fit's includes the first effect's
        # misfit (measured on vessel tests concealing a 0.05 V null offset and a 4 ms delay:
        # 2 L / n of the nominal fit 1 754, of the offset's fit 2.86, and the delay, which
        # halved the loss, scored a train LR of 1.9 instead of 1 188).
        phi2 = max(2.0 * single["loss"] / max(n_train, 1), 1e-12) if np.isfinite(single["loss"]) else phi
        phi2_h = (max(2.0 * single["loss_held"] / max(n_held, 1), 1e-12)
                  if n_held and np.isfinite(single["loss_held"]) else phi_h)
        lr2 = 2.0 * (single["loss"] - fp["loss"]) / phi2 / max(tau2, 1.0)
        lr2_h = 2.0 * (single["loss_held"] - fp["loss_held"]) / phi2_h / max(tau2_h, 1.0)
        lr2_cv = (2.0 * (_loo_against(single["loo"], null["loo"]) - _loo_against(fp["loo"], single["loo"])) / phi2
                  / max(tau2, 1.0) + (lr2_h if held else 0.0))
        lr2_cv_robust = _without_largest(lr2_cv, _loo_shares(fp["loo"], single["loo"], phi2 * max(tau2, 1.0)))
        wald2 = _wald_test({pair[1]: fp["wald"][pair[1]]}, max(2.0 * fp["loss"] / max(n_train, 1), 1e-12)
                           * max(tau2, 1.0), alpha)
        log(f"  second effect given the first: correlation factor tau {tau2:.2f} (fitted), {tau2_h:.2f} (held out)")
        log(f"  second effect given the first: train LR {lr2:.1f}, held-out LR {lr2_h:.1f}, cross-validated LR "
            f"{lr2_cv:.1f} ({lr2_cv_robust:.1f} without its largest test) (crit {crit2:.1f})")
        log("  second effect given the first: magnitude from its null, the others free: " + _wald_line(wald2))
        ok = bool(fp["finite"] and lr2 >= crit2 and lr2_cv >= crit2 and lr2_cv_robust >= crit2
                  and (lr2_h >= 0.0 or not held) and fp["resolved"] and wald2[pair[1]]["determined"])
        return {"effects": list(pair), "train_lr": lr2, "heldout_lr": lr2_h, "cv_lr": lr2_cv,
                "cv_lr_without_largest_test": lr2_cv_robust, "critical": crit2, "df": k2, "alpha": alpha,
                "correlation_train": tau2, "correlation_heldout": tau2_h, "overdispersion_train": phi2,
                "overdispersion_heldout": phi2_h, "given": pair[0], "wald_marginal": wald2,
                "null_model": single.get("model", f"{pair[0]}'s own fit"), "accepted": ok}

    # The best two accepted alone are fitted together; where that leaves one effect, the
    # others are scored again given it (step 4b) and the best fitted with it.
    seconds = []
    if len(acc) >= 2:
        seconds.append(second_effect(tuple(acc[:2])))
    # The pairs of step 4b are fitted in the order of their scores until one is accepted, as
    # single candidates are (step 4): the score is a linearisation at the first effect's fit,
    # and the best-scored can be one that only fits the first's remainder (measured on a rig
    # with a 20 ms frictional lag and kappa 0.15 pressure-dependent friction: given the lag a
    # position table scored z 44.1, was fitted and rejected, and the true pressure dependence,
    # second at z 12.1, was never fitted).
    if acc and not any(t["accepted"] for t in seconds):
        for k, pair in enumerate(second_given(acc[0], exclude=[m for t in seconds for m in t["effects"]])):
            log(f"  {'not accepted: ' if k else ''}fitting {pair[1]} with {pair[0]}"
                + (f", the next candidate whose score test passes at alpha = {alpha:g}" if k else ""))
            seconds.append(second_effect(pair))
            if seconds[-1]["accepted"]:
                break
    second = next((t for t in seconds if t["accepted"]), seconds[-1] if seconds else {})
    pair = tuple(second["effects"]) if second else None
    if second.get("accepted"):
        conclusion_effects = list(pair)

    # 5. report -----------------------------------------------------------------------
    log("step 5: before/after and the report")
    best_key = tuple(conclusion_effects)
    final_fit = fits.get(best_key)
    sims_after = {}
    if final_fit is not None:
        c_after = final_fit["circuit"]
        sims_after = simulate_whole(c_after, rec, ids, log)
    findings = []
    by_effect = {r["effect"]: r for r in ranking}
    for r in ranking:
        n = r["effect"]
        f = fits.get((n,))
        entry = {"effect": n, "accepted": bool(n in conclusion_effects), "rank": r["rank"],
                 "score": r["score"], "z": r["z"], "df": r["df"], "confounded": r["confounded"]}
        if f is not None:
            c_n = f["circuit"]
            eff = next(e for e in c_n.effects if e.name == n)
            entry["parameters"] = {k: v for k, v in eff.values().items()}
            if derived := eff.derived():
                entry["derived"] = derived
            entry["test"] = {"train_lr": f["lr_train"], "heldout_lr": f["lr_held"], "critical": f["critical"],
                             "alpha": alpha, "df": f["k"], "overdispersion_train": phi, "overdispersion_heldout": phi_h,
                             "correlation_train": f["correlation_train"], "correlation_heldout": f["correlation_heldout"],
                             "train_lr_independent": f["lr_train_independent"],
                             "heldout_lr_independent": f["lr_held_independent"], "null_model": f["null_model"],
                             "null_loss": f["null_loss"], "null_loss_heldout": f["null_loss_heldout"],
                             "criterion": f["criterion"], "cv_lr": f["lr_cv"], "loo_lr": f["lr_loo"],
                             "cv_lr_without_largest_test": f["lr_cv_without_largest"],
                             "null_loss_loo": f["null_loss_loo"], "loo_lr_by_test": f["loo_lr_by_test"],
                             "tests_improved": f["tests_improved"], "tests_left_to_heldout": f["loo_left"],
                             "wald_marginal": f["wald_marginal"][n],
                             "fit_start": "the nominal control fit" if f["origin"] == "warm" else f["origin"]}
            # Whole-test simulations (initial states estimated, every test) cost minutes each on
            # a large recording (~5 min per candidate on the bundled data): taken for the
            # concluded model and the best-ranked candidate only.
            if best_key and n == best_key[0] and sims_after:  # the concluded model's (a pair's too)
                entry["improvement"] = _improvement(rec, m_nom, metrics(rec, sims_after), held)
            elif r["rank"] == 1:
                entry["improvement"] = _improvement(rec, m_nom, metrics(rec, simulate_whole(c_n, rec, ids, log)), held)
            # At the over-dispersion of its Wald test (the fit's own, times the correlation
            # factor): the marginal error and the test agree, (value / se)^2 = W for one entry.
            entry["uncertainty"] = _effect_stderr(f["fitter"], f["problem"], f, n,
                                                  f["wald_marginal"][n]["overdispersion"])
        else:
            entry["parameters"] = {}
        # The pair test this finding takes part in: the first effect's is the concluded (or
        # last) one; a second effect's its own, as step 4b may fit several.
        mine = second if second and n == second["given"] else next(
            (t for t in seconds if n in t["effects"] and n != t["given"]), {})
        pair_n = tuple(mine["effects"]) if mine else None
        fp = fits.get(pair_n) if pair_n is not None else None
        if fp is not None:
            entry["given"] = {"effects": list(pair_n), "parameters": {e.name: e.values() for e in fp["circuit"].effects
                                                                     if e.name in pair_n},
                              "test": mine}
            if f is None:  # scored given the first, fitted only with it
                entry["parameters"] = entry["given"]["parameters"][n]
                entry["uncertainty"] = _effect_stderr(fp["fitter"], fp["problem"], fp, n,
                                                      mine["wald_marginal"][n]["overdispersion"])
        entry["evidence"] = _evidence(n, entry, r, mismatch, f)
        if fp is not None and n != mine["given"]:
            r2 = next((q for g in given for q in g["ranking"] if q["effect"] == n), None)
            if r2 is not None:
                entry["evidence"] += (f" Scored again given {mine['given']}: ranked {r2['rank']} (z = {r2['z']:.1f}).")
            entry["evidence"] += (
                f" Fitted together with {mine['given']}: against {mine['given']} alone the likelihood-ratio "
                f"statistic is {mine['train_lr']:.1f} on the fitted tests, {mine['heldout_lr']:.1f} held out and "
                f"{mine['cv_lr']:.1f} cross-validated ({mine['cv_lr_without_largest_test']:.1f} without its most "
                f"influential test) against a critical {mine['critical']:.1f}"
                + ("" if mine["wald_marginal"][n]["determined"] else
                   f", but with the others free the data do not pin its magnitude away from its null (marginal Wald "
                   f"{mine['wald_marginal'][n]['statistic']:.1f} against {mine['wald_marginal'][n]['critical']:.1f})")
                + f", so as a second effect it is "
                f"{'accepted' if mine['accepted'] else 'not supported'}.")
        findings.append(entry)
    if not conclusion_effects:
        findings.append({"effect": "none", "accepted": True, "rank": len(findings) + 1,
                         "evidence": "No candidate improved both the fitted tests and their cross-validated prediction beyond what its "
                                     f"extra parameters buy by chance (quasi-likelihood ratio tests at alpha = {alpha:g}).",
                         "parameters": {}})
    conclusion = "+".join(conclusion_effects) if conclusion_effects else "none"
    from .compare import scores_json

    report = {
        "format": "kneeid-diagnosis", "format_version": 1, "recording": rec.path,
        # Extension: the tests cut to their first command cycles (kneeid.signals.first_cycles).
        "cycles_used": cycles_used(rec),
        "baseline": {"model": f"thesis ({nf.orifice_model.replace('/', ' flow function, ')} Cd, Stribeck friction) "
                              "+ sensor offsets",
                     "metrics": m_nom, "summary": _summary(m_nom),
                     # Extension: the thesis orifice model chosen and every one's score
                     # (kneeid.compare.select_flow_model).
                     "orifice_model": nf.orifice_model,
                     "orifice_model_scores": scores_json(nf.orifice_scores)},
        "mismatch": mismatch,
        "findings": findings,
        # Extension: the ranking of the other candidates given the accepted one (step 4b).
        "ranking_given": given,
        # Extension: every second-effect test, in the order fitted (step 4b fits its passing
        # candidates until one is accepted).
        "second_effects": seconds,
        "conclusion": conclusion,
        "split": {"train": train, "heldout": held},
        "nominal_fit": {"iterations": it, "converged": bool(conv), "loss": L_nom, "loss_heldout": L_held_nom,
                        "residuals": n_train, "residuals_heldout": n_held,
                        "parameters": {k: float(v) for k, v in zip(nom_prob.names, th_n) if k.startswith("effects.sensor")}},
        "after": {"model": conclusion, "metrics": metrics(rec, sims_after) if sims_after else m_nom,
                  "summary": _summary(metrics(rec, sims_after)) if sims_after else _summary(m_nom)},
        "seconds": time.time() - t_start,
    }
    if out is not None:
        _write_json(out / "report.json", report)
        (out / "report.md").write_text(report_markdown(report))
        if plots:
            _plots(out, rec, sims_nom, sims_after, mismatch, ranking, conclusion, held)
        log(f"wrote {out / 'report.json'} ({time.time() - t_start:.0f} s)")
    log(f"conclusion: {conclusion}")
    return report


def simulate_whole(circuit: Circuit, rec: Recording, ids, log=print) -> dict:
    """Whole-test simulations with each test's initial state estimated from its first 0.5 s
    (:func:`kneeid.fit.estimate_initial_states`, as ``kneeid fit`` reports its metrics): from
    the first recorded sample, its noise stays in a free rod's position for the whole test and
    a test that starts in motion starts with a velocity error (measured on a friction test
    starting 1 mm from the stroke end at 0.23 m/s: 0.3-1.6 mm off over its first ten samples,
    the located mismatch of largest score, 116x the noise), which no candidate effect models.
    Falls back to the recorded first sample (with a line in the log) if the estimate fails."""
    ids_state = [t for t in ids if rec.tests[t].configuration != "cylinder_driven"]
    try:
        init = estimate_initial_states(circuit, rec, ids_state)
    except Exception as e:  # noqa: BLE001 - the recorded first sample is still a valid start
        log(f"  initial-state estimate failed ({type(e).__name__}: {e}); simulating from the first recorded samples")
        init = None
    return simulate_tests(circuit, rec, ids, initial_states=init)


def _release_compiled():
    """Drop the compiled window functions and simulators of finished problems: every candidate
    circuit compiles its own, and keeping them all exhausts the memory of a small machine."""
    import sys

    import jax

    _fit = sys.modules["kneeid.fit"]  # the module (``kneeid.fit`` the attribute is the function)
    _fit._WINDOW_FNS.clear()
    _fit._SIMULATORS.clear()
    jax.clear_caches()


def _summary(m: dict) -> dict:
    acc = {}
    for tid, d in m.items():
        for k, v in d.items():
            acc.setdefault(k, []).append(v["mae"])
    return {k: {"mae": float(np.median(v))} for k, v in acc.items()}


def _improvement(rec, before: dict, after: dict, held) -> dict:
    """Before/after MAE (mean over tests) of the signal whose held-out MAE improves most in
    relative terms (all tests if nothing is held out)."""
    best = None
    for name in SIGNAL_UNITS:
        tr = [t for t in before if name in before[t] and t not in held]
        he = [t for t in before if name in before[t] and t in held]
        if not tr and not he:
            continue
        mb = lambda ids, m: float(np.mean([m[t][name]["mae"] for t in ids])) if ids else float("nan")
        row = {"signal": name, "mae_before": mb(tr, before), "mae_after": mb(tr, after),
               "heldout_mae_before": mb(he, before), "heldout_mae_after": mb(he, after)}
        key = (row["heldout_mae_after"] / row["heldout_mae_before"]) if he else (row["mae_after"] / row["mae_before"])
        if best is None or key < best[0]:
            best = (key, row)
    return best[1] if best else {}


def _marginal_precision(H, idx) -> tuple:
    """(H_ee, S, none) of the entries ``idx`` of a precision ``H`` (:func:`posterior_precision`):
    their own block, its Schur complement S over every other free entry (not pinned, with
    curvature: the re-estimated nominal parameters and other effects), and the entries of
    ``idx`` with no curvature (no fitted test informs them)."""
    idx = np.asarray(idx, int)
    Hee = H[np.ix_(idx, idx)]
    none = np.diag(Hee) <= 1e-12 * max(np.diag(Hee).max(initial=0.0), 1e-300)
    d = np.diag(H)
    nuis = np.setdiff1d(np.flatnonzero((d < 1e10) & (d > 1e-12 * max(d[d < 1e10].max(initial=0.0), 1e-300))), idx)
    S = Hee - H[np.ix_(idx, nuis)] @ _truncated_solve(H[np.ix_(nuis, nuis)])(H[np.ix_(nuis, idx)]) if len(nuis) else Hee
    return Hee, 0.5 * (S + S.T), none


def _wald(S, d, keep, rcond: float = 1e-12) -> tuple:
    """(W, k): the Wald statistic d_K^T C_KK^+ d_K of an effect's distance ``d`` from its null
    (theta units) over its entries ``keep`` (bool), C = S^+ the covariance of all its entries
    with the others re-estimated (S from :func:`_marginal_precision`, so an entry outside
    ``keep`` -- presliding's log stiffness, which has no null value -- is marginalised), and
    k the rank of C_KK. Unscaled: W / phi is the statistic at over-dispersion phi."""
    keep = np.asarray(keep, bool)
    if not keep.any():
        return 0.0, 0
    C = np.linalg.pinv(S, rcond=rcond)
    Ck = C[np.ix_(keep, keep)]
    w, V = np.linalg.eigh(0.5 * (Ck + Ck.T))
    ok = w > rcond * max(w.max(initial=0.0), 1e-300)
    c = V[:, ok].T @ np.asarray(d, float)[keep]
    return float(np.sum(c * c / w[ok])), int(ok.sum())


def _effect_wald(fitter, prob, th, st, combo) -> dict:
    """Per effect of ``combo``: the unscaled Wald statistic and its rank (:func:`_wald`) of the
    fitted distance from its null at a fit (``th``, window states ``st``), with every other
    entry the fit re-estimated free (marginal). Entries of a "log" leaf have no null value and
    are marginalised, not tested; those no fitted test informs are left out."""
    H = posterior_precision(fitter, tuple(combo), th, st)
    null = _theta_at(prob, {n: LIBRARY[n].null for n in combo})
    out = {}
    for n in combo:
        idx = prob.effect_slices[n]
        _, S, none = _marginal_precision(H, idx)
        linear = np.concatenate([np.full(int(np.size(LIBRARY[n].null[f])), kind != "log")
                                 for f, (kind, _) in LIBRARY[n].parameters.items()])
        out[n] = _wald(S, np.asarray(th)[idx] - null[idx], linear & ~none)
    return out


def _wald_test(wald: dict, phi: float, alpha: float) -> dict:
    """The marginal Wald test of each effect (name -> unscaled (W, k) of :func:`_effect_wald`)
    at over-dispersion ``phi`` (the fitted model's own, times the comparison's correlation
    factor) and level
    ``alpha``: an effect is *determined* when W / phi reaches chi2_k(1 - alpha). A loss gain
    whose magnitude the data do not pin away from the null with the nominal parameters free is
    a move of the nuisance along a direction the effect shares with them, not a finding:
    measured on a rig with 5.7e-12 kg/(s Pa) valve leakage, a +0.22 mV null offset fitted as its
    second effect (second-effect train LR 12.0, held-out 19.3, crit 10.8) had W 0.9: within
    about one marginal standard error of zero; the leakage's own W was about 98."""
    out = {}
    for n, (w, k) in wald.items():
        stat = w / max(phi, 1e-300)
        crit = _chi2_quantile(1.0 - alpha, k) if k else float("inf")
        out[n] = {"statistic": stat, "df": k, "critical": crit, "determined": bool(k and stat >= crit),
                  "overdispersion": phi}
    return out


def _wald_line(wald: dict) -> str:
    return "; ".join(f"{n} Wald {w['statistic']:.1f} (df {w['df']}, crit {w['critical']:.1f})"
                     + ("" if w["determined"] else ", not determined by the data") for n, w in wald.items())


def _effect_stderr(fitter, prob, f, name, phi) -> dict:
    """Standard errors of the effect's parameters (SI) from the Gauss-Newton curvature at its
    fit (the window states marginalised, :func:`posterior_precision`'s J^T J, taken by the
    leave-one-out prediction at the same point and reused), scaled by the over-dispersion:
    ``<field>_se`` conditional on the nominal parameters, ``<field>_se_marginal`` with the
    re-estimated nominal parameters free (a pressure dependence trades against the friction
    levels it multiplies, and the conditional error understates what the data leave open).
    An entry no fitted test informs (the delay of a
    signal no test records) has no curvature: its standard error is nan, its value whatever
    the fit's start left it at."""
    try:
        H = posterior_precision(fitter, tuple(f["combo"]), f["theta"], f["states"])
        Hee, S, none = _marginal_precision(H, prob.effect_slices[name])
        cov = np.linalg.pinv(Hee, rcond=1e-12) * phi
        se_theta = np.sqrt(np.maximum(np.diag(cov), 0.0))
        se_theta[none] = np.nan
        se_marg = np.sqrt(np.maximum(np.diag(np.linalg.pinv(S, rcond=1e-12) * phi), 0.0))
        se_marg[none] = np.nan
    except Exception:  # noqa: BLE001 - an uncertainty is a report, never a failure
        return {}
    out, i = {}, 0
    cls = LIBRARY[name]
    for fld, (kind, scale) in cls.parameters.items():
        n = int(np.size(cls.null[fld]))
        key = fld + ("_se" if kind != "log" else "_se_log")
        for suffix, se in (("", se_theta), ("_marginal", se_marg)):
            vals = se[i:i + n] * (scale if kind != "log" else 1.0)
            out[key + suffix] = vals.tolist() if n > 1 else float(vals[0])
        i += n
    return out


def _evidence(name, entry, r, mismatch, f) -> str:
    """Plain sentences: where the mismatch is, the score, and the fit's tests."""
    cls = LIBRARY[name]
    hits = [m for m in mismatch if any(tag in m["regime"] for tag in cls.regimes)]
    s = [f"Ranked {r['rank']} by its Gauss-Newton score ({r['score']:.1f}, {r['df']} parameter(s), "
         f"z = {r['z']:.1f} after the over-dispersion of the nominal fit)."]
    if r.get("probe_side", 1) < 0:
        s.append("Its Jacobian was taken at the probe's mirror image, the other sign of its signed parameter, "
                 "which scored higher than the probe (p-value doubled for the two sides).")
    if r.get("confounded"):
        s.append("On these tests its signature is absorbed by re-fitting the nominal parameters (or it points "
                 "the unphysical way), so the score gives it no credit.")
    if mismatch:
        s.append(f"{len(hits)} of the {len(mismatch)} located mismatch windows lie in the regimes this effect "
                 f"acts in ({', '.join(cls.regimes)})"
                 + (f", e.g. {hits[0]['test']} {hits[0]['signal']} at {hits[0]['t_start']:.2f}-{hits[0]['t_end']:.2f} s "
                    f"({hits[0]['score']:.1f}x the noise)." if hits else "."))
    if f is not None:
        imp = entry.get("improvement", {})
        s.append(f"Fitted with the nominal parameters re-estimated: the likelihood-ratio statistic is "
                 f"{f['lr_train']:.1f} on the fitted tests, {f['lr_held']:.1f} on the held-out tests and "
                 f"{f['lr_cv']:.1f} cross-validated over all tests ({f['lr_cv_without_largest']:.1f} without its "
                 f"most influential fitted test) against a critical {f['critical']:.1f}"
                 + ("" if f.get("resolved", True) else ", but its fitted magnitude is below what the data resolve")
                 + ("" if all(w["determined"] for w in f.get("wald_marginal", {}).values()) else
                    ", but with the nominal parameters free the data do not pin its magnitude away from its null "
                    "(marginal Wald " + ", ".join(f"{w['statistic']:.1f}" for w in f["wald_marginal"].values())
                    + " against " + ", ".join(f"{w['critical']:.1f}" for w in f["wald_marginal"].values()) + ")")
                 + f", so the effect is {'accepted' if f['accepted'] else 'not supported'}.")
        if f.get("loo_lr_by_test"):
            best = ", ".join(f"{t} ({v:.1f})" for t, v in list(f["loo_lr_by_test"].items())[:3])
            s.append(f"Left out one at a time, {f['tests_improved'][0]} of the {f['tests_improved'][1]} fitted "
                     f"tests are predicted better with it; most by {best}.")
        if f.get("loo_left"):
            s.append(f"{', '.join(f['loo_left'])} alone carr{'ies' if len(f['loo_left']) == 1 else 'y'} its "
                     "information among the fitted tests, so cannot be predicted from the others; left to the "
                     "held-out tests.")
        if imp:
            unit = SIGNAL_UNITS.get(imp["signal"], "")
            s.append(f"{imp['signal']} MAE {imp['mae_before']:.4g} -> {imp['mae_after']:.4g} {unit} on the fitted "
                     f"tests, {imp['heldout_mae_before']:.4g} -> {imp['heldout_mae_after']:.4g} {unit} held out.")
    else:
        s.append("Not fitted alone (below the top candidates).")
    return " ".join(s)


def _fmt_parameter(name: str, value, uncertainty: dict) -> str:
    """``name=value``, with +- the marginal standard error where the report has one."""
    se = uncertainty.get(name + "_se_marginal")

    def sig(x):  # four significant figures: a 2e-6 s^2 spool coefficient keeps its digits
        x = np.asarray(x, float)
        return float(f"{x:.4g}") if x.ndim == 0 else [float(f"{v:.4g}") for v in x.ravel()]

    if se is None:
        return f"{name}={sig(value)}"
    return f"{name}={sig(value)} +- {sig(se)}"


def report_markdown(rep: dict) -> str:
    lines = [f"# Diagnosis of {rep['recording']}", "", f"**Conclusion: {rep['conclusion']}**", ""]
    # A concluded pair's magnitudes are those of its joint fit; the table below gives each
    # effect's fit alone where it had one.
    joint = next((f["given"] for f in rep["findings"] if f.get("given", {}).get("test", {}).get("accepted")
                  and "+".join(f["given"]["effects"]) == rep["conclusion"]), None)
    if joint is not None:
        lines += ["Fitted together: " + ", ".join(_fmt_parameter(k, v, {}) for e in joint["effects"]
                                                  for k, v in joint["parameters"][e].items()), ""]
    lines += ["## Baseline (nominal fit)", ""] + ([f"Model: {rep['baseline']['model']}.", ""]
                                                  if "model" in rep["baseline"] else [])
    scores = rep["baseline"].get("orifice_model_scores") or {}
    if scores:
        lines += ["Orifice model chosen on the fitted vessel tests (mean squared residual over the noise, thesis "
                  "tables): " + ", ".join(f"{n} {'failed' if v is None else f'{v:.3g}'}" for n, v in
                                          sorted(scores.items(), key=lambda kv: np.inf if kv[1] is None else kv[1]))
                  + ".", ""]
    lines += ["| signal | median MAE |", "|---|---|"]
    for k, v in rep["baseline"]["summary"].items():
        lines.append(f"| {k} | {v['mae']:.4g} {SIGNAL_UNITS.get(k, '')} |")
    lines += ["", "## Where the nominal model misses", "", "| test | signal | t (s) | regime | RMS / noise |",
              "|---|---|---|---|---|"]
    for m in rep["mismatch"][:15]:
        lines.append(f"| {m['test']} | {m['signal']} | {m['t_start']:.2f}-{m['t_end']:.2f} | {m['regime']} | {m['score']:.1f} |")
    lines += ["", "## Candidates", "", "| rank | effect | score | accepted | parameters |", "|---|---|---|---|---|"]
    for f in rep["findings"]:
        pars = ", ".join(_fmt_parameter(k, v, f.get("uncertainty", {})) for k, v in f.get("parameters", {}).items())
        if f.get("derived"):
            pars += " (" + ", ".join(f"{k}={v:.4g}" for k, v in f["derived"].items()) + ")"
        lines.append(f"| {f['rank']} | {f['effect']} | {f.get('score', float('nan')):.1f} | {f['accepted']} | {pars} |")
    lines += ["", "## Evidence", ""]
    for f in rep["findings"]:
        if f.get("evidence"):
            lines.append(f"- **{f['effect']}**: {f['evidence']}")
    lines += ["", f"Runtime {rep['seconds']:.0f} s.", ""]
    return "\n".join(lines)


def _plots(out, rec, sims_nom, sims_after, mismatch, ranking, conclusion, held):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from .plots import save

    fig, ax = plt.subplots(figsize=(7, 4))
    names = [r["effect"] for r in ranking][::-1]
    ax.barh(names, [max(r["z"], 0.1) for r in ranking][::-1], color="tab:blue")
    ax.set_xscale("log")
    ax.set_xlabel("score z (log)")
    ax.set_title(f"candidate ranking; conclusion: {conclusion}")
    save(fig, out / "ranking.png")
    # Located windows: residual of the worst tests, windows shaded.
    worst = []
    for m in mismatch:
        if (m["test"], m["signal"]) not in worst:
            worst.append((m["test"], m["signal"]))
        if len(worst) >= 4:
            break
    if worst:
        fig, axes = plt.subplots(len(worst), 1, figsize=(8, 2.2 * len(worst)), squeeze=False)
        for ax, (tid, sig) in zip(axes[:, 0], worst):
            d = rec.tests[tid].data
            ax.plot(d["t"], np.asarray(sims_nom[tid][sig]) - d[sig], lw=0.7, label="nominal")
            if sims_after:
                ax.plot(d["t"], np.asarray(sims_after[tid][sig]) - d[sig], lw=0.7, label=f"+ {conclusion}")
            for m in mismatch:
                if m["test"] == tid and m["signal"] == sig:
                    ax.axvspan(m["t_start"], m["t_end"], color="tab:red", alpha=0.15)
            ax.set_ylabel(f"{sig} residual ({SIGNAL_UNITS.get(sig, '')})")
            ax.set_title(f"{tid}{' (held out)' if tid in held else ''}", fontsize=8)
            ax.legend(fontsize=7)
        axes[-1, 0].set_xlabel("t (s)")
        save(fig, out / "mismatch.png")
    if sims_after:
        # Before/after on the held-out test the conclusion improves most.
        best, gain = None, 0.0
        for tid in held or list(rec.tests):
            for sig, y in measured(rec.tests[tid]).items():
                b = np.mean(np.abs(np.asarray(sims_nom[tid][sig]) - y))
                a = np.mean(np.abs(np.asarray(sims_after[tid][sig]) - y))
                if b > 0 and (b - a) / b > gain:
                    best, gain = (tid, sig), (b - a) / b
        if best:
            tid, sig = best
            d = rec.tests[tid].data
            fig, ax = plt.subplots(figsize=(8, 3.5))
            ax.plot(d["t"], d[sig], "k", lw=0.6, label="measured")
            ax.plot(d["t"], sims_nom[tid][sig], lw=0.8, label="nominal")
            ax.plot(d["t"], sims_after[tid][sig], lw=0.8, label=f"+ {conclusion}")
            ax.set_xlabel("t (s)")
            ax.set_ylabel(f"{sig} ({SIGNAL_UNITS.get(sig, '')})")
            ax.set_title(f"{tid}: before / after ({100 * gain:.0f} % lower MAE)")
            ax.legend(fontsize=8)
            save(fig, out / "before_after.png")


def run_diagnose_cli(args):
    from .signals import read_cycles

    rec = read_cycles(args.file, getattr(args, "cycles", 1))
    out = Path(args.out)
    if (out / "report.json").exists() and not getattr(args, "force", False):
        raise SystemExit(f"kneeid diagnose: {out / 'report.json'} exists (use --force to replace it)")
    log = lambda s: print(s, flush=True)
    diagnose(rec, out, candidates=args.candidates, top=args.top, rivals=args.rivals, alpha=args.alpha, max_steps=args.max_steps,
             candidate_steps=args.candidate_steps, profile_steps=args.profile_steps,
             drop_steps=args.drop_steps, pair_steps=args.pair_steps, screen_steps=args.screen_steps, cold=not args.no_cold, log=log,
             plots=not args.no_plots)


__all__ = ["diagnose", "nominal_fit", "NominalFit", "simulate_whole", "diagnosis_split", "locate_mismatch", "regime",
           "score_candidates", "further_candidates",
           "profile_start", "cold_start",
           "null_refit",
           "correlation_factor", "report_markdown",
           "NOMINAL_GROUPS"]
