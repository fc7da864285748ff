"""Benchmark: which solver simulates the 5.5 s free-rod 2 Hz sine (section 4.6.1) fastest.

The free rod is the one configuration under the 1000x real-time target (benchmarks/run.py,
rtf section). Its steps are held by the friction of Eq 4.8: in the regularised zone
|v| < epsilon the friction's slope F_s / epsilon makes d(acc)/dv = -(dF_f/dv) / m a fast real
mode (about -2 500 1/s on this test), where an explicit method's step is stability-limited.
This script measures, in one run and on one device, for the same test:

* Tsit5 (kneeid's default) at the default tolerance and 100x looser (stability, not accuracy,
  holds its steps: 100x looser buys ~1.4x fewer steps);
* Tsit5 on the same circuit with epsilon x10 and x30 (friction slope 10x and 30x smaller): what
  removing the stiffness would buy at most;
* L-stable SDIRK (Kvaerno3, Kvaerno5) on the whole field;
* IMEX (KenCarp3, KenCarp5): the friction's acceleration -F_f / m implicit, the rest explicit;

each with accepted and rejected steps, run time (median, timed in turn), real-time factor
and the largest deviation of x and p_A from a Tsit5 solve at rtol = atol = 1e-10. JSON on
stdout. Usage:

    XLA_FLAGS=--xla_force_host_platform_device_count=1 python benchmarks/simulate_free_rod.py [--rounds 7]
"""

import argparse
import json
import time

from kneeid.batch import use_cpu_cores

use_cpu_cores()

import diffrax  # noqa: E402
import equinox as eqx  # noqa: E402
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

jax.config.update("jax_enable_x64", True)

from kneeid import SolverSettings, make_inputs, thesis_circuit  # noqa: E402
from kneeid.circuit import _controller  # noqa: E402
from kneeid.protocols import command, dynamic_protocols  # noqa: E402

CONF = "cylinder_free"


def _softened(circuit, k):
    f = circuit.friction
    return eqx.tree_at(lambda c: (c.friction.positive.epsilon, c.friction.negative.epsilon), circuit,
                       (f.positive.epsilon * k, f.negative.epsilon * k))


def _solve(circuit, inp, solver, tol, imex):
    """The free-rod solve of Circuit.simulate with a given solver; ``imex``: the friction's
    acceleration as the implicit term of a MultiTerm (KenCarp)."""
    scale = circuit._scale(CONF)
    aux = circuit.prepare(inp)

    def full(t, y, args):
        return circuit.rates(CONF, t, y * scale, inp, aux) / scale

    def friction_acc(t, y, args):
        s = y * scale
        f = circuit.friction.force(s[3], s[4:], s[2], s[0], s[1])
        return jnp.zeros_like(y).at[3].set(-f / circuit.cylinder.mass / scale[3])

    terms = (diffrax.MultiTerm(diffrax.ODETerm(lambda t, y, a: full(t, y, a) - friction_acc(t, y, a)),
                               diffrax.ODETerm(friction_acc)) if imex else diffrax.ODETerm(full))
    settings = SolverSettings(rtol=tol, atol=tol)
    sol = diffrax.diffeqsolve(terms, solver, inp.t[0], inp.t[-1], settings.dt0,
                              circuit.initial_state(CONF, inp) / scale, saveat=diffrax.SaveAt(ts=inp.t),
                              stepsize_controller=_controller(settings, inp), max_steps=200_000, throw=False)
    return sol.ys * scale, sol.stats["num_accepted_steps"], sol.stats["num_rejected_steps"], sol.result._value


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--rounds", type=int, default=7)
    a = ap.parse_args()
    proto = {p.test_id: p for p in dynamic_protocols()}["free_rod_sine_2Hz"]
    t = np.arange(0, proto.duration, 1e-3)
    th = np.arange(0, proto.duration, 1e-2)
    inp = make_inputs(t, command(proto.signal, th), th, np.full(t.shape, 7e5), initial=proto.initial,
                      channel=0, volume=4e-4)
    c = thesis_circuit()
    cases = [("Tsit5", c, diffrax.Tsit5(), 1e-6, False), ("Tsit5", c, diffrax.Tsit5(), 1e-4, False),
             ("Tsit5, epsilon x10", _softened(c, 10.0), diffrax.Tsit5(), 1e-6, False),
             ("Tsit5, epsilon x30", _softened(c, 30.0), diffrax.Tsit5(), 1e-6, False),
             ("Kvaerno3", c, diffrax.Kvaerno3(), 1e-4, False), ("Kvaerno5", c, diffrax.Kvaerno5(), 1e-4, False),
             ("KenCarp3 (friction implicit)", c, diffrax.KenCarp3(), 1e-4, True),
             ("KenCarp5 (friction implicit)", c, diffrax.KenCarp5(), 1e-4, True)]
    # The circuit and inputs are arguments, not constants of the compiled solve (as in kneeid's
    # simulators): XLA would otherwise fold them in, slowly.
    ref = jax.jit(lambda cc, ii: _solve(cc, ii, diffrax.Tsit5(), 1e-10, False))(c, inp)[0]
    fns, rows = [], []
    for label, circ, solver, tol, imex in cases:
        f = jax.jit(lambda cc, ii, solver=solver, tol=tol, imex=imex: _solve(cc, ii, solver, tol, imex))
        ys, acc, rej, res = f(circ, inp)
        fns.append(lambda f=f, circ=circ: jax.block_until_ready(f(circ, inp)[0]))
        row = {"solver": label, "rtol_atol": tol, "accepted_steps": int(acc), "rejected_steps": int(rej),
               "result": int(res)}
        if circ is c:
            row["max_abs_dx_um"] = float(np.max(np.abs(ys[:, 2] - ref[:, 2]))) * 1e6
            row["max_abs_dpA_Pa"] = float(np.max(np.abs(ys[:, 0] - ref[:, 0])))
        rows.append(row)
        print(f"{label} rtol {tol:.0e}: {int(acc)} accepted, {int(rej)} rejected", flush=True)
    # Timed in turn, round after round, so that a drift of the machine's speed sets no ratio.
    times = [[] for _ in fns]
    for _ in range(a.rounds):
        for f, ts in zip(fns, times):
            t0 = time.perf_counter()
            f()
            ts.append(time.perf_counter() - t0)
    base = float(np.median(times[0]))
    for row, ts in zip(rows, times):
        run = float(np.median(ts))
        row.update({"run_s": run, "real_time_factor": proto.duration / run, "run_over_tsit5_default": run / base})
    print(json.dumps({"test": proto.test_id, "simulated_s": proto.duration, "rows": rows}, indent=1))


if __name__ == "__main__":
    main()
