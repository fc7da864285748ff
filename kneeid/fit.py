"""Identification: fit the circuit's trainable leaves to recorded tests through diffrax.

* :class:`Parametrisation` -- which leaves are trained (by group name) and how each maps to
  an unconstrained, well-scaled vector: areas and friction forces on a log scale (so 1e-7 m^2
  and 40 N train together), b in (0, P_cr], a in (min P_d/P_u, 1], beta in (0, 1], Cd in
  (0, 1) through a sigmoid, the neutral command as 5 V + 0.1 V * theta (Table 4.2 bounds).
  Table entries that are zero (closed paths) stay zero.
* :func:`make_windows` -- multiple shooting: tests cut into windows started from measured
  states, so a long free-rod test cannot drift the way the thesis's integrated model did.
* :func:`fit` -- Levenberg-Marquardt (optimistix, forward-mode Jacobian) on the residuals of
  all windows of all tests at once, ``vmap``ped per configuration; or Adam (optax). Runs in
  chunks with a checkpoint after each and a progress line; failed solves are reported by test.
"""

import dataclasses
import json
import time
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .batch import inputs_from_test, map_tests, measured, over_devices, stack, with_supply_estimate
from .circuit import SIGNALS, Circuit, SolverSettings, TestInputs, simulate_sensitivities
from .gas import P_ATM, P_CR
from .recording import Recording
from .signals import cycles_used, noise_level
from .valve import PATHS

GROUPS = ("valve.A_eff", "valve.b", "valve.a", "valve.beta", "valve.cd", "valve.u_neutral", "valve.cracking_pressure",
          "cylinder.dead_volumes", "cylinder.stroke", "friction", "friction.levels", "vessel.dead_volume", "effects")
#: Lower bound of the cracking ratio: P_atm / P_supply (Table 4.2, min P_d/P_u).
A_MIN = P_ATM / 7.0e5
_FRICTION_FIELDS = ("F_sf", "F_cf", "C_vf", "xdot_s", "delta")
#: Physical limits of the Stribeck parameters (Eq 4.7), in SI: forces up to 10 kN (about 8x
#: the DNC-50's thrust at 7 bar), a Stribeck velocity of 0.1 mm/s to 1 m/s and an exponent of
#: 0.25 to 4 (0.5-2 in Armstrong-Helouvry, Dupont and Canudas de Wit, Automatica 30 (1994)).
#: Without them a fit on tests at a narrow band of speeds can run the curve off to xdot_s,
#: delta -> inf (measured on the Zillen PK recordings: delta 166, xdot_s inf, then NaN
#: Jacobians).
FRICTION_BOUNDS = {"F_sf": (1e-3, 1e4), "F_cf": (1e-3, 1e4), "C_vf": (1e-6, 1e5), "xdot_s": (1e-4, 1.0),
                   "delta": (0.25, 4.0)}


def _sig(x):
    return 1.0 / (1.0 + jnp.exp(-x))


def _logit(p):
    p = np.clip(p, 1e-9, 1 - 1e-9)
    return np.log(p / (1 - p))


@dataclasses.dataclass(frozen=True)
class _Leaf:
    name: str
    get: callable
    kind: str            # log | clip_b | clip_a | clip01 | sigmoid01 | affine
    mask: np.ndarray     # which entries train
    scale: float = 1.0
    box: tuple | None = None  # physical (lo, hi) of a "log" leaf, enforced as a box on theta


def model_groups(circuit: Circuit, groups) -> tuple:
    """``groups`` less the table columns the circuit's flow function does not read (Table 4.2:
    theoretical A_eff only, ISO 6358 A_eff and b): those are not parameters of the model and
    are never trained."""
    cols = set(circuit.valve.flow.table_parameters)
    return tuple(g for g in groups if not (g in ("valve.b", "valve.a", "valve.beta") and g[6:] not in cols))


