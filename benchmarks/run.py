"""Benchmark runner (issue 7): every figure is a ratio against a reference measured in the
same run. Writes ``benchmarks/results/report.json`` and ``report.md``.

* scipy     -- fit of vessel-test orifice areas: kneeid (JAX, diffrax, block-sparse LM with
               forward-mode Jacobians) against the same model in plain vectorised NumPy,
               integrated by scipy.integrate.solve_ivp (LSODA, piecewise between command
               changes) and fitted by scipy.optimize.least_squares with finite-difference
               Jacobians, from the same start: wall time to the same final loss.
* gradient  -- value-and-gradient of the full loss (reverse mode) over the loss alone.
* batching  -- per-test cost of N tests in one vmapped call against N single calls.
* rtf       -- real-time factor of simulating each configuration.
* loops     -- the solver's while loop compiled whole (what the entry points set up) against
               XLA's default kernel sequence: simulations and a fit's normal equations.
* lockstep  -- the fit's window Jacobians in one vmapped batch against cost-sorted chunks.
* devices   -- the same Jacobians on one host CPU device against one per core.
* coldstart -- JIT compile time against run time; persistent compilation cache across processes.

    python benchmarks/run.py [--only scipy gradient batching rtf loops lockstep devices coldstart] [--quick]
"""

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)
# One host CPU device per core, as the CLI: the fits' batches are split across them
# (kneeid.batch.over_devices). The rtf, batching and gradient sections call plain jitted
# functions, which run on the first device (one core).
from kneeid.batch import use_cpu_cores  # noqa: E402

use_cpu_cores()  # one host CPU device per core, before JAX starts its backend

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from kneeid import FLOAT32_SETTINGS, SolverSettings, make_inputs, simulate_float32, thesis_circuit  # noqa: E402
from kneeid.batch import inputs_from_test, stack  # noqa: E402
from kneeid.classic import _psi_extended  # noqa: E402
from kneeid.fit import Parametrisation, fit, make_windows  # noqa: E402
from kneeid.gas import P_ATM, R_AIR, T_REF  # noqa: E402
from kneeid.protocols import command, dynamic_protocols  # noqa: E402
from kneeid.recording import read_recording  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT / "data" / "default.h5"
SCIPY_TESTS = ["orifice_A_charge_6p0", "orifice_A_charge_8p0", "orifice_A_discharge_3p0", "orifice_A_discharge_4p0"]


def _timeit(f, repeats=3):
    f()  # warm
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        f()
        ts.append(time.perf_counter() - t0)
    return float(np.median(ts))


def _timeit_interleaved(fs, rounds=15):
    """Median wall time of each of ``fs``, timed in turn for ``rounds`` rounds (after one warm
    call each)."""
    for f in fs:
        f()
    ts = [[] for _ in fs]
    for _ in range(rounds):
        for f, t in zip(fs, ts):
            t0 = time.perf_counter()
            f()
            t.append(time.perf_counter() - t0)
    return [float(np.median(t)) for t in ts]


# ----------------------------------------------------------------------------- SciPy reference
class NumpyVessel:
    """The vessel circuit of Eq 4.20 with the extended flow function (Eq 4.19, square
    restored), constant Cd and table interpolation, in plain NumPy (no smoothing)."""

    def __init__(self, circuit, test):
        v = circuit.valve
        self.grid = np.asarray(v.u_grid)
        self.cd = float(v.cd.value)
        self.shift = float(v.u_neutral) - 5.0
        ch = test.attrs["channel"]
        self.tab_in = {k: np.asarray(getattr(getattr(v, f"{ch}_inlet"), k)) for k in ("A_eff", "b", "a", "beta")}
        self.tab_ex = {k: np.asarray(getattr(getattr(v, f"{ch}_exhaust"), k)) for k in ("A_eff", "b", "a", "beta")}
        self.a_in, self.a_ex = float(circuit.heat.alpha_in), float(circuit.heat.alpha_ex)
        inp = inputs_from_test(test)
        self.t = np.asarray(inp.t)
        self.t_hold, self.u_hold = np.asarray(inp.t_hold), np.asarray(inp.u_hold)
        self.ps = np.asarray(inp.p_supply)
        self.V = float(inp.volume) + float(circuit.vessel.dead_volume)
        self.p0 = float(inp.initial[0])

    _psi = staticmethod(_psi_extended)

    def _flow(self, tab, u, pu, pd, area_scale):
        u = u - self.shift
        A = np.interp(u, self.grid, tab["A_eff"] * area_scale)
        b, a, beta = (np.interp(u, self.grid, tab[k]) for k in ("b", "a", "beta"))
        up, dn = np.maximum(pu, pd), np.minimum(pu, pd)
        m = A * self.cd * self._psi(dn / up, b, a, beta) * up * np.sqrt(2.0 / (R_AIR * T_REF))
        return np.where(pu >= pd, m, -m)

    def simulate(self, scale_in, scale_ex):
        from scipy.integrate import solve_ivp

        # Integrate piecewise between command changes (the 100 Hz hold), like diffrax's jump_ts.
        changes = np.flatnonzero(np.diff(self.u_hold) != 0) + 1
        bounds = np.concatenate([[self.t[0]], self.t_hold[changes], [self.t[-1]]])
        p, out = self.p0, np.empty_like(self.t)
        for k in range(len(bounds) - 1):
            t0, t1 = bounds[k], bounds[k + 1]
            if t1 <= t0:
                continue
            u = float(self.u_hold[np.searchsorted(self.t_hold, t0 + 1e-12, side="right") - 1])

            def rhs(t, y, u=u):
                ps = np.interp(t, self.t, self.ps)
                m_in = self._flow(self.tab_in, u, ps, y[0], scale_in)
                m_ex = self._flow(self.tab_ex, u, y[0], P_ATM, scale_ex)
                w = lambda m: np.where(m > 0, self.a_in, self.a_ex) * m
                return [R_AIR * T_REF / self.V * (w(m_in) + w(-m_ex))]

            sel = (self.t >= t0) & (self.t <= t1)
            sol = solve_ivp(rhs, (t0, t1), [p], method="LSODA", t_eval=self.t[sel], rtol=1e-6, atol=1.0)
            out[sel] = sol.y[0]
            p = float(sol.y[0, -1]) if sol.y.shape[1] else p
        return out


class _Budget(Exception):
    pass


def bench_scipy(quick=False, budget_s=1200.0):
    """kneeid's fit against the SciPy reference from the same start. The reference is stopped after
    ``budget_s`` seconds; if it has not reached kneeid's loss by then, the speed-up is reported as a
    lower bound (budget / kneeid's time)."""
    from scipy.optimize import least_squares

    rec = read_recording(DATA)
    tests = SCIPY_TESTS[:2] if quick else SCIPY_TESTS
    truth = thesis_circuit()
    param = Parametrisation(truth, ("valve.A_eff",))
    # Train exactly the entries the tests can inform (each test's own channel: an entry of the
    # other one would cost the reference a simulation per finite-difference column and inform
    # nothing); start them all at 0.7 x truth.
    idx = sorted(set(np.concatenate([param.relevant("vessel", np.unique(inputs_from_test(rec.tests[t]).u_hold),
                                                    channel="AB".index(rec.tests[t].attrs["channel"]))
                                     for t in tests])))
    th_true = np.asarray(param.pack(truth))
    th0 = th_true.copy()
    th0[idx] += np.log(0.7)
    start = param.unpack(jnp.asarray(th0), truth)
    batches = make_windows(rec, tests, None, 100.0)
    sig = 137.0
    from kneeid.fit import _sigmas

    sig = _sigmas(rec, tests)["p_vessel"]
    t0 = time.perf_counter()
    res = fit(start, rec, tests, ("valve.A_eff",), window=None, max_steps=30, log=lambda s: None,
              window_states=False, table_prior=False)
    kneeid_s = time.perf_counter() - t0
    # The same fit again in this process: compiled code reused (what a second fit, a restart or
    # a sweep over starts costs).
    t0 = time.perf_counter()
    fit(start, rec, tests, ("valve.A_eff",), window=None, max_steps=30, log=lambda s: None,
        window_states=False, table_prior=False)
    kneeid_warm_s = time.perf_counter() - t0
    kneeid_own_loss = float(res.loss_history[-1])

    models = [NumpyVessel(truth, rec.tests[t]) for t in tests]
    names = param.names()
    # Map the trained entries to (test's inlet/exhaust scale) per test.
    def residuals(x):
        th = th_true.copy()
        th[idx] = x
        scale = np.exp(th - th_true)
        out = []
        for m, tid in zip(models, tests):
            ch = rec.tests[tid].attrs["channel"]
            s_in = np.ones_like(m.grid)
            s_ex = np.ones_like(m.grid)
            for j, i in enumerate(idx):
                path, k = names[i].split(".")[1], int(names[i].split("[")[1][:-1])
                if path == f"{ch}_inlet":
                    s_in[k] = scale[i]
                elif path == f"{ch}_exhaust":
                    s_ex[k] = scale[i]
            p = m.simulate(s_in, s_ex)
            y = rec.tests[tid].data["p_vessel"]
            out.append(((p - y) / sig)[::2])
        return np.concatenate(out)

    trace = []
    t_start = time.perf_counter()

    # Both fits are judged on the reference's own loss (plain squares, NumPy model): kneeid's
    # optimum is evaluated there, and SciPy's time is the time to come within 0.1 % of it.
    th_k = np.asarray(param.pack(res.circuit))
    r_k = residuals(th_k[idx])
    kneeid_loss = 0.5 * float(r_k @ r_k)
    target = kneeid_loss * 1.001
    print(f"  kneeid: {kneeid_s:.1f} s to loss {kneeid_loss:.6g} (on the reference's loss); SciPy reference "
          f"(budget {budget_s:.0f} s) ...", flush=True)

    def traced(x):
        elapsed = time.perf_counter() - t_start
        if elapsed > budget_s:
            raise _Budget
        r = residuals(x)
        trace.append((time.perf_counter() - t_start, 0.5 * float(r @ r)))
        if len(trace) % 10 == 1:
            print(f"  scipy evaluation {len(trace)}: {trace[-1][0]:.0f} s, loss {trace[-1][1]:.6g} "
                  f"(best {min(f for _, f in trace):.6g}, kneeid {kneeid_loss:.6g})", flush=True)
        if trace[-1][1] <= target:
            raise _Budget  # reached kneeid's loss: the time to it is what is compared
        return r

    stopped = None
    try:
        # diff_step: the default (~1e-8 relative) differences the adaptive solver's own error
        # (rtol 1e-6) and least_squares then makes no progress (measured: loss 2.16e7 -> 1.76e7
        # in 156 evaluations); 1e-4 relative in log-area is well above that noise.
        sol = least_squares(traced, th0[idx], method="trf", jac="2-point", diff_step=1e-4, x_scale=1.0,
                            xtol=1e-10, ftol=1e-10, max_nfev=400)
        stopped = f"least_squares finished: {sol.message}"
    except _Budget:
        stopped = "reached kneeid's loss" if trace and trace[-1][1] <= target else f"budget of {budget_s:.0f} s spent"
    scipy_total = time.perf_counter() - t_start
    reach = next((t for t, f in trace if f <= target), None)
    ref_final = float(min(f for _, f in trace))
    return {"tests": tests, "parameters": len(idx), "start": "A_eff x 0.7 on every trained entry",
            "kneeid": {"seconds_including_compile": kneeid_s, "seconds_compiled": kneeid_warm_s, "final_loss": kneeid_loss,
                       "iterations": res.iterations,
                       "final_loss_own_metric": kneeid_own_loss},
            "loss": "0.5 sum((p_sim - p_meas) / sigma)^2 at 100 Hz, NumPy model",
            "scipy": {"seconds_total": scipy_total, "final_loss": ref_final, "evaluations": len(trace),
                      "seconds_to_kneeid_loss": reach, "stopped": stopped,
                      "seconds_per_evaluation": scipy_total / max(len(trace), 1), "method": "solve_ivp LSODA rtol 1e-6 atol 1 Pa, piecewise; "
                      "least_squares trf, 2-point FD Jacobian, diff_step 1e-4"},
            "speedup": (reach / kneeid_s) if reach else None,
            "speedup_compiled": (reach / kneeid_warm_s) if reach else None,
            "speedup_lower_bound": None if reach else scipy_total / kneeid_s,
            "target": ">= 30x"}