class Parametrisation:
    """Map between a circuit's trained leaves and an unconstrained vector theta."""

    def __init__(self, circuit: Circuit, groups=("valve.A_eff", "valve.b", "valve.beta", "friction",
                                                 "cylinder.dead_volumes"), table_entries: dict | None = None):
        """``table_entries``: leaf name ("valve.A_inlet.b") -> boolean mask over the command
        grid, restricting that table's trained entries (to the open ones among them)."""
        unknown = set(groups) - set(GROUPS)
        if unknown:
            raise ValueError(f"unknown parameter groups {sorted(unknown)}; choose from {GROUPS}")
        leaves = []
        v = circuit.valve
        open_ = {p: np.asarray(getattr(v, p).A_eff) > 0 for p in PATHS}
        table_entries = table_entries or {}
        groups = model_groups(circuit, groups)
        self.groups = groups
        for p in PATHS:
            if "valve.A_eff" in groups:
                leaves.append(_Leaf(f"valve.{p}.A_eff", lambda c, p=p: getattr(c.valve, p).A_eff, "log",
                                    open_[p] & table_entries.get(f"valve.{p}.A_eff", True), 1e-5))
            if "valve.b" in groups:
                leaves.append(_Leaf(f"valve.{p}.b", lambda c, p=p: getattr(c.valve, p).b, "clip_b",
                                    open_[p] & table_entries.get(f"valve.{p}.b", True), 0.1))
            if "valve.a" in groups:
                leaves.append(_Leaf(f"valve.{p}.a", lambda c, p=p: getattr(c.valve, p).a, "clip_a",
                                    open_[p] & table_entries.get(f"valve.{p}.a", True), 0.1))
            if "valve.beta" in groups:
                leaves.append(_Leaf(f"valve.{p}.beta", lambda c, p=p: getattr(c.valve, p).beta, "clip01",
                                    open_[p] & table_entries.get(f"valve.{p}.beta", True), 0.1))
        if "valve.cd" in groups and hasattr(v.cd, "value"):
            leaves.append(_Leaf("valve.Cd", lambda c: c.valve.cd.value, "sigmoid01", np.ones((), bool)))
        if "valve.cracking_pressure" in groups and hasattr(v.flow, "cracking_pressure"):
            leaves.append(_Leaf("valve.cracking_pressure", lambda c: c.valve.flow.cracking_pressure, "clip_dp",
                                np.ones((), bool), 1e3))
        if "valve.u_neutral" in groups:
            leaves.append(_Leaf("valve.u_neutral", lambda c: c.valve.u_neutral, "affine", np.ones((), bool), 0.1))
        if "cylinder.dead_volumes" in groups:
            leaves.append(_Leaf("cylinder.V_0A", lambda c: c.cylinder.V_0A, "log", np.ones((), bool), 1e-5))
            leaves.append(_Leaf("cylinder.V_0B", lambda c: c.cylinder.V_0B, "log", np.ones((), bool), 1e-5))
        if "cylinder.stroke" in groups:
            # Where the piston rests on its end stops (x = +-L/2, Table I.1's 160 mm): a rig's
            # stroke differs from the catalogue's by its tolerance, and its stops' compliance
            # from this model's (1e8 N/m, 10 um at 1 kN). With the x sensor's offset the two
            # place both stops. Held within +-5 mm.
            leaves.append(_Leaf("cylinder.stroke", lambda c: c.cylinder.stroke, "log", np.ones((), bool), 1.0,
                                (0.155, 0.165)))
        if "friction" in groups:
            for d in ("positive", "negative"):
                for f in _FRICTION_FIELDS:
                    leaves.append(_Leaf(f"friction.{d}.{f}", lambda c, d=d, f=f: getattr(getattr(c.friction, d), f),
                                        "log", np.ones((), bool), 1.0, FRICTION_BOUNDS[f]))
        if "friction.levels" in groups and "friction" not in groups:
            # Only the force levels (F_sf, F_cf) per direction: what tests at a single speed can
            # determine (their split is then fixed by the damping, not by the data).
            for d in ("positive", "negative"):
                for f in ("F_sf", "F_cf"):
                    leaves.append(_Leaf(f"friction.{d}.{f}", lambda c, d=d, f=f: getattr(getattr(c.friction, d), f),
                                        "log", np.ones((), bool), 1.0, FRICTION_BOUNDS[f]))
        if "vessel.dead_volume" in groups:
            leaves.append(_Leaf("vessel.dead_volume", lambda c: c.vessel.dead_volume, "log", np.ones((), bool), 1e-6))
        self.effect_configurations = {}
        #: Per effect leaf and configuration, the entries that can change that configuration's
        #: signals (:meth:`kneeid.effects.AbstractEffect.relevant_entries`; None: all).
        self.effect_entries = {}
        if "effects" in groups:
            for i, e in enumerate(circuit.effects):
                for fld, (kind, scale) in e.parameters.items():
                    name = f"effects.{e.name}.{fld}"
                    shape = np.shape(np.asarray(getattr(e, fld)))
                    leaves.append(_Leaf(name, lambda c, i=i, f=fld: getattr(c.effects[i], f), kind,
                                        np.ones(shape, bool), scale))
                    self.effect_configurations[name] = tuple(e.configurations)
                    self.effect_entries[name] = {conf: e.relevant_entries(fld, conf) for conf in e.configurations}
        self.leaves = leaves = [lf for lf in leaves if np.any(lf.mask)]
        self.sizes = [int(np.sum(lf.mask)) for lf in leaves]
        self.offsets = np.concatenate([[0], np.cumsum(self.sizes)]).astype(int)
        self.u_grid = np.asarray(circuit.valve.u_grid)

    def relevant(self, configuration: str, u_values, u_shift: float = 0.0, min_weight: float = 0.05,
                 channel: int | None = None) -> np.ndarray:
        """Indices of theta that a test of ``configuration`` driven by commands ``u_values``
        can inform: table entries whose linear-interpolation weight at some visited command is
        at least ``min_weight`` (weaker ties are not identifiable and stay held), and the
        global leaves that configuration uses. A vessel test on ``channel`` (0: A, 1: B)
        informs only that channel's two paths (Eq 4.20 has one port): the other channel's
        entries are left out, since their columns of its Jacobian are zero and carrying them
        through the forward sensitivities costs as much as a column that is not."""
        other = {0: "valve.B_", 1: "valve.A_"}.get(channel) if configuration == "vessel" else None
        u = np.unique(np.round(np.asarray(u_values) - u_shift, 4))
        step = self.u_grid[1] - self.u_grid[0]
        pos = np.clip((u - self.u_grid[0]) / step, 0, len(self.u_grid) - 1)
        lo = np.floor(pos).astype(int)
        frac = pos - lo
        near = np.zeros(len(self.u_grid), bool)
        near[lo[1 - frac >= min_weight]] = True
        hi = np.minimum(lo + 1, len(self.u_grid) - 1)
        near[hi[frac >= min_weight]] = True
        out = []
        for lf, off, n in zip(self.leaves, self.offsets[:-1], self.sizes):
            if lf.name.startswith("effects."):
                if configuration in self.effect_configurations[lf.name]:
                    keep = self.effect_entries[lf.name][configuration]
                    keep = np.ones(n, bool) if keep is None else np.broadcast_to(keep, lf.mask.shape)[lf.mask]
                    out += [off + j for j in np.flatnonzero(keep)]
                continue
            if lf.name.startswith("valve.") and configuration == "cylinder_driven":
                continue
            if other is not None and lf.name.startswith(other):
                continue
            if lf.name.startswith("valve.") and np.ndim(lf.mask) == 1:
                entries = np.flatnonzero(lf.mask)
                out += [off + j for j, k in enumerate(entries) if near[k]]
            elif lf.name.startswith("valve.") and configuration != "cylinder_driven":
                out.append(off)
            elif lf.name.startswith("vessel.") and configuration == "vessel":
                out.append(off)
            elif (lf.name.startswith("cylinder.") or lf.name.startswith("friction.")) and configuration != "vessel":
                if lf.name.startswith("friction.") and configuration == "cylinder_fixed":
                    continue
                out.append(off)
        return np.asarray(out, dtype=int)

    #: Box bounds of the clipped kinds (Table 4.2). b, a and beta are affine in theta and
    #: clipped to their bounds: their identified values often sit on a bound (b = 0: never
    #: choked; a = 1: no cracking; beta = 1), where a sigmoid would have a vanishing gradient.
    _BOX = {"clip_b": (0.0, P_CR), "clip_a": (A_MIN, 1.0), "clip01": (0.0, 1.0), "clip_dp": (0.0, 1.0e5),
            "nonneg": (0.0, np.inf)}

    # forward transforms (theta -> physical) on the trained entries
    @staticmethod
    def _to_phys(kind, th, scale):
        if kind in Parametrisation._BOX:
            # Clipped value with the gradient of the identity ("straight-through"): a leaf at
            # its bound keeps a gradient that can pull it back inside (a plain clip would
            # leave it dead there). SparseLM also projects theta onto the box each step.
            lo, hi = Parametrisation._BOX[kind]
            x = scale * th
            return x + jax.lax.stop_gradient(jnp.clip(x, lo, hi) - x)
        if kind == "log":
            return scale * jnp.exp(th)
        if kind == "sigmoid01":
            return _sig(th)
        if kind == "affine0":
            return scale * th
        return 5.0 + scale * th

    @staticmethod
    def _to_theta(kind, x, scale):
        x = np.asarray(x, dtype=float)
        if kind in Parametrisation._BOX:
            lo, hi = Parametrisation._BOX[kind]
            return np.clip(x, lo, hi) / scale
        if kind == "log":
            return np.log(np.maximum(x, 1e-30) / scale)
        if kind == "sigmoid01":
            return _logit(np.clip(x, 1e-6, 1 - 1e-6))
        if kind == "affine0":
            return x / scale
        return (x - 5.0) / scale

    def pack(self, circuit: Circuit) -> jnp.ndarray:
        parts = []
        for lf in self.leaves:
            x = np.asarray(lf.get(circuit))
            if lf.box is not None:
                x = np.clip(x, *lf.box)
            parts.append(np.atleast_1d(self._to_theta(lf.kind, x, lf.scale))[np.atleast_1d(lf.mask)])
        return jnp.asarray(np.concatenate(parts) if parts else np.zeros(0))

    def unpack(self, theta, circuit: Circuit) -> Circuit:
        new = []
        i = 0
        for lf, n in zip(self.leaves, self.sizes):
            old = jnp.asarray(lf.get(circuit))
            vals = self._to_phys(lf.kind, theta[i:i + n], lf.scale)
            if old.ndim == 0:
                new.append(vals[0])
            else:
                idx = np.flatnonzero(lf.mask)
                new.append(old.at[idx].set(vals))
            i += n
        getters = [lf.get for lf in self.leaves]
        return eqx.tree_at(lambda c: [g(c) for g in getters], circuit, new)

    #: Prior standard deviation of a table's second difference along the command grid, in
    #: theta units: 0.5 in log A_eff, 0.1 in b, a and beta.
    _SMOOTH_SD = {"log": 0.5, "clip_b": 1.0, "clip_a": 1.0, "clip01": 1.0}

    def smoothness_matrix(self) -> np.ndarray:
        """Q (P x P) of the table smoothness prior 1/2 d^T Q d = 1/2 sum ((d_{k-1} - 2 d_k +
        d_{k+1}) / sd)^2 over neighbouring open entries of each trained table, d the correction
        to the start (:class:`SparseLM`). It is weak against any data (data curvatures are
        1e3-1e8 in these units) and carries the neighbours' corrections into the entries no
        test visits (they are still reported undetermined)."""
        P = int(self.offsets[-1])
        Q = np.zeros((P, P))
        for (i, j, k), w in self.smoothness_stencils():
            d = np.zeros(P)
            d[i], d[j], d[k] = 1.0, -2.0, 1.0
            Q += w * np.outer(d, d)
        return Q

    def smoothness_stencils(self) -> list:
        """The terms of :meth:`smoothness_matrix`: ((i, j, k), weight) per second difference
        theta_i - 2 theta_j + theta_k of neighbouring open entries of one table."""
        out = []
        for lf, off, n in zip(self.leaves, self.offsets[:-1], self.sizes):
            if np.ndim(lf.mask) != 1 or lf.kind not in self._SMOOTH_SD:
                continue
            entries = np.flatnonzero(lf.mask)
            w = 1.0 / self._SMOOTH_SD[lf.kind] ** 2
            for j in range(1, len(entries) - 1):
                if entries[j + 1] - entries[j - 1] == 2:
                    out.append(((off + j - 1, off + j, off + j + 1), w))
        return out

    def signature(self) -> tuple:
        """Hashable description of the parametrisation (leaves, kinds, scales, masks)."""
        return tuple((lf.name, lf.kind, lf.scale, np.asarray(lf.mask).tobytes()) for lf in self.leaves)

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Box bounds of theta (-inf / inf where unbounded), for projected steps."""
        lo, hi = [], []
        for lf, n in zip(self.leaves, self.sizes):
            if lf.box is not None:  # "log": theta = log(x / scale)
                b = tuple(np.log(np.asarray(lf.box, float) / lf.scale))
                lo += [b[0]] * n
                hi += [b[1]] * n
                continue
            b = self._BOX.get(lf.kind, (-np.inf * lf.scale, np.inf * lf.scale))
            lo += [b[0] / lf.scale] * n
            hi += [b[1] / lf.scale] * n
        return np.asarray(lo, float), np.asarray(hi, float)

    def names(self) -> list[str]:
        out = []
        for lf in self.leaves:
            if np.ndim(lf.mask) == 0:
                out.append(lf.name)
            else:
                out += [f"{lf.name}[{k}]" for k in np.flatnonzero(lf.mask)]
        return out


@dataclasses.dataclass
class WindowBatch:
    """Windows of one configuration, stacked: inputs (TestInputs batched), measured signals
    (dict name -> (W, N)), mask (W, N) and the test id of each window."""

    configuration: str
    inputs: TestInputs
    targets: dict
    mask: np.ndarray
    test_ids: list
    commands: list = dataclasses.field(default_factory=list)
    index: np.ndarray | None = None
    window_ids: list = dataclasses.field(default_factory=list)
    #: False on padding windows (copies with an empty mask that fill the last chunk of
    #: :func:`chunk_windows` to the common shape); None: every window is real.
    real: np.ndarray | None = None


def _window_tests(test, window: float | None, min_motion: float):
    """Split a recorded test into sub-tests of ``window`` seconds (None: whole test). Windows
    of the free rod with neither motion nor a command change carry almost no information and
    are dropped, but for the first at each end of the test's travel: where the piston rests
    on an end stop it shows where that stop is (the stroke, with the x sensor's offset)."""
    test = with_supply_estimate(test)
    t = test.data["t"]
    if window is None or t[-1] - t[0] <= window * 1.5:
        return [test]
    fs = 1.0 / float(np.median(np.diff(t)))
    n = int(round(window * fs))
    out = []
    rests = set()
    for k, start in enumerate(range(0, len(t) - n // 2, n)):
        sl = slice(start, min(start + n, len(t)))
        data = {key: v[sl] for key, v in test.data.items()}
        if test.configuration == "cylinder_free":
            moving = np.ptp(data["x"]) > min_motion
            stepped = "u" in data and np.ptp(data["u"]) > 1e-6
            if not (moving or stepped):
                x_all, x_w = test.data["x"], float(np.mean(data["x"]))
                end = ("hi" if x_w > np.max(x_all) - min_motion else "lo" if x_w < np.min(x_all) + min_motion
                       else None)
                if end is None or end in rests:
                    continue
                rests.add(end)
        sub = dataclasses.replace(test, test_id=f"{test.test_id}#{k}", data=data)
        out.append(sub)
    return out


_N_VELOCITY = 11


def _initial_velocity(t, x) -> tuple[float, float]:
    """Velocity (m/s) at ``t[0]`` from the first 11 position samples: the derivative at the
    first sample of their least-squares parabola (a line's slope is the velocity at the
    middle of the samples, off by the acceleration times half their span -- 0.1 m/s after an
    end-stop release at 200 Hz). Also returns the estimate's own uncertainty beyond noise: the
    larger of that curvature correction and the disagreement with the parabola of the first 5
    samples (a parabola does not follow an impact or a violent start)."""
    m = min(len(t), _N_VELOCITY)
    tt = np.asarray(t[:m], float) - float(t[0])
    xx = np.asarray(x[:m], float)
    if m < 6:
        return (float((xx[-1] - xx[0]) / tt[-1]) if m > 1 and tt[-1] > 0 else 0.0), 0.0
    v = float(np.polyfit(tt, xx, 2)[1])
    v_line = float(np.polyfit(tt, xx, 1)[0])
    v_short = float(np.polyfit(tt[:5], xx[:5], 2)[1])
    return v, max(abs(v - v_line), abs(v - v_short))


def _window_inputs(sub) -> TestInputs:
    """Inputs of one window; a free-rod window also starts from the measured velocity
    (:func:`_initial_velocity`)."""
    inp = inputs_from_test(sub)
    if sub.configuration == "cylinder_free":
        init = np.asarray(inp.initial).copy()
        init[3] = _initial_velocity(sub.data["t"], sub.data["x"])[0]
        return eqx.tree_at(lambda i: i.initial, inp, jnp.asarray(init))
    return inp


def make_windows(rec: Recording, test_ids, window: float | None = 1.0, residual_rate: float = 100.0,
                 min_motion: float = 1e-3) -> list[WindowBatch]:
    """Cut the tests into windows (multiple shooting) and stack them per configuration.

    Vessel tests are simulated whole (one state, cheap); cylinder tests in windows of
    ``window`` s from measured states. Residuals are taken at about ``residual_rate`` Hz."""
    by_conf = {}
    for tid in test_ids:
        test = rec.tests[tid]
        w = None if test.configuration in ("vessel", "cylinder_driven") else window
        for sub in _window_tests(test, w, min_motion):
            by_conf.setdefault((test.configuration, len(sub.data["t"])), []).append((tid, sub))
    batches = []
    for (conf, _), items in sorted(by_conf.items()):
        ins, tg, ids, cmds, wids = [], [], [], [], []
        for tid, sub in items:
            inp = _window_inputs(sub)
            ins.append(inp)
            tg.append(measured(sub))
            ids.append(tid)
            wids.append(sub.test_id)
            cmds.append(np.unique(np.asarray(inp.u_hold)))
        stacked, mask = stack(ins)
        n = mask.shape[1]
        targets = {}
        for name in SIGNALS[conf]:
            if all(name in g for g in tg):
                targets[name] = np.stack([np.pad(g[name], (0, n - len(g[name])), mode="edge") for g in tg])
        fs = 1.0 / float(np.median(np.diff(np.asarray(stacked.t[0]))))
        stride = max(1, int(round(fs / residual_rate)))
        sub_mask = np.zeros_like(mask)
        sub_mask[:, ::stride] = True
        mask = mask & sub_mask
        batches.append(WindowBatch(conf, stacked, targets, mask, ids, cmds, window_ids=wids))
    return batches


def chunk_windows(batches: list[WindowBatch], circuit: Circuit, settings: SolverSettings,
                  size: int = 16) -> list[WindowBatch]:
    """Split each batch of more than ``size`` windows into chunks of at most ``size`` windows of
    similar cost (accepted solver steps of one simulation with ``circuit``), the last chunk
    padded with empty-mask copies, so every chunk has one shape (one compilation).

    A ``vmap``ped adaptive solve steps all its windows in lockstep until the slowest is done:
    on the bundled data's 112 free-rod windows the step counts range from 107 to 3 672
    (lockstep efficiency 0.27), and the forward-sensitivity Jacobian of the batch took 35 s
    at once against 12 s in sorted chunks of 16 (8: 12.0 s, 32: 12.5 s)."""
    out = []
    for b in batches:
        N = len(b.window_ids)
        if N <= size:
            out.append(b)
            continue
        size_b = -(-N // -(-N // size))  # as even as the chunk count allows: 68 -> 5 x 14
        n_dev = jax.local_device_count()
        size_b = -(-size_b // n_dev) * n_dev  # each device an equal share (kneeid.batch.over_devices)
        sim = _batched_simulator(b.configuration, settings)
        take = lambda idx: jax.tree_util.tree_map(lambda x: x[idx], b.inputs)
        pad = lambda idx: np.concatenate([idx, np.repeat(idx[-1:], size_b - len(idx))])
        steps = np.zeros(N)
        for i in range(0, N, size_b):
            idx = np.arange(i, min(i + size_b, N))
            n = np.asarray(sim(circuit, take(pad(idx))).num_steps)[:len(idx)]
            steps[idx] = np.where(np.isfinite(n), n, np.inf)
        order = np.argsort(steps, kind="stable")
        for i in range(0, N, size_b):
            real = order[i:i + size_b]
            idx = pad(real)
            is_real = np.arange(size_b) < len(real)
            out.append(WindowBatch(
                b.configuration, take(idx), {k: v[idx] for k, v in b.targets.items()},
                b.mask[idx] & is_real[:, None], [b.test_ids[j] for j in idx],
                [b.commands[j] for j in idx] if b.commands else [],
                window_ids=[b.window_ids[j] for j in idx], real=is_real))
    return out


def _sigmas(rec: Recording, test_ids) -> dict:
    """Per-signal normalisation: the median over tests of the estimated noise level (with a
    floor: 100 Pa, 5 um, 0.5 N)."""
    floors = {"p_vessel": 100.0, "p_A": 100.0, "p_B": 100.0, "x": 5e-6, "F": 0.5}
    acc = {}
    for tid in test_ids:
        for name, y in measured(rec.tests[tid]).items():
            acc.setdefault(name, []).append(noise_level(y))
    return {k: max(float(np.median(v)), floors[k]) for k, v in acc.items()}


def residual_function(param: Parametrisation, base: Circuit, batches: list[WindowBatch], sigmas: dict,
                      settings: SolverSettings):
    """r(theta): normalised residuals of every window, concatenated (masked entries are 0)."""
    def residuals(theta, args=None):
        c = param.unpack(theta, base)
        out = []
        for b in batches:
            sims = jax.vmap(lambda i: c.simulate(b.configuration, i, settings))(b.inputs)
            for name, y in b.targets.items():
                r = (sims.signals[name] - y) / sigmas[name]
                out.append(jnp.where(b.mask, r, 0.0).ravel())
        return jnp.concatenate(out)
    return residuals


def solve_report(param, base, batches, settings, theta) -> list[dict]:
    """Which windows' solves failed (test id, diffrax's message)."""
    import diffrax

    c = param.unpack(theta, base)
    bad = []
    for b in batches:
        sims = jax.vmap(lambda i: c.simulate(b.configuration, i, settings))(b.inputs)
        codes = np.asarray(sims.result)
        for k, code in enumerate(codes):
            if int(code) != 0:
                bad.append({"test": b.test_ids[k], "solver": diffrax.RESULTS._index_to_message[int(code)].splitlines()[0]})
    return bad


_SIMULATORS: dict = {}


def _batched_simulator(conf: str, settings: SolverSettings):
    """One jitted, batched (:func:`kneeid.batch.map_tests`) simulator per configuration and
    solver settings, kept for the process: the circuit is an argument, not a constant, so new
    parameters (every stage of a fit, every model of a comparison) reuse the compiled code for
    batches of equal shape."""
    key = (conf, settings.solver, settings.rtol, settings.atol, settings.dt0, settings.max_steps, settings.adjoint,
           settings.checkpoints)
    if key not in _SIMULATORS:
        # (a driven rod with an effect state is not split: see _window_functions)
        _SIMULATORS[key] = over_devices(jax.jit(map_tests(lambda c, i: c.simulate(conf, i, settings))), (None, 0),
                                        split=conf != "cylinder_driven")
    return _SIMULATORS[key]


_INIT_FNS: dict = {}


def _initial_state_block(conf: str, names: tuple, settings: SolverSettings):
    """Jitted, vmapped (residual, Jacobian) of the first seconds of tests with respect to
    their initial-state corrections (forward sensitivities, as the fit's window states)."""
    key = (conf, names, settings)
    if key not in _INIT_FNS:
        n_loc = _N_STATES[conf]
        scale = jnp.asarray(_STATE_SCALE[:n_loc])

        def block(z, c, inputs, targets, mask, sig):
            base = c.sensed_initial(conf, inputs, targets)

            def build(s):
                return c, eqx.tree_at(lambda i: i.initial, inputs, base.at[:n_loc].add(scale * s))

            sim, jac = simulate_sensitivities(build, z, conf, settings)
            res = jnp.concatenate([jnp.where(mask, (sim.signals[k] - targets[k]) / sig[k], 0.0) for k in names])
            J = jnp.concatenate([jnp.where(mask[:, None], jac[k] / sig[k], 0.0) for k in names])
            return res, J, sim.result

        axes = (0, None, 0, 0, 0, 0)
        _INIT_FNS[key] = over_devices(jax.jit(jax.vmap(block, in_axes=axes)), axes)
    return _INIT_FNS[key]


@eqx.filter_jit
def _sensed_initials(circuit: Circuit, conf: str, inputs: TestInputs, targets: dict) -> jax.Array:
    """:meth:`Circuit.sensed_initial` of a batch of tests (``inputs``, ``targets`` stacked)."""
    return jax.vmap(lambda i, tg: circuit.sensed_initial(conf, i, tg))(inputs, targets)


def estimate_initial_states(circuit: Circuit, rec: Recording, test_ids, horizon: float = 0.5,
                            iterations: int = 6, settings: SolverSettings | None = None, log=None) -> dict:
    """Initial states for whole-test simulations, estimated from each test's first ``horizon``
    seconds: test id -> initial vector ([p_vessel or p_A, p_B, x, v], as ``TestInputs.initial``).

    The recorded first sample carries the sensor's noise (and offset) into the state, and a
    free rod's position is an integrator: a 10 um error there stays in x for the whole test
    (measured on the bundled 2 Hz free-rod sine with the true parameters: x MAE 5.4x the noise
    floor from the first sample, 0.66x from the estimate). As in prediction-error practice
    (Ljung, *System Identification*, 2nd ed., section 7.2; MATLAB's ``compare`` estimates
    them by default) the initial state is a nuisance estimated from the data: Gauss-Newton on
    the normalised residuals of the first ``horizon`` s (forward sensitivities), with the
    window states' prior (3 noise levels about the measured value) and a damping that only
    accepts decreasing steps. The parameters are not touched. Driven tests have no state."""
    settings = FIT_SETTINGS if settings is None else settings
    out = {}
    by_conf = {}
    for tid in test_ids:
        conf = rec.tests[tid].configuration
        if _N_STATES.get(conf, 0):
            by_conf.setdefault(conf, []).append(tid)
    for conf, ids in sorted(by_conf.items()):
        n_loc = _N_STATES[conf]
        subs, sig_rows = [], []
        for tid in ids:
            test = with_supply_estimate(rec.tests[tid])
            t = test.data["t"]
            n = max(2, int(np.searchsorted(t, t[0] + horizon)))
            subs.append(dataclasses.replace(test, test_id=f"{tid}#init", data={k: v[:n] for k, v in test.data.items()}))
        names = tuple(k for k in SIGNALS[conf] if all(k in measured(s) for s in subs))
        # Two starts: the first sample at rest, and (free rod) with the velocity of the first
        # samples' parabola; per test the one that fits better starts the Gauss-Newton steps
        # (after an end-stop impact the parabola is off, and the steps only go downhill).
        starts = [stack([inputs_from_test(s) for s in subs])[0]]
        inputs, mask = stack([_window_inputs(s) for s in subs])
        if conf == "cylinder_free":
            starts.append(inputs)
        N = mask.shape[1]
        targets = {k: jnp.asarray(np.stack([np.pad(measured(s)[k], (0, N - len(s.data["t"])), mode="edge")
                                            for s in subs])) for k in names}
        for tid in ids:
            y = measured(rec.tests[tid])
            sig_rows.append([max(noise_level(y[k]), 1e-12) for k in names])
        sig = {k: jnp.asarray(np.asarray(sig_rows)[:, j]) for j, k in enumerate(names)}
        dt = float(np.median(np.diff(np.asarray(inputs.t[0]))))
        prior = np.stack([_state_prior_sd(conf, {k: float(v[i]) for k, v in sig.items()}, dt)[:n_loc]
                          / _STATE_SCALE[:n_loc] for i in range(len(ids))])
        fn = _initial_state_block(conf, names, settings)
        z = np.zeros((len(ids), n_loc))
        if len(starts) > 1:
            costs = []
            for st in starts:
                res, _, result = fn(jnp.asarray(z), circuit, st, targets, jnp.asarray(mask), sig)
                costs.append(np.where(np.asarray(result) == 0, 0.5 * np.sum(np.asarray(res) ** 2, axis=1), np.inf))
            pick = np.argmin(np.stack(costs), axis=0)
            init0 = np.stack([np.asarray(starts[k].initial)[i] for i, k in enumerate(pick)])
            inputs = eqx.tree_at(lambda i: i.initial, inputs, jnp.asarray(init0))
        lam = np.full(len(ids), 1e-3)
        cost = None
        for it in range(iterations + 1):
            res, J, result = fn(jnp.asarray(z), circuit, inputs, targets, jnp.asarray(mask), sig)
            res, J = np.asarray(res), np.asarray(J)
            new_cost = 0.5 * np.sum(res**2, axis=1) + 0.5 * np.sum((z / prior) ** 2, axis=1)
            new_cost = np.where(np.asarray(result) == 0, new_cost, np.inf)
            if cost is None:
                cost, z_ok, J_ok, r_ok = new_cost, z.copy(), J, res
            else:
                better = new_cost < cost
                lam = np.where(better, lam / 3, lam * 10)
                cost = np.where(better, new_cost, cost)
                z_ok = np.where(better[:, None], z, z_ok)
                J_ok = np.where(better[:, None, None], J, J_ok)
                r_ok = np.where(better[:, None], res, r_ok)
            if it == iterations:
                break
            z = z_ok.copy()
            for i in range(len(ids)):
                A = J_ok[i].T @ J_ok[i] + np.diag(1.0 / prior[i] ** 2)
                g = J_ok[i].T @ r_ok[i] + z_ok[i] / prior[i] ** 2
                z[i] = z_ok[i] - np.linalg.solve(A + lam[i] * np.diag(np.diag(A)), g)
        init = np.array(_sensed_initials(circuit, conf, inputs, targets))
        init[:, :n_loc] += z_ok * _STATE_SCALE[:n_loc]
        for i, tid in enumerate(ids):
            out[tid] = init[i]
        if log is not None:
            log(f"  initial states of {len(ids)} {conf} tests estimated from their first {horizon:g} s")
    return out


def simulate_tests(circuit: Circuit, rec: Recording, test_ids, settings=SolverSettings(), log=None,
                   devices=None, initial_states: dict | None = None, chunk: int = 8) -> dict:
    """Whole-test simulations (no windows): test id -> signals (NumPy).

    The tests of one configuration are padded to the longest one's length with its last time
    held (:func:`kneeid.batch.stack` ``hold_time``: each solve still ends at its own last
    sample) and run as ``vmap``ped chunks of at most ``chunk`` tests whose durations are within
    a factor 1.6: a configuration compiles once per distinct chunk width, and a short test does
    not step in lockstep with a long one. (Batched by length instead, the bundled data's 22
    free-rod tests compiled five times.) With several ``devices`` (default: this process's
    local devices) each chunk is split across them (:func:`kneeid.batch.over_devices`).
    ``initial_states`` (test id -> initial vector, e.g. from :func:`estimate_initial_states`)
    replaces the first recorded sample."""
    by_conf = {}
    for tid in test_ids:
        by_conf.setdefault(rec.tests[tid].configuration, []).append(tid)
    out = {}
    done = 0
    for conf, ids in sorted(by_conf.items()):
        dur_of = lambda i: float(rec.tests[i].data["t"][-1] - rec.tests[i].data["t"][0])
        ids = sorted(ids, key=dur_of)
        dur = [dur_of(t) for t in ids]
        ins = [inputs_from_test(rec.tests[t]) for t in ids]
        if initial_states:
            ins = [eqx.tree_at(lambda i: i.initial, inp, jnp.asarray(initial_states[t], dtype=inp.initial.dtype))
                   if t in initial_states else inp for inp, t in zip(ins, ids)]
        # (a driven rod is solved on its sample grid, StepTo, which needs increasing times)
        batch, _ = stack(ins, hold_time=conf != "cylinder_driven")
        conf_settings = dataclasses.replace(settings, max_steps=max(settings.max_steps, int(20_000 * max(dur))))
        sim = _batched_simulator(conf, conf_settings)
        size = min(chunk, len(ids))
        groups, first = [], None
        for j, d in enumerate(dur):
            if first is None or d > 1.6 * first or len(groups[-1]) == size:
                groups.append([])
                first = d
            groups[-1].append(j)
        for idx in map(np.asarray, groups):
            # Each group at its own width (one compilation per distinct width): topped up,
            # the six stiff 50 s friction tests took 91 s 8 wide against 49 s 6 wide, and a
            # 20 s one 33 s 8 wide against 18 s alone.
            part = jax.tree_util.tree_map(lambda x: x[idx], batch)
            sims = sim(circuit, part, devices=devices)
            for k, j in enumerate(idx):
                tid = ids[j]
                n = len(rec.tests[tid])
                out[tid] = {name: np.asarray(v[k])[:n] for name, v in sims.signals.items()}
                out[tid]["_result"] = int(sims.result[k])
            done += len(idx)
            if log is not None:
                log(f"  simulated {done}/{len(test_ids)} tests ({conf})")
    return out


def metrics(rec: Recording, sims: dict) -> dict:
    """MAE and RMSE per test and signal (Eq 4.9)."""
    m = {}
    for tid, s in sims.items():
        m[tid] = {}
        for name, y in measured(rec.tests[tid]).items():
            r = s[name] - y
            m[tid][name] = {"mae": float(np.mean(np.abs(r))), "rmse": float(np.sqrt(np.mean(r**2)))}
    return m


@dataclasses.dataclass
class FitResult:
    circuit: Circuit
    theta: np.ndarray
    names: list
    loss_history: list
    iterations: int
    converged: bool
    seconds: float
    failures: list
    stderr: np.ndarray | None = None
    undetermined: list = dataclasses.field(default_factory=list)
    window_states: dict = dataclasses.field(default_factory=dict)


#: Solver settings of the fits. The Jacobians come from the forward sensitivity equations
#: under the same error control as the state (``simulate_sensitivities``), so the default
#: tolerance serves: with forward-mode tangents through the solve instead, 1e-8 was needed
#: (near a stiff equilibrium the tangent grew without bound at 1e-6). Measured on the SciPy
#: benchmark's fit (4 vessel tests, A_eff from 0.7 x truth): 1e-8 -> 1e-6 takes the warm fit from 26.2 s to
#: 10.4 s, same iterations, final loss 3112.0 -> 3109.6.
FIT_SETTINGS = SolverSettings(rtol=1e-6, atol=1e-6, adjoint="forward")


def fit(base: Circuit, rec: Recording, test_ids, groups=("valve.A_eff", "valve.b", "valve.beta", "friction",
        "cylinder.dead_volumes"), *, window: float | None = 1.0, residual_rate: float = 100.0,
        max_steps: int = 30, chunk: int = 5, optimizer: str = "sparse-lm", settings: SolverSettings | None = None,
        checkpoint: Path | None = None, log=print, learning_rate: float = 0.02,
        window_states: bool = True, window_init: dict | None = None, table_prior: str | bool = "start",
        table_entries: dict | None = None, extend_above: float | None = None, extend_factor: int = 5) -> FitResult:
    """Fit the ``groups`` of ``base`` to the tests ``test_ids`` of ``rec`` all at once.

    ``optimizer``: "lm" (optimistix Levenberg-Marquardt, forward-mode Jacobian) or "adam"
    (optax, reverse-mode gradients). The fit runs in chunks of ``chunk`` iterations; after each,
    theta and the loss history are written to ``checkpoint`` (npz) and a progress line logged.
    An existing checkpoint for the same parameter names is resumed. With ``window_states``
    (sparse-lm) each window's initial state is re-estimated along with the parameters.
    ``window_init`` (name -> value, e.g. ``FitResult.window_states`` of an earlier stage on
    the same windows) starts them where they were. ``table_entries`` restricts the trained
    entries of tables (:class:`Parametrisation`). ``table_prior`` (sparse-lm): "start"
    puts the table smoothness prior on the correction to the start tables (a trusted start,
    e.g. the thesis's tables, is kept where the data say nothing), "table" on the tables
    themselves between the first and last entry some test visits (a start of unknown quality:
    an entry between visited ones is interpolated from them; beyond them the correction stays
    the prior), None (or False) none. ``extend_above`` (sparse-lm): where the fit has not
    converged after ``max_steps`` iterations and its data loss is still above this many
    times half the residual count (2 L / n, 1 at the noise: the residuals are in noise
    levels), it goes on, ``max_steps`` at a time, up to ``extend_factor`` x ``max_steps``.
    Standard errors come from the Gauss-Newton curvature, conditional on the window states."""
    import optax
    import optimistix as optx

    param = Parametrisation(base, groups, table_entries)
    settings = FIT_SETTINGS if settings is None else settings
    settings = dataclasses.replace(settings, adjoint="recursive" if optimizer == "adam" else "forward")
    batches = make_windows(rec, test_ids, window, residual_rate)
    if optimizer == "sparse-lm":
        batches = chunk_windows(batches, base, settings)
    sigmas = _sigmas(rec, test_ids)
    resid = jax.jit(residual_function(param, base, batches, sigmas, settings))
    theta = param.pack(base)
    history, it, t_start, lam, done, was_converged = [], 0, time.time(), 1.0, False, False
    ck_names = None
    if checkpoint is not None and Path(checkpoint).exists():
        ck = np.load(checkpoint, allow_pickle=False)
        if list(ck["names"])[:len(param.names())] == param.names():
            theta, history, it = jnp.asarray(ck["theta"]), list(ck["history"]), int(ck["iterations"])
            ck_names = [str(n) for n in ck["names"]]
            lam = float(ck["lam"]) if "lam" in ck else lam
            done = bool(ck["finished"]) if "finished" in ck else False
            was_converged = bool(ck["converged"]) if "converged" in ck else False
            log(f"resumed from {checkpoint} at iteration {it}{' (stage finished)' if done else ''}")
    loss = lambda th: 0.5 * float(jnp.sum(resid(th) ** 2))
    n_res = int(sum(b.mask.sum() * len(b.targets) for b in batches))
    n_win = sum(len(b.test_ids) if b.real is None else int(b.real.sum()) for b in batches)
    log(f"fit: {len(theta)} parameters, {n_res} residuals in {n_win} windows ({len(batches)} batches), "
        f"optimizer {optimizer}")
    converged = False
    if optimizer == "sparse-lm":
        lmz = SparseLM(param, base, batches, sigmas, settings, window_states, table_prior)
        P = len(param.names())
        init_states = np.array([float((window_init or {}).get(n, 0.0)) for n in lmz.local_names])
        full = jnp.concatenate([jnp.asarray(theta)[:P], jnp.asarray(init_states)])
        if ck_names is not None and len(theta) > P:  # resumed with window states: matched by name
            saved = dict(zip(ck_names[P:], np.asarray(theta)[P:]))
            full = full.at[P:].set(jnp.asarray([saved.get(n, v) for n, v in zip(lmz.local_names, init_states)]))
        names = param.names() + lmz.local_names
        full, history, it, converged, lam = lmz.run(full, it if done else max_steps, log, checkpoint, names, history,
                                                    it, lam)
        # Going on while far from the noise (extend_above): max_steps is a budget for a start
        # near the answer, not a stopping rule for one far from it.
        cap = max_steps * extend_factor
        while (extend_above is not None and not done and not converged and max_steps <= it < cap
               and 2.0 * (history[-1] - lmz._prior(full)) / max(n_res, 1) > extend_above):
            ratio = 2.0 * (history[-1] - lmz._prior(full)) / max(n_res, 1)
            budget = min(it + max_steps, cap)
            log(f"  2 L / n = {ratio:.3g} after {it} iterations, above {extend_above:g}: going on to {budget}")
            stop = it
            full, history, it, converged, lam = lmz.run(full, budget, log, checkpoint, names, history, it, lam)
            if it < budget or it == stop:  # stopped by itself: converged or no decrease found
                break
        converged = was_converged if done else converged
        last = lmz.last_data
        if last is None:  # no iteration ran (a finished stage resumed)
            f, A, _ = lmz.normal_equations(full, prior=False)
        else:
            # J^T J from the last linearisation point (the end, or one accepted step before it:
            # near the optimum Gauss-Newton's J hardly changes over a step) with the data loss
            # at the end; saves one Jacobian evaluation per stage.
            th_last, f, A = last
            if not np.array_equal(th_last, np.asarray(full)):
                f = lmz.loss(full) - lmz._prior(full)
        full = lmz.fill_from_prior(full, A)
        theta = full[:P]
        failures = lmz.failures
        stderr, undetermined = _stderr_from_normal(A[:P, :P], 2 * f, n_res, param.names())
        return FitResult(param.unpack(theta, base), np.asarray(theta), param.names(), history, it, converged,
                         time.time() - t_start, failures, stderr, undetermined,
                         dict(zip(lmz.local_names, np.asarray(full[P:]).tolist())))
    if not history:
        history.append(loss(theta))
    if optimizer == "adam":
        opt = optax.adam(learning_rate)
        state = opt.init(theta)
        vg = jax.jit(jax.value_and_grad(lambda th: 0.5 * jnp.sum(resid(th) ** 2)))
    lm = optx.LevenbergMarquardt(rtol=1e-6, atol=1e-9)
    lo_b, hi_b = (jnp.asarray(b) for b in param.bounds())  # projected after each step (chunk for "lm")
    while it < max_steps:
        n = min(chunk, max_steps - it)
        if optimizer == "lm":
            sol = optx.least_squares(resid, lm, theta, max_steps=n, throw=False)
            theta = jnp.clip(sol.value, lo_b, hi_b)
            converged = bool(sol.result == optx.RESULTS.successful)
        else:
            for _ in range(n):
                val, g = vg(theta)
                upd, state = opt.update(g, state)
                theta = jnp.clip(optax.apply_updates(theta, upd), lo_b, hi_b)
        it += n
        cur = loss(theta)
        if not np.isfinite(cur):
            log("fit: loss became non-finite; keeping the last finite parameters")
            break
        history.append(cur)
        if checkpoint is not None:
            _save_checkpoint(checkpoint, theta, history, it, param.names())
        log(f"  iteration {it:4d}  loss {cur:.6g}  ({time.time() - t_start:.1f} s)")
        if converged or (len(history) > 2 and abs(history[-2] - history[-1]) <= 1e-7 * abs(history[-2])):
            converged = True
            break
    failures = solve_report(param, base, batches, settings, theta)
    for f in failures:
        log(f"  solve failed in {f['test']}: {f['solver']}")
    stderr, undetermined = _standard_errors(resid, theta, param.names(), n_res)
    return FitResult(param.unpack(theta, base), np.asarray(theta), param.names(), history, it, converged,
                     time.time() - t_start, failures, stderr, undetermined)


def _stderr_from_normal(jtj, rss, n_res, names):
    """Standard errors of theta, sigma^2 (J^T J)^-1 with sigma^2 = RSS / (n - p) (conditional
    on the window states). A parameter is reported undetermined when the data give it no
    curvature (diagonal below 1e-14 of the largest) or its standard error exceeds 1 in theta
    units (a factor e for log-scaled leaves, 0.1 for b, a and beta)."""
    if not np.all(np.isfinite(jtj)):
        return np.full(len(names), np.inf), list(names)
    diag = np.diag(jtj)
    s2 = rss / max(n_res - len(names), 1)
    cov = np.linalg.pinv(jtj, rcond=1e-13) * s2
    se = np.sqrt(np.maximum(np.diag(cov), 0.0))
    flat = diag <= 1e-14 * max(diag.max(), 1e-300)
    undetermined = [names[i] for i in np.flatnonzero(flat | (se > 1.0))]
    se = np.where(flat, np.inf, se)
    return se, undetermined


def _save_checkpoint(path, theta, history, it, names, lam=1e-3, finished=False, converged=False):
    """Write the fit state atomically (a kill at any moment leaves the last good checkpoint)."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp.npz")
    np.savez(tmp, theta=np.asarray(theta), history=np.asarray(history), iterations=it, names=np.asarray(names),
             lam=lam, finished=finished, converged=converged)
    tmp.replace(path)


def _standard_errors(resid, theta, names, n_res):
    """Standard errors and undetermined parameters of the dense problem (forward Jacobian)."""
    try:
        J = np.asarray(jax.jacfwd(resid)(theta))
    except Exception:  # noqa: BLE001 - identifiability is a report, never a failure
        return None, []
    r = np.asarray(resid(theta))
    return _stderr_from_normal(J.T @ J, float(r @ r), n_res, names)


#: Scales of the re-estimated window initial states: [p_1, p_2, x, v] in Pa, Pa, m, m/s.
_STATE_SCALE = np.array([1e3, 1e3, 1e-4, 1e-2])
_N_STATES = {"vessel": 1, "cylinder_fixed": 2, "cylinder_free": 4, "cylinder_driven": 0}


def _state_index(name: str) -> int:
    return ("p1", "p2", "x", "v").index(name.rsplit(".", 1)[1])


def _state_prior_sd(conf: str, sigmas: dict, dt: float, k: float = 3.0) -> np.ndarray:
    """Prior standard deviations of the window-state corrections [p1, p2, x, v]: ``k`` times
    the noise of the measured value (pressures, position) and of the velocity estimated by
    :func:`_initial_velocity` from 11 position samples spaced ``dt`` (the first sample's
    derivative of their least-squares parabola; a window adds its curvature correction)."""
    p1 = sigmas.get("p_vessel", sigmas.get("p_A", 1e3))
    p2 = sigmas.get("p_B", p1)
    sx = sigmas.get("x", 1e-5)
    tt = np.arange(_N_VELOCITY) * dt
    X = np.stack([np.ones_like(tt), tt, tt**2], axis=1)
    sv = sx * np.sqrt(np.linalg.inv(X.T @ X)[1, 1])
    return k * np.array([p1, p2, sx, sv])


_WINDOW_FNS: dict = {}


def _window_functions(param, conf, settings, names, P):
    """(jacobian, residual) of a batch of windows, jitted and vmapped, cached for the process
    by parametrisation signature, configuration, solver settings and signals: the circuit and
    the noise levels are arguments, so later stages and models reuse the compiled code.

    A window's initial state is the measured one plus its own re-estimated correction
    theta_ext[local] (multiple shooting with free window states). The Jacobian block comes
    from the forward sensitivity equations under full error control
    (:func:`kneeid.circuit.simulate_sensitivities`), not from differentiating the solver."""
    key = (param.signature(), conf, settings.solver, settings.rtol, settings.atol, settings.dt0,
           settings.max_steps, settings.adjoint, settings.sensitivity_tolerance, tuple(names), P)
    if key in _WINDOW_FNS:
        return _WINDOW_FNS[key]
    n_loc = _N_STATES[conf]
    scale = jnp.asarray(_STATE_SCALE[:n_loc])

    def r(theta_ext, base, sig, inputs, targets, mask, local):
        c = param.unpack(theta_ext[:P], base)
        init = c.sensed_initial(conf, inputs, targets).at[:n_loc].add(scale * theta_ext[local])
        sim = c.simulate(conf, eqx.tree_at(lambda i: i.initial, inputs, init), settings)
        res = jnp.concatenate([jnp.where(mask, (sim.signals[k] - targets[k]) / sig[k], 0.0) for k in names])
        return res, sim.result

    def block(theta_ext, base, sig, inputs, targets, mask, index, loc):
        def build(s):
            te = theta_ext.at[index].set(s)
            c = param.unpack(te[:P], base)
            init = c.sensed_initial(conf, inputs, targets).at[:n_loc].add(scale * te[loc])
            return c, eqx.tree_at(lambda i: i.initial, inputs, init)

        sim, jac = simulate_sensitivities(build, theta_ext[index], conf, settings)
        res = jnp.concatenate([jnp.where(mask, (sim.signals[k] - targets[k]) / sig[k], 0.0) for k in names])
        J = jnp.concatenate([jnp.where(mask[:, None], jac[k] / sig[k], 0.0) for k in names])
        return res, J, sim.result

    axes = (None, None, None, 0, 0, 0, 0, 0)
    # A driven rod (its implicit one-step-per-sample solve, and the jacfwd through it) is not
    # split across devices: under shard_map the Newton step's linear solve fails to trace
    # (lineax: "pytree does not match out_structure", measured on the Zillen recordings with
    # a frictional-lag or presliding state); its solve is cheap.
    split = conf != "cylinder_driven"
    fns = (over_devices(jax.jit(jax.vmap(block, in_axes=axes)), axes, split=split),
           over_devices(jax.jit(jax.vmap(r, in_axes=axes[:-1])), axes[:-1], split=split))
    _WINDOW_FNS[key] = fns
    return fns


#: Huber threshold of the fits' loss, in noise standard deviations: residuals beyond it count
#: linearly. A few samples per test are not modelled to within a sample interval whoever
#: wrote the acquisition chain -- at an end-stop impact the velocity jumps within one sample,
#: and a block-averaging (or filtering) recorder reports a position v dt / 8 from the sampled
#: one, tens of sigma -- and a squared loss lets those few samples steer the fit.
HUBER = 3.0


def _huber_rho(r, c):
    """Huber's loss of the normalised residuals (0.5 r^2 inside |r| <= c); 0.5 r^2 if c is None."""
    r = np.asarray(r)
    if c is None:
        return 0.5 * r**2
    a = np.abs(r)
    return np.where(a <= c, 0.5 * r**2, c * a - 0.5 * c * c)


def _huber_weight(r, c):
    """IRLS weight psi(r) / r of Huber's loss."""
    a = np.abs(np.asarray(r))
    return np.where(a <= c, 1.0, c / np.maximum(a, 1e-300))


class SparseLM:
    """Levenberg-Marquardt that exploits the block structure of the joint problem.

    Each window depends on a small subset of theta (its command levels' table entries, a vessel
    test's of its own channel only, plus the global leaves of its configuration and the effect
    entries that can change its signals, :meth:`Parametrisation.relevant`); its Jacobian block
    is computed by forward-mode autodiff through diffrax over that subset only (``vmap`` over
    the windows of a batch) and scattered into the full normal equations J^T J, J^T r (plus
    the window-state and table-smoothness priors). The data loss is Huber's (threshold
    :data:`HUBER` noise standard deviations, by iteratively reweighted least squares: J^T W J,
    J^T W r with W = psi(r) / r). The step solves (J^T J + lambda (diag J^T J
    + 1e-9 max diag)) delta = -J^T r over the free entries (box-bounded entries on a bound whose
    descent points outward are held), is projected onto the box, and is accepted when the loss
    decreases; lambda follows Nielsen's gain-ratio rule."""

    def __init__(self, param: Parametrisation, base: Circuit, batches: list[WindowBatch], sigmas: dict,
                 settings: SolverSettings, window_states: bool = True, table_prior: str | bool = "start",
                 pin: np.ndarray | None = None, huber: float | None = HUBER):
        self.param, self.base, self.batches = param, base, batches
        self.huber = huber
        self.sig = {k: jnp.asarray(v) for k, v in sigmas.items()}
        self.P = int(param.offsets[-1])
        self.lower, self.upper = param.bounds()
        fwd = dataclasses.replace(settings, adjoint="forward")
        shift = float(base.valve.u_neutral) - 5.0
        self.local_names = []
        prior_sd = []
        locals_ = []
        for b in batches:
            n_loc = _N_STATES[b.configuration]
            rows = []
            dt = float(np.median(np.diff(np.asarray(b.inputs.t[0]))))
            sd = _state_prior_sd(b.configuration, sigmas, dt)
            for w, wid in enumerate(b.window_ids):
                if window_states and (b.real is None or b.real[w]):
                    start = self.P + len(self.local_names)
                    rows.append(np.arange(start, start + n_loc))
                    self.local_names += [f"window_state[{wid}].{k}" for k in ("p1", "p2", "x", "v")[:n_loc]]
                    sd_w = sd[:n_loc].copy()
                    if n_loc == 4 and "x" in b.targets:
                        sd_w[3] += _initial_velocity(np.asarray(b.inputs.t[w]), b.targets["x"][w])[1]
                    prior_sd += list(sd_w)
                else:
                    rows.append(np.full(n_loc, -1))
            locals_.append(rows)
        self.L = len(self.local_names)
        #: Gaussian prior on the window-state corrections (theta units): precision
        #: (scale / sd)^2, sd a few times the uncertainty of the measured initial state. It
        #: keeps multiple shooting from explaining a poor model with absurd initial states.
        self.prior_w = (_STATE_SCALE[[_state_index(n) for n in self.local_names]]
                        / np.asarray(prior_sd, float)) ** 2 if self.L else np.zeros(0)
        table_prior = "start" if table_prior is True else (table_prior or None)
        if table_prior not in ("start", "table", None):
            raise ValueError(f"table_prior must be 'start', 'table' or None, not {table_prior!r}")
        self.table_prior = table_prior
        self.Q = param.smoothness_matrix() if table_prior else np.zeros((self.P, self.P))
        if pin is not None:
            # Precision (theta units) holding entries at their start value: how the diagnosis
            # trains one candidate of a circuit that carries all of them, without recompiling.
            self.Q = self.Q + np.diag(np.asarray(pin, float))
        self.theta0 = np.concatenate([np.asarray(param.pack(base)), np.zeros(self.L)])
        dummy = self.P + self.L
        self.fns = []
        for b, rows in zip(batches, locals_):
            rows = [np.where(r < 0, dummy, r) for r in rows]
            channels = np.broadcast_to(np.asarray(b.inputs.channel), (len(b.commands),))
            idx = [param.relevant(b.configuration, cmd, shift, channel=int(ch))
                   for cmd, ch in zip(b.commands, channels)]
            n = max(1, max(len(i) for i in idx))
            glob = [np.concatenate([i, np.full(n - len(i), dummy)]) for i in idx]
            b.index = np.stack([np.concatenate([g, r]) for g, r in zip(glob, rows)]).astype(int)
            local = jnp.asarray(np.stack(rows).astype(int))
            names = sorted(b.targets)
            jac, res = _window_functions(param, b.configuration, fwd, names, self.P)
            tg = {k: jnp.asarray(b.targets[k]) for k in names}
            mask = jnp.asarray(b.mask)
            self.fns.append((jac, res, tg, mask, jnp.asarray(b.index), local))
        #: The prior is 1/2 (theta - theta0)^T Q (theta - theta0) (the smoothness of the
        #: correction to the start, and the pins) plus, under "table", for each second
        #: difference lying within the range of entries some window visits, the difference
        #: between its square on the table itself and on the correction: there the table's own
        #: smoothness is the prior (theta is affine in log A_eff, b, a, beta), so an unvisited
        #: entry between visited ones is interpolated from them, not from the start. Beyond
        #: the visited range the correction stays the prior: extrapolating log A_eff
        #: log-linearly towards the closed side is no estimate.
        self._table_stencils = []
        if table_prior == "table":
            visited = np.zeros(self.P, bool)
            for b in batches:
                ix = np.asarray(b.index).ravel()
                visited[ix[ix < self.P]] = True
            for (i, j, k), w in param.smoothness_stencils():
                lf = np.searchsorted(param.offsets, j, side="right") - 1
                seg = np.flatnonzero(visited[param.offsets[lf]:param.offsets[lf + 1]]) + param.offsets[lf]
                if len(seg) and seg.min() <= i and k <= seg.max():
                    self._table_stencils.append(((i, j, k), w))
        self.set_start(self.theta0[:self.P])
        #: Windows still in the fit, per batch; a window whose solve fails (diffrax's result
        #: code, or a non-finite residual or Jacobian) at an accepted point is taken out and
        #: reported in :attr:`failures`, and the rest of the fit goes on.
        self.active = [np.ones(len(b.window_ids), bool) if b.real is None else np.asarray(b.real, bool).copy()
                       for b in batches]
        self.failures: list[dict] = []
        self.last_data = None
        #: (theta, windows) of the last :meth:`normal_equations` with ``per_test``: each
        #: window's data loss and Gauss-Newton information, its states eliminated
        #: (:meth:`_test_blocks`; summed per test by :meth:`test_information`).
        self.last_tests = None

    def set_start(self, theta) -> None:
        """Centre the correction and pin priors on ``theta`` (P entries)."""
        self.theta0 = np.concatenate([np.asarray(theta, float)[:self.P], np.zeros(self.L)])
        # (d.theta)^2 - (d.(theta - theta0))^2 = 2 (d.theta)(d.theta0) - (d.theta0)^2: linear in theta.
        self._g_table = np.zeros(self.P)
        self._k_table = 0.0
        for (i, j, k), w in self._table_stencils:
            d0 = self.theta0[i] - 2.0 * self.theta0[j] + self.theta0[k]
            self._g_table[[i, j, k]] += w * d0 * np.array([1.0, -2.0, 1.0])
            self._k_table += 0.5 * w * d0**2

    def _drop_failed(self, k, bad, codes):
        import diffrax

        b = self.batches[k]
        for w in np.flatnonzero(bad & self.active[k]):
            code = int(codes[w])
            why = (diffrax.RESULTS._index_to_message[code].splitlines()[0] if code != 0
                   else "the solve returned non-finite values (NaN or inf)")
            self.failures.append({"test": b.test_ids[w], "window": b.window_ids[w], "solver": why})
        self.active[k] = self.active[k] & ~bad

    def fill_from_prior(self, theta, A_data):
        """Set the entries the data do not inform (no curvature in ``A_data``) to the
        minimiser of the smoothness prior given the others: with d = theta - centre,
        Q_uu d_u = -Q_ud d_d ("start": the start table plus a log-linear interpolation of the
        neighbours' corrections; "table": a log-linear interpolation of the neighbours
        themselves). The optimiser leaves them unconverged, since they hardly change the loss."""
        th = np.asarray(theta).copy() - self.theta0
        d = np.diag(A_data)[:self.P]
        und = (d <= 1e-14 * max(d.max(initial=0.0), 1e-300)) & (np.diag(self.Q) > 0)
        if not und.any():
            return theta
        Quu = self.Q[np.ix_(und, und)]
        rhs = -self.Q[np.ix_(und, ~und)] @ th[:self.P][~und] - self._g_table[und]
        sol = np.linalg.lstsq(Quu, rhs, rcond=None)[0]
        th[:self.P][und] = sol
        th = th + self.theta0
        th[:self.P] = np.clip(th[:self.P], self.lower, self.upper)
        return jnp.asarray(th)

    def _prior(self, theta) -> float:
        th = np.asarray(theta)
        loc = th[self.P:self.P + self.L]
        glob = th[:self.P] - self.theta0[:self.P]
        return (0.5 * float(np.sum(self.prior_w * loc**2)) + 0.5 * float(glob @ self.Q @ glob)
                + float(th[:self.P] @ self._g_table) - self._k_table)

    def loss(self, theta, windows=None) -> float:
        """Loss over the active windows, or over ``windows`` (a boolean mask per batch), plus
        the window-state prior; inf if any of them fails at ``theta``."""
        te = jnp.concatenate([theta, jnp.zeros(1)])
        total = self._prior(theta)
        for k, ((jac, res, tg, mask, index, local), b) in enumerate(zip(self.fns, self.batches)):
            act = self.active[k] if windows is None else np.asarray(windows[k], bool)
            if not act.any():
                continue
            r, codes = res(te, self.base, self.sig, b.inputs, tg, mask, local)
            r, codes = np.asarray(r), np.asarray(codes)
            if np.any(act & ((codes != 0) | ~np.all(np.isfinite(r), axis=1))):
                return np.inf
            total += float(np.sum(_huber_rho(r[act], self.huber)))
        return total

    def normal_equations(self, theta, prior: bool = True, residual_at=None, per_test: bool = False):
        """Loss, Gauss-Newton matrix J^T J and gradient J^T r at ``theta`` (with the priors,
        unless ``prior`` is False: then the data's alone, for standard errors). With
        ``residual_at``, r (and the loss) are taken there and J at ``theta``: a secant score
        test (the diagnosis's ranking of candidate physics). With ``per_test``, also each
        test's own information with its windows' states marginalised, kept in
        :attr:`last_tests` (see :meth:`_test_blocks`)."""
        te = jnp.concatenate([theta, jnp.zeros(1)])
        te_r = None if residual_at is None else jnp.concatenate([residual_at, jnp.zeros(1)])
        P = self.P + self.L + 1
        jtj = np.zeros((P, P))
        jtr = np.zeros(P)
        total = 0.0
        tests = []
        for k, ((jac, res, tg, mask, index, local), b) in enumerate(zip(self.fns, self.batches)):
            r, J, codes = jac(te, self.base, self.sig, b.inputs, tg, mask, index, local)
            if te_r is not None:
                r, codes_r = res(te_r, self.base, self.sig, b.inputs, tg, mask, local)
                codes = np.maximum(np.asarray(codes), np.asarray(codes_r))
            r, J, idx, codes = np.asarray(r), np.asarray(J), np.asarray(index), np.asarray(codes)
            bad = (codes != 0) | ~np.all(np.isfinite(r), axis=1) | ~np.all(np.isfinite(J), axis=(1, 2))
            if np.any(bad & self.active[k]):
                self._drop_failed(k, bad, codes)
            act = self.active[k]
            r = np.where(act[:, None], np.nan_to_num(r), 0.0)
            J = np.where(act[:, None, None], np.nan_to_num(J), 0.0)
            # Per window: each test's loss in :attr:`last_tests` is the sensitivity solve's, the
            # one whose gradient the fits make stationary (its error control takes other steps
            # than the plain solve of :meth:`loss`: 0.15 % of the loss on the vessel tests).
            rho = np.sum(_huber_rho(r, self.huber), axis=1)
            total += float(rho.sum())
            if self.huber is not None:  # IRLS: J^T W J and J^T W r with the Huber weights
                sw = np.sqrt(_huber_weight(r, self.huber))
                r, J = sw * r, sw[:, :, None] * J
            blocks = np.einsum("wni,wnj->wij", J, J)
            grads = np.einsum("wni,wn->wi", J, r)
            np.add.at(jtj, (idx[:, :, None], idx[:, None, :]), blocks)
            np.add.at(jtr, idx, grads)
            if per_test:
                self._test_blocks(tests, k, np.asarray(theta), idx, blocks, grads, rho)
        jtj, jtr = jtj[:-1, :-1], jtr[:-1]
        if per_test:
            self.last_tests = (np.asarray(theta).copy(), tests)
        if residual_at is None:
            #: The data's own (theta, loss, J^T J) at the last point linearised: the fit's
            #: standard errors come from it instead of one more Jacobian evaluation after the
            #: last step (on the bundled data that evaluation is 90 s of the joint stage).
            self.last_data = (np.asarray(theta).copy(), total, jtj.copy())
        if prior:
            total += self._prior(theta)
            loc = slice(self.P, self.P + self.L)
            jtj[loc, loc] += np.diag(self.prior_w)
            jtr[loc] += self.prior_w * np.asarray(theta)[loc]
            jtj[:self.P, :self.P] += self.Q
            jtr[:self.P] += self.Q @ (np.asarray(theta)[:self.P] - self.theta0[:self.P]) + self._g_table
        return total, jtj, jtr

    def test_information(self, over=None) -> dict:
        """Each test's (globals, H, g, loss) at the point of :attr:`last_tests`: its data loss
        and Gauss-Newton information J^T W J, J^T W r over the globals its windows touch (the
        windows' states eliminated), summed over its windows in ``over`` (a mask per batch;
        default: all active)."""
        tests = {}
        for k, w, t, cols, H, g, rho in self.last_tests[1]:
            if over is None or over[k][w]:
                tests.setdefault(t, []).append((cols, H, g, rho))
        out = {}
        for t, blocks in tests.items():
            ix = np.unique(np.concatenate([c for c, _, _, _ in blocks]))
            H, g = np.zeros((len(ix), len(ix))), np.zeros(len(ix))
            for c, Hw, gw, _ in blocks:
                j = np.searchsorted(ix, c)
                np.add.at(H, (j[:, None], j[None, :]), Hw)
                np.add.at(g, j, gw)
            out[t] = (ix, H, g, float(sum(b[3] for b in blocks)))
        return out

    def _test_blocks(self, tests, k, theta, idx, blocks, grads, rho):
        """Append each active window of batch ``k`` to ``tests`` as (batch, window, test,
        globals, H, g, loss): the window's J^T W J and J^T W r over the globals it touches
        with its own states eliminated (the Schur complement of their block, prior included;
        windows share no state, so the sum over a test's windows is that test's information,
        and over all windows the fit's), and its data loss."""
        b = self.batches[k]
        for w in np.flatnonzero(self.active[k]):
            cols = idx[w]
            g, loc = cols < self.P, (cols >= self.P) & (cols < self.P + self.L)
            H, gr = blocks[w], grads[w]
            Hgg, gg = H[np.ix_(g, g)], gr[g]
            if loc.any():
                li = cols[loc] - self.P
                Hll = H[np.ix_(loc, loc)] + np.diag(self.prior_w[li])
                gl = gr[loc] + self.prior_w[li] * theta[cols[loc]]
                Hgl = H[np.ix_(g, loc)]
                X = np.linalg.solve(Hll, np.column_stack([Hgl.T, gl]))
                Hgg = Hgg - Hgl @ X[:, :-1]
                gg = gg - Hgl @ X[:, -1]
            tests.append((k, int(w), b.test_ids[w], cols[g], Hgg, gg, float(rho[w])))

    def run(self, theta, max_steps, log, checkpoint=None, names=None, history=None, start_it=0, lam=1e-3,
            ftol=1e-4, xtol=1e-6, gtol=1e-8, max_tries=12):
        """Iterate until converged (relative decrease below ``ftol`` with a trusted quadratic
        model, or a step below ``xtol`` relative to theta) or ``max_steps``."""
        history = list(history or [])
        nu, stalls = 2.0, 0
        it = start_it
        t0 = time.time()
        converged = False
        while it < max_steps:
            n_failed = len(self.failures)
            f, A, g = self.normal_equations(theta)
            for fl in self.failures[n_failed:]:
                log(f"  solve failed in {fl['window']}: {fl['solver']} (window left out; the fit goes on)")
            if not np.isfinite(f):
                log("fit: no window left to fit")
                break
            if not history:
                history.append(f)
                log(f"  iteration    0  loss {f:.6g}  (data {f - self._prior(theta):.6g})")
            # f (and the step) are the sensitivity solve's, the trial losses fc the plain
            # solve's. Their error controls take other steps, so the two differ, by 0.1 to 0.5
            # per test on the vessel tests (up to 0.15 % of the loss), either way: the history
            # (plain losses of the accepted points) can rise by that much near convergence.
            # Comparing plain with plain in the gain ratio (tried: the four tests of
            # test_leave_one_test_out_prediction_matches_the_refit_without_the_test) stopped at
            # another point, where the leave-one-out expansion, which is in the sensitivity
            # solve's loss, was off by 0.34 to 0.98 against 0.03 to 0.17 here.
            d = np.diag(A).copy()
            # Entries held by a pin prior do not set the damping floor of the others.
            held = np.zeros(len(d), bool)
            held[:self.P] = np.diag(self.Q) >= 1e10
            damp_floor = 1e-9 * max(d[~held].max(initial=0.0), 1e-300)
            accepted, rho, fc = False, 0.0, f
            # Active set: box-bounded entries sitting on a bound with the descent direction
            # pointing out of the box are held for this iteration (projecting a step computed
            # with them free would spoil the others' step).
            th_np = np.asarray(theta)
            free = np.ones(len(g), bool)
            free[:self.P] = ~(((th_np[:self.P] <= self.lower + 1e-12) & (g[:self.P] > 0))
                              | ((th_np[:self.P] >= self.upper - 1e-12) & (g[:self.P] < 0)))
            for _ in range(max_tries):
                D = d + damp_floor
                M = (A + lam * np.diag(D))[np.ix_(free, free)]
                delta = np.zeros(len(g))
                try:
                    delta[free] = -np.linalg.solve(M, g[free])
                except np.linalg.LinAlgError:
                    delta[free] = -np.linalg.lstsq(M, g[free], rcond=None)[0]
                cand = th_np + delta
                cand[:self.P] = np.clip(cand[:self.P], self.lower, self.upper)  # projected step
                delta = cand - th_np
                # Gain ratio of actual to predicted decrease (Nielsen 1999 damping update).
                predicted = -float(g @ delta) - 0.5 * float(delta @ (A @ delta))
                cand = jnp.asarray(cand)
                fc = self.loss(cand)
                rho = (f - fc) / max(predicted, 1e-300) if np.isfinite(fc) else -np.inf
                if rho > 0:
                    theta, accepted = cand, True
                    lam = max(lam * max(1.0 / 3.0, 1.0 - (2.0 * min(rho, 10.0) - 1.0) ** 3), 1e-12)
                    nu = 2.0
                    break
                lam *= nu
                nu *= 2.0
            it += 1
            history.append(fc if accepted else f)
            finished = not accepted
            if not accepted:
                converged = bool(np.max(np.abs(g)) <= gtol * max(f, 1.0))
            else:
                small_step = np.linalg.norm(delta) <= xtol * (np.linalg.norm(np.asarray(theta)) + xtol)
                finished, stalls = _stop_after_step(history, rho, lam, small_step, stalls, ftol)
                converged = finished
            if checkpoint is not None:  # one atomic write per iteration, with the stop decision in it
                _save_checkpoint(checkpoint, theta, history, it, names, lam, finished, converged)
            log(f"  iteration {it:4d}  loss {history[-1]:.6g}  (data {history[-1] - self._prior(theta):.6g})"
                f"  lambda {lam:.2g}  ({time.time() - t0:.1f} s)")
            if not accepted:
                log("  no decrease found along the damped Gauss-Newton directions; stopping")
            if finished:
                break
        return theta, history, it, converged, lam


def _stop_after_step(history, rho: float, lam: float, small_step: bool, stalls: int, ftol: float) -> tuple:
    """(stop, stalls) after an accepted LM step whose plain loss is ``history[-1]``.

    A tiny decrease counts as convergence only where the quadratic model is trusted (gain
    ratio ``rho`` > 0.5 with damping ``lam`` < 1), not after a short, heavily damped step. A
    rise of the plain loss is never convergence: the step was accepted on the sensitivity
    solve's loss, and the two solves disagreeing by more than the decrease says the model is
    not flat there (measured on a held-out prediction of a presliding fit, k 8.1e5 N/m: the
    plain loss went 1 907.0 -> 1 916.9 at iteration 2 and the fit stopped, called converged;
    the same prediction compiled otherwise went on to 1 453.8). Rises and tiny decreases
    count as stalls; three in a row stop the run."""
    drop = history[-2] - history[-1]
    tiny = drop <= ftol * abs(history[-2])
    flat = tiny and drop >= 0.0 and rho > 0.5 and lam < 1.0
    stalls = stalls + 1 if tiny else 0
    return bool(small_step or flat or stalls >= 3), stalls


# ----------------------------------------------------------------------------- fit.json and CLI

def default_split(rec: Recording) -> tuple[list, list]:
    """Deterministic train / held-out split: every fourth orifice test of each channel and
    direction (in the order of their command levels) and the sine tests are held out."""
    held, groups = [], {}
    for tid, t in rec.tests.items():
        if t.kind in ("orifice_charge", "orifice_discharge"):
            groups.setdefault((t.attrs.get("channel"), t.kind), []).append(tid)
        elif t.attrs.get("signal", {}).get("type") == "sine":
            held.append(tid)
    for ids in groups.values():
        ids = sorted(ids, key=lambda i: _signal_level(rec.tests[i]))
        held += ids[2::4]
    train = [tid for tid in rec.tests if tid not in held and rec.tests[tid].configuration != "cylinder_driven"]
    return train, held


def _signal_level(test) -> float:
    """The tested command level of an orifice square wave (Table H.2): A-charge and B-discharge
    tests alternate 0 V with a level of 5-10 V, A-discharge and B-charge tests alternate a
    level of 0-5 V with 10 V (so the 10 V and 0 V levels are told apart by channel and kind)."""
    s = test.attrs.get("signal", {})
    if s.get("type") != "square":
        return 0.0
    hi, lo = s["offset"] + s["amplitude"], s["offset"] - s["amplitude"]
    up = (test.attrs.get("channel") == "A") == (test.kind == "orifice_charge")
    return hi if up else lo


def fit_json(rec: Recording, circuit: Circuit, result_stages: list, metrics_: dict, groups_trained: set) -> dict:
    """The fit result document of ``docs/spec/fit-result.md`` (version 1)."""
    v = circuit.valve
    tables = {}
    for p in PATHS:
        tb = getattr(v, p)
        tables[p] = {"A_eff_m2": np.asarray(tb.A_eff).tolist(), "b": np.asarray(tb.b).tolist(),
                     "a": np.asarray(tb.a).tolist(), "beta": np.asarray(tb.beta).tolist()}
    cyl = circuit.cylinder
    fr = circuit.friction
    branch = lambda b: {"F_sf_N": float(b.F_sf), "F_cf_N": float(b.F_cf), "C_vf_Ns_m": float(b.C_vf),
                        "xdot_s_m_s": float(b.xdot_s), "delta": float(b.delta), "epsilon_m_s": float(b.epsilon)}
    all_names = {"valve.Cd", "valve.u_neutral", "valve.tables", "cylinder.V_0A_m3", "cylinder.V_0B_m3",
                 "cylinder.mass_kg", "cylinder.stroke_m", "cylinder.alpha_in", "cylinder.alpha_ex", "cylinder.alpha", "friction",
                 "vessel.dead_volume_m3"}
    trained = set()
    if groups_trained & {"valve.A_eff", "valve.b", "valve.a", "valve.beta"}:
        trained.add("valve.tables")
    if "valve.cd" in groups_trained:
        trained.add("valve.Cd")
    if "valve.u_neutral" in groups_trained:
        trained.add("valve.u_neutral")
    if "cylinder.dead_volumes" in groups_trained:
        trained |= {"cylinder.V_0A_m3", "cylinder.V_0B_m3"}
    if "cylinder.stroke" in groups_trained:
        trained.add("cylinder.stroke_m")
    if "friction" in groups_trained:
        trained.add("friction")
    if "vessel.dead_volume" in groups_trained:
        trained.add("vessel.dead_volume_m3")
    iterations = sum(s["iterations"] for s in result_stages)
    return {
        "format": "kneeid-fit", "format_version": 1, "recording": rec.path,
        # Extension: the tests cut to their first command cycles (kneeid.signals.first_cycles).
        "cycles_used": cycles_used(rec),
        "model": {"flow_function": v.flow.name, "discharge_coefficient": v.cd.name, "friction": fr.name, "extras": []},
        "parameters": {
            "valve": {"Cd": float(v.cd.value) if hasattr(v.cd, "value") else None,
                      "u_neutral_V": float(v.u_neutral), "u_grid_V": np.asarray(v.u_grid).tolist(), "tables": tables},
            "cylinder": {"V_0A_m3": float(cyl.V_0A), "V_0B_m3": float(cyl.V_0B), "mass_kg": float(cyl.mass),
                         # Extension: the stroke the end stops sit at (trained by kneeid fit).
                         "stroke_m": float(cyl.stroke),
                         "alpha_in": float(circuit.heat.alpha_in), "alpha_ex": float(circuit.heat.alpha_ex),
                         "alpha": float(circuit.heat.alpha)},
            "friction": {"positive": branch(fr.positive), "negative": branch(fr.negative)},
            "vessel": {"dead_volume_m3": float(circuit.vessel.dead_volume)},
            "extras": {},
            # Extension of the format: the sensors' fitted offsets (SI; reported = true + offset,
            # supply: the valve sees measured - offset).
            "sensors": {"offsets": {k: float(v) for e in circuit.effects if e.name == "sensor_offsets"
                                    for k, v in e.values().items()}},
        },
        "fixed": sorted(all_names - trained),
        "metrics": metrics_,
        "optimizer": {"name": "kneeid.fit.SparseLM (block-sparse Levenberg-Marquardt, forward sensitivities "
                              "under full error control)", "iterations": iterations,
                      "converged": all(s["converged"] for s in result_stages),
                      "seconds": float(sum(s["seconds"] for s in result_stages)), "stages": result_stages},
    }


def _finite(obj):
    """Replace non-finite floats by None (JSON has no inf or NaN)."""
    if isinstance(obj, dict):
        return {k: _finite(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_finite(v) for v in obj]
    if isinstance(obj, float) and not np.isfinite(obj):
        return None
    return obj


def _write_json(path: Path, doc: dict):
    """Write JSON atomically (temporary file, then rename)."""
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(_finite(doc), indent=1, allow_nan=False))
    tmp.replace(path)


#: A stage of ``kneeid fit`` goes on past ``--max-steps`` (up to 5x) while its 2 L / n is above
#: this (its RMS residual 1.22 noise levels): ``--max-steps`` is sized for a start near the
#: answer. On the bundled data every stage ends below it at the default 6 (orifice 0.95,
#: cylinder 1.10, joint 0.99), so nothing changes there; on a clean rig whose valve follows
#: ISO 6358 (the thesis's ISO tables, ``experiments/foreign_rig.py``) the six iterations of
#: the orifice stage left it at 7.75 and the cylinder stage at 157, and whole-test p_A at a
#: median MAE of 27.8 kPa on the training tests (240x the noise).
EXTEND_ABOVE = 1.5

STAGES = {
    "orifice": (("valve.A_eff", "valve.b", "valve.a", "valve.beta"), ("vessel",)),
    # The cylinder tests also inform the table areas at their commands (near neutral, between
    # the orifice tests' levels), which the orifice stage leaves least certain.
    "cylinder": (("friction", "cylinder.dead_volumes", "cylinder.stroke", "valve.A_eff"), ("cylinder_free", "cylinder_fixed")),
    # a too: the cylinder stage corrects a at near-neutral entries the orifice stage got wrong
    # (perturbed:1: A_exhaust a[22] 0.60 -> 0.83, truth 0.83), and the vessel tests that touch
    # those entries need A_eff, b, a and beta re-fitted together.
    "joint": (("valve.A_eff", "valve.b", "valve.a", "valve.beta", "valve.u_neutral", "friction",
               "cylinder.dead_volumes", "cylinder.stroke"),
              ("vessel", "cylinder_free", "cylinder_fixed")),
}


def initial_tables(circuit: Circuit, rec: Recording, test_ids, log=print) -> tuple[Circuit, dict]:
    """Start tables for the orifice stage: per flow path, the start's tables or the thesis's
    per-test procedure (:func:`kneeid.classic.classic_valve`: Eq 4.20 fitted to dP/dt test by
    test, interpolated between tested nodes), whichever simulates that path's own orifice tests
    better (sum of their p_vessel MAE over whole-test simulations). A trusted start (the
    appendix I tables on a rig they describe) is kept; a start far from the rig is replaced
    where the data say so (measured from ``--start perturbed:1`` on the bundled data: summed
    MAE over the 80 training vessel tests 2.69e6 Pa at the start, 7.4e4 classic, 1.6e4 truth).
    Returns the circuit and, per path, the choice and both sums."""
    from .classic import classic_valve

    ids = [t for t in test_ids if rec.tests[t].attrs.get("kind") in ("orifice_charge", "orifice_discharge")]
    if not ids:
        return circuit, {}
    classic, _ = classic_valve(circuit, rec, ids, log=log)
    m_start = metrics(rec, simulate_tests(circuit, rec, ids))
    m_classic = metrics(rec, simulate_tests(classic, rec, ids))
    report = {}
    for p in PATHS:
        channel, side = p.split("_")
        kind = "orifice_charge" if side == "inlet" else "orifice_discharge"
        own = [t for t in ids if rec.tests[t].attrs.get("kind") == kind and rec.tests[t].attrs.get("channel") == channel]
        if not own:
            continue
        s = float(np.sum([m_start[t]["p_vessel"]["mae"] for t in own]))
        c = float(np.sum([m_classic[t]["p_vessel"]["mae"] for t in own]))
        choice = "classic" if c < s else "start"
        if choice == "classic":
            circuit = eqx.tree_at(lambda cc, p=p: getattr(cc.valve, p), circuit, getattr(classic.valve, p))
        report[p] = {"choice": choice, "tests": len(own), "mae_sum_start_Pa": s, "mae_sum_classic_Pa": c}
        log(f"  {p:9s}: {len(own)} tests, summed p_vessel MAE start {s:.4g} Pa, classic {c:.4g} Pa -> {choice}")
    return circuit, report


def run_fit_cli(args):
    """``kneeid fit FILE --out DIR``: staged joint identification (orifice tables on the vessel
    tests, friction and dead volumes on the cylinder tests, then every group on every training
    test at once), fit.json, per-test plots, checkpoints that an interrupted fit resumes."""
    from .circuit import thesis_circuit
    from .plots import plot_test
    from .signals import read_cycles

    rec = read_cycles(args.file, getattr(args, "cycles", 1))
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    train, held = default_split(rec)
    if args.tests:
        unknown = [t for t in args.tests if t not in rec.tests]
        if unknown:
            raise SystemExit(f"kneeid fit: {args.file}: unknown tests {unknown}")
        train = [t for t in args.tests if t not in held]
    if args.holdout is not None:
        held = list(args.holdout)
        train = [t for t in (args.tests or rec.tests) if t not in held and rec.tests[t].configuration != "cylinder_driven"]
    flow, cd = getattr(args, "flow_function", "auto"), getattr(args, "discharge", "auto")
    model_stage = None
    if "auto" in (flow, cd):
        # The thesis orifice model the training vessel tests follow (the extended function with
        # a constant Cd unless another fits them far better); the tables are identified after.
        from .compare import THESIS_MODELS, scores_json, select_flow_model

        models = [m for m in THESIS_MODELS if flow in ("auto", m.split("/")[0]) and cd in ("auto", m.split("/")[1])]
        default = f"{'extended' if flow == 'auto' else flow}/{'constant' if cd == 'auto' else cd}"
        t0 = time.time()
        chosen, circuit, scores = select_flow_model(rec, train, models, default=default, cache=out / "orifice_model.json")
        model_stage = {"stage": "orifice_model", "groups": [], "tests": [t for t in train if rec.tests[t].configuration == "vessel"],
                       "iterations": 0, "converged": True, "seconds": time.time() - t0,
                       "report": {"chosen": chosen, "scores": scores_json(scores)}}
    else:
        circuit = thesis_circuit(flow, cd)
    if args.start.startswith("perturbed"):
        circuit = perturb(circuit, int(args.start.split(":")[1]) if ":" in args.start else 0)
    table_prior = getattr(args, "table_prior", "start")
    extra_groups = ()
    if not args.no_sensor_offsets:
        # Every transducer of a rig carries a bias of a few hundred Pa (mN, um) that no
        # physics explains; fitted with each stage (the "effects" group holds only them here).
        from .effects import SensorOffsets

        circuit = eqx.tree_at(lambda c: c.effects, circuit, (SensorOffsets(),))
        extra_groups = ("effects",)
    t_run = time.time()
    log = lambda s: print(f"[{time.time() - t_run:6.0f} s] {s}", flush=True)
    log(f"kneeid fit {args.file}: {len(train)} training tests, {len(held)} held out")
    stages_run, trained, states = ([model_stage] if model_stage else []), set(), {}
    orifice_undetermined = None
    replaced = set(PATHS)  # paths whose start tables the data did not keep (all, without init_tables)
    for stage in (args.train or ["orifice", "cylinder", "joint"]):
        groups, confs = STAGES[stage]
        groups = tuple(groups) + extra_groups
        ids = [t for t in train if rec.tests[t].configuration in confs]
        if not ids:
            continue
        if stage == "cylinder" and not args.no_friction_map:
            # Section 4.3.3's quasi-static friction map starts the friction where the data put
            # it (seconds, no ODE), so the dynamic fit does not begin far from it.
            from .classic import initial_friction_from_map

            log("stage friction_map: Stribeck curve from mid-stroke constant-velocity windows")
            circuit, rep = initial_friction_from_map(circuit, rec, ids, log=log)
            stages_run.append({"stage": "friction_map", "groups": ["friction"], "tests": ids, "iterations": 0,
                               "converged": True, "seconds": 0.0, "report": rep})
        if stage == "orifice" and getattr(args, "init_tables", "best") == "best":
            log("stage init_tables: start or classic per-test tables, per path, by their own tests")
            circuit, init_report = initial_tables(circuit, rec, ids, log=log)
            replaced = {p for p, r in init_report.items() if r["choice"] == "classic"}
            stages_run.append({"stage": "init_tables", "groups": ["valve.A_eff", "valve.b", "valve.a", "valve.beta"],
                               "tests": ids, "iterations": 0, "converged": True, "seconds": 0.0, "report": init_report})
        entries = None
        if stage == "cylinder" and orifice_undetermined is not None and replaced:
            # The cylinder tests visit table entries no orifice test does (near neutral); where a
            # path's start tables were replaced (a far start), their b, a and beta are trained
            # here (with the friction they explain the cylinder signals; from perturbed:1
            # without them the stage stalled at 2.6e6, session 7). A start the data kept is
            # kept there until the joint stage (it costs 2x per iteration here: 60 s against
            # 27 s on the bundled data).
            # (Training only the undetermined entries, A_eff included, was tried from
            # --start perturbed:1 and was worse: cylinder stage 44 046 against 30 437, joint
            # stage 137 743 against 127 190 after 3 iterations.)
            entries = {}
            for name in orifice_undetermined:
                if "[" not in name:  # a scalar (a sensor offset): not a table entry
                    continue
                leaf, k = name.split("[")
                if leaf.rsplit(".", 1)[1] in ("b", "a", "beta") and leaf.split(".")[1] in replaced:
                    entries.setdefault(leaf, np.zeros(len(circuit.valve.u_grid), bool))[int(k.rstrip("]"))] = True
            kinds = {leaf.rsplit(".", 1)[1] for leaf in entries}
            groups = groups + tuple(f"valve.{k}" for k in ("b", "a", "beta") if k in kinds)
            for p in PATHS:
                for k in ("b", "a", "beta"):
                    entries.setdefault(f"valve.{p}.{k}", np.zeros(len(circuit.valve.u_grid), bool))
        groups = model_groups(circuit, groups)
        log(f"stage {stage}: groups {', '.join(groups)} on {len(ids)} tests")
        # The table smoothness prior (and its fill-in of unvisited entries) belongs to the stage
        # that identifies the tables; later stages start from complete tables and must not
        # re-smooth entries their own tests do not visit.
        # (From a far start, 1 s joint windows leave near-neutral entries wrong in a way their
        # re-estimated states absorb; 5 s windows see it in the slow friction tests' p_B.)
        joint_window = getattr(args, "joint_window", None) or args.window
        res = fit(circuit, rec, ids, groups, window=joint_window if stage == "joint" else args.window,
                  max_steps=args.max_steps if stage != "joint" else max(1, args.max_steps // 3),
                  checkpoint=out / f"checkpoint_{stage}.npz", log=log, window_init=states,
                  table_prior=table_prior if stage == "orifice" else None, table_entries=entries,
                  extend_above=EXTEND_ABOVE)
        if stage == "orifice":
            orifice_undetermined = list(res.undetermined)
        circuit = res.circuit
        states.update(res.window_states)
        trained |= set(groups)
        stages_run.append({"stage": stage, "groups": list(groups), "tests": ids, "iterations": res.iterations,
                           "converged": res.converged, "seconds": res.seconds, "loss": res.loss_history,
                           "failures": res.failures, "undetermined": res.undetermined,
                           "standard_errors": dict(zip(res.names, (res.stderr.tolist() if res.stderr is not None else [])))})
        if res.undetermined:
            log(f"  warning: {len(res.undetermined)} parameters are not determined by these tests "
                f"({('filled from neighbouring entries of the table between visited entries, beyond them from the start and its neighbours corrections' if table_prior == 'table' else 'filled from the start table and its neighbours corrections') if stage == 'orifice' else 'held at their start values'}"
                f"), e.g. {', '.join(res.undetermined[:4])}")
    log("simulating every test with the fitted parameters")
    ids_all = [t for t in rec.tests if rec.tests[t].configuration != "cylinder_driven"]
    horizon = 0.5
    init = estimate_initial_states(circuit, rec, ids_all, horizon=horizon, log=log)
    sims = simulate_tests(circuit, rec, ids_all, log=log, initial_states=init)
    m = metrics(rec, sims)
    for tid in m:
        m[tid]["_heldout"] = tid in held
    doc = fit_json(rec, circuit, stages_run, m, trained)
    doc["split"] = {"train": train, "heldout": held}
    doc["optimizer"]["start"] = args.start
    doc["optimizer"]["table_prior"] = table_prior
    doc["optimizer"]["window_s"] = args.window
    doc["optimizer"]["joint_window_s"] = getattr(args, "joint_window", None) or args.window
    doc["metrics_initial_state"] = {
        "method": "estimated", "horizon_s": horizon,
        "doc": "metrics are of whole-test simulations from initial states estimated (Gauss-Newton, "
               "parameters held) from each test's first horizon_s seconds; see "
               "kneeid.fit.estimate_initial_states"}
    _write_json(out / "fit.json", doc)
    if not args.no_plots:
        (out / "plots").mkdir(exist_ok=True)
        for tid, s in sims.items():
            plot_test(out / "plots" / f"{tid}.png", rec.tests[tid], s,
                      title=f"{tid} ({'held out' if tid in held else 'fitted'})")
    summary = {}
    for tid, d in m.items():
        for k, v in d.items():
            if not k.startswith("_"):
                summary.setdefault(("heldout" if tid in held else "train", k), []).append(v["mae"])
    for (part, k), v in sorted(summary.items()):
        log(f"  {part:8s} {k:9s} MAE median {np.median(v):.4g}  max {np.max(v):.4g}  ({len(v)} tests)")
    log(f"wrote {out / 'fit.json'}")


def perturb(circuit: Circuit, seed: int) -> Circuit:
    """Start far from the truth (issue 4's recovery test): every open table entry x U(0.5, 1.5)
    (A_eff, and b, a, beta clipped to their Table 4.2 bounds; closed entries keep A_eff = 0 and
    the closed convention b = P_cr, a = 1, beta = 0.5), friction x U(0.5, 2), dead
    volumes x U(0.5, 2). The b, a, beta draws come after the others, so a seed gives the same
    A_eff, friction and dead volumes as before they were added."""
    rng = np.random.default_rng(seed)
    c = circuit
    for p in PATHS:
        a = np.asarray(getattr(c.valve, p).A_eff)
        c = eqx.tree_at(lambda cc, p=p: getattr(cc.valve, p).A_eff, c, jnp.asarray(a * rng.uniform(0.5, 1.5, a.shape)))
    for d in ("positive", "negative"):
        for f in _FRICTION_FIELDS:
            val = float(getattr(getattr(c.friction, d), f))
            c = eqx.tree_at(lambda cc, d=d, f=f: getattr(getattr(cc.friction, d), f), c, jnp.asarray(val * rng.uniform(0.5, 2.0)))
    for n in ("V_0A", "V_0B"):
        c = eqx.tree_at(lambda cc, n=n: getattr(cc.cylinder, n), c, jnp.asarray(float(getattr(c.cylinder, n)) * rng.uniform(0.5, 2.0)))
    box = {"b": Parametrisation._BOX["clip_b"], "a": Parametrisation._BOX["clip_a"], "beta": Parametrisation._BOX["clip01"]}
    for p in PATHS:
        open_ = np.asarray(getattr(c.valve, p).A_eff) > 0
        for f, (lo, hi) in box.items():
            v = np.asarray(getattr(getattr(c.valve, p), f))
            # A closed entry holds the tables' convention for "no orifice" (b = P_cr, a = 1,
            # beta = 0.5, OrificeTable.closed), not a parameter: it is kept, as A_eff = 0 is.
            new = np.where(open_, np.clip(v * rng.uniform(0.5, 1.5, v.shape), lo, hi), v)
            c = eqx.tree_at(lambda cc, p=p, f=f: getattr(getattr(cc.valve, p), f), c, jnp.asarray(new))
    return c