# ----------------------------------------------------------------------------- gradient, batching, rtf
def _vessel_batch(rec, n):
    ids = [t for t in rec.tests if rec.tests[t].configuration == "vessel"][:n]
    return make_windows(rec, ids, None, 100.0)


def bench_gradient():
    rec = read_recording(DATA)
    truth = thesis_circuit()
    from kneeid.circuit import SolverSettings
    from kneeid.fit import FIT_SETTINGS, SparseLM, _sigmas, residual_function

    out = {}
    for label, ids, window in (("vessel, 8 tests", [t for t in rec.tests if rec.tests[t].configuration == "vessel"][:8], None),
                               ("free rod, 2 friction tests in 1 s windows", ["friction_05", "friction_12"], 1.0)):
        groups = ("valve.A_eff", "valve.b", "valve.beta") if window is None else ("friction", "cylinder.dead_volumes")
        param = Parametrisation(truth, groups)
        batches = make_windows(rec, ids, window, 100.0)
        sig = _sigmas(rec, ids)
        th = param.pack(truth)
        r_rev = residual_function(param, truth, batches, sig, SolverSettings(adjoint="recursive"))
        loss = jax.jit(lambda x: 0.5 * jnp.sum(r_rev(x) ** 2))
        vg = jax.jit(jax.value_and_grad(lambda x: 0.5 * jnp.sum(r_rev(x) ** 2)))
        # Each pair timed in turn (the median of each over the rounds), so that a drift of the
        # machine's speed during the section moves both alike: timed one after the other, the
        # free rod's sensitivity ratio read 4.6x and 6.8x ten minutes apart.
        t_f, t_g = _timeit_interleaved((lambda: jax.block_until_ready(loss(th)),
                                        lambda: jax.block_until_ready(vg(th))), rounds=5)
        # What kneeid's fits use: each window's Jacobian block over the parameters it depends
        # on, from the forward sensitivity equations (SparseLM.normal_equations: loss, gradient
        # J^T r and Gauss-Newton matrix J^T J), against the same object's loss alone.
        lm = SparseLM(param, truth, batches, sig, FIT_SETTINGS, window_states=False, table_prior=None, huber=None)
        t_lf, t_ne = _timeit_interleaved((lambda: lm.loss(th), lambda: lm.normal_equations(th)), rounds=11)
        cols = [int(np.sum(row < lm.P)) for b in lm.batches for row in np.asarray(b.index)]
        out[label] = {"parameters": int(th.shape[0]), "window_columns": [min(cols), max(cols)], "loss_s": t_f, "value_and_grad_s": t_g, "ratio": t_g / t_f,
                      "sensitivity_loss_s": t_lf, "sensitivity_value_grad_gn_s": t_ne, "sensitivity_ratio": t_ne / t_lf,
                      "target": "<= 5x"}
    return out


def bench_batching(quick=False):
    from kneeid.batch import VECTORISE_FROM
    from kneeid.circuit import SolverSettings
    from kneeid.fit import _batched_simulator

    truth = thesis_circuit()
    proto = {p.test_id: p for p in dynamic_protocols()}["vessel_sine_2Hz"]
    t = np.arange(0, 1.0, 5e-3)
    th = np.arange(0, 1.0, 1e-2)
    rng = np.random.default_rng(0)
    # Every path takes the circuit as an argument, as kneeid's simulators do (new parameters
    # reuse the compiled code): a closed-over circuit would spare the batched call the
    # flattening of its leaves that each single call pays.
    single = jax.jit(lambda c, i: c.simulate("vessel", i).signals["p_vessel"])
    vm = jax.jit(jax.vmap(lambda c, i: c.simulate("vessel", i).signals["p_vessel"], in_axes=(None, 0)))
    mp = jax.jit(lambda c, b: jax.lax.map(lambda i: c.simulate("vessel", i).signals["p_vessel"], b))
    lib = _batched_simulator("vessel", SolverSettings())
    steps_of = jax.jit(jax.vmap(lambda i: truth.simulate("vessel", i).num_steps))
    rows = []
    for n in ((1, 4, 8, 16, 64) if quick else (1, 2, 4, 8, 16, 64, 256)):
        ins = [make_inputs(t, command({**proto.signal, "amplitude": float(a)}, th), th, np.full(t.shape, 7e5),
                           initial=(float(p0), P_ATM, 0.0), channel=0, volume=4e-4)
               for a, p0 in zip(rng.uniform(1.0, 3.0, n), rng.uniform(1.5e5, 6e5, n))]
        batch, _ = stack(ins)
        # Calls of a millisecond: the four paths timed in turn, 15 rounds, the median of each,
        # so that neither one descheduled call nor a drift of the machine's speed during the
        # section sets a ratio (timed one after the other, one path ran 1.7x apart from itself).
        paths = (lambda: [jax.block_until_ready(single(truth, i)) for i in ins],
                 lambda: jax.block_until_ready(vm(truth, batch)),
                 lambda: jax.block_until_ready(mp(truth, batch)),
                 lambda: jax.block_until_ready(lib(truth, batch).signals["p_vessel"]))
        t_s, t_v, t_m, t_l = _timeit_interleaved(paths, rounds=15)
        # A vmapped adaptive solve steps every member until the slowest is done: the batch
        # pays n * max(steps) against the single calls' sum(steps).
        steps = np.asarray(steps_of(batch))
        rows.append({"N": n, "single_per_test_s": t_s / n, "vmap_per_test_s": t_v / n, "map_per_test_s": t_m / n,
                     "batched_per_test_s": t_l / n, "ratio_vmap_over_single": t_v / t_s, "ratio_map_over_single": t_m / t_s,
                     "ratio_batched_over_single": t_l / t_s, "library": "vmap" if n >= VECTORISE_FROM else ("direct" if n == 1 else "lax.map"),
                     "steps_max_over_mean": float(steps.max() / steps.mean())})
    return {"rows": rows, "test": "vessel, 1 s of the 2 Hz sine, random amplitude and start; batched: kneeid's "
            f"simulator (kneeid.batch.map_tests: lax.map below {VECTORISE_FROM} tests, vmap from there)",
            "target": "ratio <= 1"}


class _diffrax_jump_clipping:
    """Within this context kneeid's simulations clip their steps at the hold steps with
    diffrax's ``PIDController(jump_ts=...)`` instead of kneeid's ``_HoldJumps`` (traced
    functions only: jit inside it)."""

    def __enter__(self):
        import diffrax

        import kneeid.circuit as kc

        self._saved = kc._controller
        kc._controller = lambda st, inp, norm=None: diffrax.PIDController(
            rtol=st.rtol, atol=st.atol, jump_ts=inp.t_hold[1:] + inp.delay, **({} if norm is None else {"norm": norm}))

    def __exit__(self, *exc):
        import kneeid.circuit as kc

        kc._controller = self._saved


def bench_rtf(n_batch=64):
    truth = thesis_circuit()
    protos = {p.test_id: p for p in dynamic_protocols()}
    out = {}
    for conf, pid in (("vessel", "vessel_sine_2Hz"), ("cylinder_fixed", "fixed_rod_sine_2Hz"),
                      ("cylinder_free", "free_rod_sine_2Hz")):
        p = protos[pid]
        t = np.arange(0, p.duration, 1e-3)
        th = np.arange(0, p.duration, 1e-2)
        inp = make_inputs(t, command(p.signal, th), th, np.full(t.shape, 7e5), initial=p.initial, channel=0,
                          volume=4e-4)
        f = jax.jit(lambda i, conf=conf: truth.simulate(conf, i))
        # Milliseconds per call here: the median of many calls, so that one slow call does not set it.
        # The reference for kneeid's jump clipping (kneeid.circuit._HoldJumps): the same solve
        # with diffrax's own jump_ts, which takes the same steps; both timed in turn.
        with _diffrax_jump_clipping():
            f_ref = jax.jit(lambda i, conf=conf: truth.simulate(conf, i))
            f_ref(inp)
        # Precision: float32 (kneeid.simulate_float32, rtol = atol = 1e-5) against float64 at the
        # fits' 1e-6 and at float32's 1e-5 (which part is the tolerance, which the precision),
        # and each one's largest deviation from a float64 solve at rtol = atol = 1e-10.
        s64_loose = SolverSettings(rtol=FLOAT32_SETTINGS.rtol, atol=FLOAT32_SETTINGS.atol)
        f_loose = jax.jit(lambda i, conf=conf: truth.simulate(conf, i, s64_loose))
        exact = truth.simulate(conf, inp, SolverSettings(rtol=1e-10, atol=1e-10, max_steps=1_000_000)).signals
        sims = {"float64": f(inp), "float64_loose": f_loose(inp), "float32": simulate_float32(truth, conf, inp)}
        run_k, run_ref, run_loose, run_32 = _timeit_interleaved(
            (lambda: jax.block_until_ready(f(inp).signals), lambda: jax.block_until_ready(f_ref(inp).signals),
             lambda: jax.block_until_ready(f_loose(inp).signals),
             lambda: jax.block_until_ready(simulate_float32(truth, conf, inp).signals)), rounds=25)
        run = run_k
        precision = {}
        for label, sim, r, st in (("float64", sims["float64"], run_k, SolverSettings()),
                                  ("float64_loose", sims["float64_loose"], run_loose, s64_loose),
                                  ("float32", sims["float32"], run_32, FLOAT32_SETTINGS)):
            precision[label] = {"rtol": st.rtol, "atol": st.atol, "run_s": r, "real_time_factor": p.duration / r,
                                "steps": int(sim.num_steps),
                                "max_abs_error": {k: float(np.max(np.abs(np.asarray(sim.signals[k], np.float64)
                                                                          - np.asarray(exact[k]))))
                                                  for k in exact}}
        # Throughput: N variants of the test (command amplitude x U(0.8, 1.2)) in one vmapped
        # call, simulated seconds per wall second.
        rng = np.random.default_rng(0)
        variants = [make_inputs(t, command({**p.signal, "amplitude": float(p.signal["amplitude"] * k)}, th), th,
                                np.full(t.shape, 7e5), initial=p.initial, channel=0, volume=4e-4)
                    for k in rng.uniform(0.8, 1.2, n_batch)]
        batch, _ = stack(variants)
        fb = jax.jit(jax.vmap(lambda i, conf=conf: truth.simulate(conf, i).signals))
        run_b = _timeit(lambda: jax.block_until_ready(fb(batch)), repeats=2)
        simulate_float32(truth, conf, batch)  # compile
        run_b32 = _timeit(lambda: jax.block_until_ready(simulate_float32(truth, conf, batch).signals), repeats=2)
        precision["float32"]["batched_run_s"] = run_b32
        precision["float32"]["batched_real_time_factor"] = n_batch * p.duration / run_b32
        out[conf] = {"simulated_s": p.duration, "run_s": run, "real_time_factor": p.duration / run,
                     "jump_clipping_speedup": run_ref / run_k, "diffrax_jump_ts_run_s": run_ref,
                     "steps": int(f(inp).num_steps), "batch": n_batch, "batched_run_s": run_b,
                     "batched_real_time_factor": n_batch * p.duration / run_b, "precision": precision,
                     "target": ">= 1000"}
    t = np.arange(0, 10.0, 1e-3)
    inp = make_inputs(t, np.array([5.0]), np.array([0.0]), np.full(t.shape, 7e5), x_drive=0.05 * np.sin(2 * np.pi * 0.5 * t),
                      p_A_drive=np.full(t.shape, 5e5), p_B_drive=np.full(t.shape, P_ATM), piston_area=4.9e-4)
    f = jax.jit(lambda i: truth.simulate("cylinder_driven", i))
    run = _timeit(lambda: jax.block_until_ready(f(inp).signals), repeats=25)
    out["cylinder_driven"] = {"simulated_s": 10.0, "run_s": run, "real_time_factor": 10.0 / run, "target": ">= 1000"}
    return out


def bench_lockstep():
    """The fit's window Jacobians, all windows of a configuration in one vmapped batch against
    the sorted, equal-shape chunks of :func:`kneeid.fit.chunk_windows` (a vmapped adaptive
    solve steps its members in lockstep until the slowest is done)."""
    from kneeid.effects import SensorOffsets
    import equinox as eqx

    from kneeid.fit import FIT_SETTINGS, SparseLM, _batched_simulator, _sigmas, chunk_windows, default_split

    rec = read_recording(DATA)
    train, _ = default_split(rec)
    c = eqx.tree_at(lambda cc: cc.effects, thesis_circuit(), (SensorOffsets(),))
    out = {}
    for conf, groups in (("cylinder_free", ("friction", "cylinder.dead_volumes", "valve.A_eff", "effects")),
                         ("vessel", ("valve.A_eff", "valve.b", "valve.a", "valve.beta", "effects"))):
        ids = [t for t in train if rec.tests[t].configuration == conf]
        param = Parametrisation(c, groups)
        whole = [b for b in make_windows(rec, ids, 1.0, 100.0) if len(b.window_ids) > 16][:1]
        sig = _sigmas(rec, ids)
        row = {"windows": len(whole[0].window_ids)}
        for label, bs in (("one_batch", whole), ("sorted_chunks", chunk_windows(whole, c, FIT_SETTINGS))):
            lm = SparseLM(param, c, bs, sig, FIT_SETTINGS)
            th = jnp.asarray(lm.theta0)  # parameters and window states
            lm.normal_equations(th)  # compile
            row[f"{label}_normal_equations_s"] = _timeit(lambda: lm.normal_equations(th), repeats=2)
            row[f"{label}_loss_s"] = _timeit(lambda: lm.loss(th), repeats=2)
        sim = _batched_simulator(conf, FIT_SETTINGS)
        n = np.asarray(sim(c, whole[0].inputs).num_steps)
        row.update({"steps_min": int(n.min()), "steps_median": float(np.median(n)), "steps_max": int(n.max()),
                    "lockstep_efficiency": float(n.sum() / (n.max() * len(n))),
                    "speedup_normal_equations": row["one_batch_normal_equations_s"] / row["sorted_chunks_normal_equations_s"],
                    "speedup_loss": row["one_batch_loss_s"] / row["sorted_chunks_loss_s"]})
        out[conf] = row
    return out


def bench_devices():
    """The fit's window Jacobians (the bundled training tests' free-rod and vessel windows,
    cost-sorted chunks) on one host CPU device against all of them, each device solving its
    share of every chunk (:func:`kneeid.batch.over_devices`)."""
    from kneeid.effects import SensorOffsets
    import equinox as eqx

    from kneeid.fit import FIT_SETTINGS, SparseLM, _sigmas, chunk_windows, default_split

    rec = read_recording(DATA)
    train, _ = default_split(rec)
    c = eqx.tree_at(lambda cc: cc.effects, thesis_circuit(), (SensorOffsets(),))
    out = {}
    for conf, groups in (("cylinder_free", ("friction", "cylinder.dead_volumes", "valve.A_eff", "effects")),
                         ("vessel", ("valve.A_eff", "valve.b", "valve.a", "valve.beta", "effects"))):
        ids = [t for t in train if rec.tests[t].configuration == conf]
        param = Parametrisation(c, groups)
        batches = chunk_windows(make_windows(rec, ids, 1.0, 100.0), c, FIT_SETTINGS)
        lm = SparseLM(param, c, batches, _sigmas(rec, ids), FIT_SETTINGS)
        te = jnp.concatenate([jnp.asarray(lm.theta0), jnp.zeros(1)])
        row = {"windows": sum(int(np.sum(b.real)) if b.real is not None else len(b.window_ids) for b in batches),
               "chunks": len(batches), "devices": jax.local_device_count()}
        results = {}
        for label, devs in (("one_device", jax.local_devices()[:1]), ("all_devices", None)):
            def run(devs=devs):
                outs = []
                for (jac, _res, tg, mask, index, local), b in zip(lm.fns, batches):
                    outs.append(jac(te, c, lm.sig, b.inputs, tg, mask, index, local, devices=devs))
                jax.block_until_ready(outs)
                return outs
            results[label] = run()  # compile
            row[f"{label}_jacobians_s"] = _timeit(run, repeats=2)
        # Jacobian entries, relative to the largest of their chunk (the two compile the vmap at
        # different widths, and the adaptive steps follow the last bits of the arithmetic)
        row["max_relative_difference"] = float(max(
            np.max(np.abs(np.asarray(a[1]) - np.asarray(b[1]))) / max(np.max(np.abs(np.asarray(a[1]))), 1e-300)
            for a, b in zip(results["one_device"], results["all_devices"])))
        row["speedup"] = row["one_device_jacobians_s"] / row["all_devices_jacobians_s"]
        out[conf] = row
    return out


_COLD = """
import time, jax
jax.config.update("jax_enable_x64", True)
import numpy as np
from kneeid import make_inputs, thesis_circuit
c = thesis_circuit()
t = np.arange(0, 2.0, 1e-3); th = np.arange(0, 2.0, 1e-2)
inp = make_inputs(t, 5 + 2.5 * np.sin(4 * np.pi * th), th, np.full(t.shape, 7e5), initial=(2e5, 1e5, 0.0), volume=4e-4)
f = jax.jit(lambda i: c.simulate("vessel", i))
t0 = time.perf_counter(); lowered = f.lower(inp)
t1 = time.perf_counter(); compiled = lowered.compile()
t2 = time.perf_counter(); jax.block_until_ready(compiled(inp).signals)
t3 = time.perf_counter(); jax.block_until_ready(compiled(inp).signals); t4 = time.perf_counter()
print(t1 - t0, t2 - t1, t3 - t2, t4 - t3)
"""


def bench_coldstart():
    """Tracing, compilation and runs of one vessel simulation in fresh processes, without and
    with JAX's persistent compilation cache. diffrax's input checks (``eqx.error_if``: t0 < t1,
    save times inside [t0, t1]) are host callbacks at equinox's default ``EQX_ON_ERROR=raise``,
    and JAX does not cache a computation with host callbacks; with ``EQX_ON_ERROR=nan`` the
    checks are values and the cache stores it."""
    out = {}
    with tempfile.TemporaryDirectory() as cache, tempfile.TemporaryDirectory() as cache_nan:
        cases = (("no cache", {}),
                 ("persistent cache, first process", {"JAX_COMPILATION_CACHE_DIR": cache}),
                 ("persistent cache, second process", {"JAX_COMPILATION_CACHE_DIR": cache}),
                 ("persistent cache + EQX_ON_ERROR=nan, first process", {"JAX_COMPILATION_CACHE_DIR": cache_nan, "EQX_ON_ERROR": "nan"}),
                 ("persistent cache + EQX_ON_ERROR=nan, second process", {"JAX_COMPILATION_CACHE_DIR": cache_nan, "EQX_ON_ERROR": "nan"}))
        for label, env in cases:
            e = {**os.environ, **env, "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "0",
                 "JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES": "0"}
            p = subprocess.run([sys.executable, "-c", _COLD], capture_output=True, text=True, env=e, timeout=600)
            trace, comp, first, second = map(float, p.stdout.split())
            out[label] = {"trace_lower_s": trace, "compile_s": comp, "first_run_s": first,
                          "compile_plus_first_run_s": trace + comp + first, "run_s": second,
                          "ratio": (trace + comp + first) / second}
    return out


_LOOPS = """
import json, sys, time
import jax
jax.config.update("jax_enable_x64", True)
from kneeid.batch import use_cpu_cores
use_cpu_cores(1, whole_loops=sys.argv[1] == "whole")
import numpy as np
from kneeid import make_inputs, thesis_circuit
from kneeid.protocols import command, dynamic_protocols
from kneeid.fit import FIT_SETTINGS, Parametrisation, SparseLM, _sigmas, make_windows
from kneeid.recording import read_recording
c = thesis_circuit()
protos = {p.test_id: p for p in dynamic_protocols()}
out = {}
def timed(f, n):
    t0 = time.perf_counter(); jax.block_until_ready(f()); first = time.perf_counter() - t0
    ts = []
    for _ in range(n):
        t0 = time.perf_counter(); jax.block_until_ready(f()); ts.append(time.perf_counter() - t0)
    return first, float(np.median(ts))
for conf, pid in (("vessel", "vessel_sine_2Hz"), ("cylinder_fixed", "fixed_rod_sine_2Hz"), ("cylinder_free", "free_rod_sine_2Hz")):
    p = protos[pid]
    t = np.arange(0, p.duration, 1e-3); th = np.arange(0, p.duration, 1e-2)
    inp = make_inputs(t, command(p.signal, th), th, np.full(t.shape, 7e5), initial=p.initial, channel=0, volume=4e-4)
    f = jax.jit(lambda i, conf=conf: c.simulate(conf, i).signals)
    first, run = timed(lambda: f(inp), 25)
    out[conf] = {"first_call_s": first, "run_s": run, "real_time_factor": p.duration / run}
rec = read_recording(sys.argv[2])
ids = [t for t in rec.tests if rec.tests[t].configuration == "vessel"][:8]
param = Parametrisation(c, ("valve.A_eff", "valve.b", "valve.beta"))
lm = SparseLM(param, c, make_windows(rec, ids, None, 100.0), _sigmas(rec, ids), FIT_SETTINGS, window_states=False,
              table_prior=None, huber=None)
th = param.pack(c)
first, run = timed(lambda: lm.normal_equations(th), 3)
out["normal equations, vessel, 8 tests"] = {"first_call_s": first, "run_s": run}
print(json.dumps(out))
"""


def bench_loops():
    """The same simulations and normal equations with the solver's while loop compiled as one
    function (``kneeid.batch.use_cpu_cores``, what every entry point sets up) and as XLA's
    default sequence of separately dispatched kernels, each in its own single-device process."""
    res = {}
    for mode in ("whole", "kernels"):
        env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
        if mode == "kernels":
            env["XLA_FLAGS"] = "--xla_backend_extra_options=xla_cpu_small_while_loop_byte_threshold=0"
        p = subprocess.run([sys.executable, "-c", _LOOPS, mode, str(DATA)], capture_output=True, text=True, env=env,
                           timeout=1800)
        if p.returncode:
            raise RuntimeError(p.stderr[-2000:])
        res[mode] = json.loads(p.stdout.splitlines()[-1])
    return {k: {"whole_loops": res["whole"][k], "kernel_sequence": res["kernels"][k],
                "run_speedup": res["kernels"][k]["run_s"] / res["whole"][k]["run_s"],
                "first_call_ratio": res["whole"][k]["first_call_s"] / res["kernels"][k]["first_call_s"]}
            for k in res["whole"]}


def markdown(rep):
    L = ["# kneeid benchmarks", "", f"Machine: {rep['machine']}; {rep['date']}.", ""]
    if rep.get("dates"):
        devs = rep.get("section_devices", {})
        whole = {k for k, f in rep.get("section_xla_flags", {}).items() if "small_while_loop" in f}
        cores = rep.get("section_cores", {})
        notes = {k: ([f"{devs[k]} CPU devices"] if k in devs else []) + ["whole loops" if k in whole else "kernel sequence"]
                 + ([f"pinned to core {cores[k][0]}" if len(cores[k]) == 1 else f"{len(cores[k])} cores"] if k in cores else [])
                 for k in rep["dates"]}
        L += ["Sections measured: " + ", ".join(f"{k} {v} ({', '.join(notes[k])})" for k, v in rep["dates"].items()) + ".", "",
              "The rtf and batching sections are meant for one device on one core (`XLA_FLAGS=--xla_force_host_platform_device_count=1 "
              "python benchmarks/run.py --only rtf batching --pin-core 0`): with two host devices configured the same single-device "
              "calls ran ~30 % slower here (vessel RTF 108 against 153), and with one device but both cores free XLA's threads "
              "spread a vmapped solve over both and it runs slower than on one core (64 vessel tests in one vmapped call: 0.193 s "
              "unpinned on 2026-12-24 11:13 against 0.059 s pinned at 13:18; the same script run both ways in turn, 0.100 s "
              "against 0.056 s).", ""]
    if "scipy" in rep:
        s = rep["scipy"]
        sp = f"{s['speedup']:.1f}x" if s["speedup"] else f">= {s['speedup_lower_bound']:.1f}x (SciPy never reached kneeid's loss)"
        L += ["## kneeid vs SciPy (same fit, same start)", "",
              f"{s['parameters']} areas on {len(s['tests'])} vessel tests. kneeid: {s['kneeid']['seconds_including_compile']:.1f} s "
              f"(including compilation) to loss {s['kneeid']['final_loss']:.6g}; SciPy: {s['scipy']['seconds_to_kneeid_loss'] or float('nan'):.1f} s "
              f"to the same loss ({s['scipy']['evaluations']} residual evaluations, {s['scipy']['seconds_per_evaluation']:.1f} s each; "
              f"best {s['scipy']['final_loss']:.6g}; stopped: {s['scipy']['stopped']}). "
              f"Speed-up **{sp}** (target {s['target']})"
              + (f"; with kneeid's code already compiled ({s['kneeid']['seconds_compiled']:.1f} s) "
                 f"{s['speedup_compiled']:.1f}x." if s.get("speedup_compiled") else "."), ""]
    if "gradient" in rep:
        L += ["## Value-and-gradient over loss", "",
              "Reverse mode: `jax.value_and_grad` through diffrax (RecursiveCheckpointAdjoint) over the jitted loss. "
              "Sensitivities: what the fits use, `SparseLM.normal_equations` (loss, gradient and Gauss-Newton matrix from "
              "each window's forward sensitivities over the parameters it depends on) over `SparseLM.loss`. Each pair "
              "timed in turn, the median of each.", "",
              "| problem | parameters (per window) | loss (s) | value+grad, reverse (s) | ratio | loss (s) | value+grad+J^T J, sensitivities (s) | ratio | target |",
              "|---|---|---|---|---|---|---|---|---|"]
        for k, v in rep["gradient"].items():
            sens = (f"{v['sensitivity_loss_s']:.3f} | {v['sensitivity_value_grad_gn_s']:.3f} | {v['sensitivity_ratio']:.2f}"
                    if "sensitivity_ratio" in v else " | | ")
            per = f" ({v['window_columns'][0]}-{v['window_columns'][1]})" if "window_columns" in v else ""
            L.append(f"| {k} | {v['parameters']}{per} | {v['loss_s']:.3f} | {v['value_and_grad_s']:.3f} | {v['ratio']:.2f} | {sens} | <= 5 |")
        L.append("")
    if "batching" in rep:
        L += ["## Batching", "", f"{rep['batching']['test']}.", "",
              "| N | single per test (ms) | vmap / single | lax.map / single | kneeid | batched per test (ms) | ratio (target <= 1) | steps max / mean |",
              "|---|---|---|---|---|---|---|---|"]
        for r in rep["batching"]["rows"]:
            lock = f"{r['steps_max_over_mean']:.2f}" if "steps_max_over_mean" in r else ""
            alt = (f"{r['ratio_vmap_over_single']:.2f} | {r['ratio_map_over_single']:.2f} | {r['library']}"
                   if "ratio_map_over_single" in r else " | | vmap")
            L.append(f"| {r['N']} | {1e3 * r['single_per_test_s']:.2f} | {alt} | {1e3 * r['batched_per_test_s']:.2f} | "
                     f"{r['ratio_batched_over_single']:.2f} | {lock} |")
        L.append("")
    if "rtf" in rep:
        L += ["## Real-time factor", "", "One test per call, and N variants of it in one vmapped call (simulated seconds per wall second).", "",
              "| configuration | simulated (s) | steps | run (s) | RTF (target >= 1000) | batched N | batched run (s) | batched RTF | with diffrax's jump_ts (s) | jump clipping speed-up |",
              "|---|---|---|---|---|---|---|---|---|---|"]
        for k, v in rep["rtf"].items():
            b = (f"{v['batch']} | {v['batched_run_s']:.3f} | {v['batched_real_time_factor']:.0f}" if "batch" in v else " | | ")
            j = (f"{v['diffrax_jump_ts_run_s']:.4f} | {v['jump_clipping_speedup']:.2f}x" if "jump_clipping_speedup" in v else " | ")
            L.append(f"| {k} | {v['simulated_s']:.1f} | {v.get('steps', '')} | {v['run_s']:.4f} | {v['real_time_factor']:.0f} | {b} | {j} |")
        L += ["", "Jump clipping: kneeid clips each step at the next hold step of the command only "
              "(`kneeid.circuit._HoldJumps`), where diffrax's `jump_ts` compares every step with all of them; "
              "the steps are the same (tests/test_circuit.py), both timed in turn in this run."]
        L.append("")
        if any("precision" in v for v in rep["rtf"].values()):
            L += ["### Precision", "",
                  "Simulation in float32 (`kneeid.simulate_float32`, rtol = atol = 1e-5) against float64 at the fits' "
                  "tolerance (1e-6) and at float32's (1e-5), timed in turn in this run; the error is each solve's largest "
                  "deviation from a float64 solve at rtol = atol = 1e-10, per signal (Pa, m, N).", "",
                  "| configuration | precision | rtol | steps | run (s) | RTF | batched RTF | largest error |",
                  "|---|---|---|---|---|---|---|---|"]
            for k, v in rep["rtf"].items():
                for label, q in v.get("precision", {}).items():
                    err = ", ".join(f"{s_} {e:.2g}" for s_, e in q["max_abs_error"].items())
                    b = f"{q['batched_real_time_factor']:.0f}" if "batched_real_time_factor" in q else ""
                    L.append(f"| {k} | {label.split('_')[0]} | {q['rtol']:g} | {q['steps']} | {q['run_s']:.4f} | "
                             f"{q['real_time_factor']:.0f} | {b} | {err} |")
            L.append("")
    if "loops" in rep:
        L += ["## Whole loops against XLA's kernel sequence", "",
              "`kneeid.batch.use_cpu_cores` (every entry point) has XLA's CPU backend compile each while loop, the "
              "solver's among them, as one function; by default XLA runs a loop body over its size threshold as a "
              "sequence of separately dispatched kernels. Each mode in its own single-device process.", "",
              "| case | run, whole loops (s) | run, kernel sequence (s) | speed-up | RTF, whole / kernels | first call (compile + run), whole / kernels (s) |",
              "|---|---|---|---|---|---|"]
        for k, v in rep["loops"].items():
            w, q = v["whole_loops"], v["kernel_sequence"]
            rtf = f"{w['real_time_factor']:.0f} / {q['real_time_factor']:.0f}" if "real_time_factor" in w else ""
            L.append(f"| {k} | {w['run_s']:.4f} | {q['run_s']:.4f} | {v['run_speedup']:.2f}x | {rtf} | "
                     f"{w['first_call_s']:.1f} / {q['first_call_s']:.1f} |")
        L.append("")
    if "lockstep" in rep:
        L += ["## Lockstep: one batch against cost-sorted chunks", "",
              "The fit's 1 s windows of the bundled training tests, thesis circuit: loss and normal equations "
              "(forward-sensitivity Jacobians) with all windows of a configuration in one vmapped batch, and in "
              "`kneeid.fit.chunk_windows`'s chunks of at most 16 windows sorted by solver steps.", "",
              "| configuration | windows | steps min / median / max | lockstep efficiency | normal equations, one batch / chunks (s) | speed-up | loss, one batch / chunks (s) | speed-up |",
              "|---|---|---|---|---|---|---|---|"]
        for k, v in rep["lockstep"].items():
            L.append(f"| {k} | {v['windows']} | {v['steps_min']} / {v['steps_median']:.0f} / {v['steps_max']} | "
                     f"{v['lockstep_efficiency']:.2f} | {v['one_batch_normal_equations_s']:.2f} / {v['sorted_chunks_normal_equations_s']:.2f} | "
                     f"{v['speedup_normal_equations']:.2f}x | {v['one_batch_loss_s']:.2f} / {v['sorted_chunks_loss_s']:.2f} | {v['speedup_loss']:.2f}x |")
        L.append("")
    if "devices" in rep:
        L += ["## Devices: one host CPU device against one per core", "",
              "The fit's window Jacobians (forward sensitivities) of the bundled training tests' 1 s windows in "
              "`chunk_windows`' chunks, thesis circuit, each chunk split across the devices by "
              "`kneeid.batch.over_devices` (each device solves its share as its own vmap).", "",
              "| configuration | windows | chunks | devices | one device (s) | all devices (s) | speed-up | max relative difference of J |",
              "|---|---|---|---|---|---|---|---|"]
        for k, v in rep["devices"].items():
            L.append(f"| {k} | {v['windows']} | {v['chunks']} | {v['devices']} | {v['one_device_jacobians_s']:.2f} | "
                     f"{v['all_devices_jacobians_s']:.2f} | {v['speedup']:.2f}x | {v.get('max_relative_difference', float('nan')):.1e} |")
        L.append("")
    if "coldstart" in rep:
        L += ["## Cold start", "", "One vessel simulation (2 s) in a fresh process. JAX's persistent cache stores no "
              "computation with host callbacks, which diffrax's input checks are at equinox's default "
              "`EQX_ON_ERROR=raise`; with `EQX_ON_ERROR=nan` they are values and the compiled simulation is cached. "
              "Tracing (Python) is never cached.", "",
              "| case | trace + lower (s) | compile (s) | compile + first run, all (s) | run (s) | ratio |", "|---|---|---|---|---|---|"]
        for k, v in rep["coldstart"].items():
            tr = f"{v['trace_lower_s']:.2f} | {v['compile_s']:.2f}" if "compile_s" in v else " | "
            L.append(f"| {k} | {tr} | {v['compile_plus_first_run_s']:.2f} | {v['run_s']:.4f} | {v['ratio']:.0f} |")
        L.append("")
    return "\n".join(L) + "\n"


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", nargs="*", default=["rtf", "loops", "gradient", "batching", "lockstep", "devices", "coldstart", "scipy"])
    ap.add_argument("--quick", action="store_true", help="smaller problems (for a smoke test)")
    ap.add_argument("--scipy-budget", type=float, default=1200.0, help="seconds the SciPy reference may run")
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results"))
    ap.add_argument("--pin-core", type=int, default=None, metavar="K",
                    help="run on CPU core K alone (the targets' 'one CPU core'): with one host device but "
                         "two cores free, XLA's threads spread a vmapped solve over both, at a cost")
    a = ap.parse_args()
    if a.pin_core is not None:
        # Before JAX starts its backend: the threads it creates inherit the main thread's cores.
        from jax._src import xla_bridge

        if xla_bridge.backends_are_initialized():
            raise RuntimeError("--pin-core: JAX's backend started before the cores could be set")
        os.sched_setaffinity(0, {a.pin_core})
    import platform

    out = Path(a.out)
    # Sections not rerun are kept from the last report (each carries its own date).
    prev = out / "report.json"
    rep = json.loads(prev.read_text()) if prev.exists() else {}
    rep.update({"machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, jax {jax.__version__}, "
                           f"{jax.devices()[0].platform}", "date": time.strftime("%Y-%m-%d %H:%M")})
    fns = {"rtf": lambda: bench_rtf(16 if a.quick else 64), "loops": bench_loops, "gradient": bench_gradient, "batching": lambda: bench_batching(a.quick),
           "lockstep": bench_lockstep, "devices": bench_devices, "coldstart": bench_coldstart, "scipy": lambda: bench_scipy(a.quick, a.scipy_budget)}
    for k in a.only:
        print(f"benchmark {k} ...", flush=True)
        rep[k] = fns[k]()
        rep.setdefault("dates", {})[k] = time.strftime("%Y-%m-%d %H:%M")
        rep.setdefault("section_devices", {})[k] = jax.local_device_count()
        rep.setdefault("section_xla_flags", {})[k] = os.environ.get("XLA_FLAGS", "")
        rep.setdefault("section_cores", {})[k] = sorted(os.sched_getaffinity(0))
        print(json.dumps(rep[k], indent=1), flush=True)
        out.mkdir(parents=True, exist_ok=True)  # written after every section: partial results are kept
        for name, text in (("report.json", json.dumps(rep, indent=1)), ("report.md", markdown(rep))):
            tmp = out / (name + ".tmp")
            tmp.write_text(text)
            tmp.replace(out / name)
    print(f"wrote {out / 'report.md'}")


if __name__ == "__main__":
    main()
