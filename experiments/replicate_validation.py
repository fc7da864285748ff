"""Validation on a replicate recording (issue 4): the fitted circuit against a second run of
the virtual rig -- every protocol of the bundled data, another seed (new noise, new sensor
offsets, new supply ripple) -- that the fit never saw.

    python experiments/replicate_validation.py CHECKPOINT_JOINT.npz [...] [--seed 7] [--truth]
        [--replicate REP.h5] [--json OUT.json]
    python experiments/replicate_validation.py --fill-check    # the held-out nodes' fill-in bound

The default split holds out every fourth orifice test of a path, and a constant-command
orifice test visits one node of its path's table only: no training test visits the held-out
tests' nodes, so their MAE measures how well a fill-in between nodes guesses the truth there,
not the identified model (with the true tables and only the held-out nodes set to the mean of
their neighbours, 17 of the 24 held-out orifice tests are above 1.2x the noise floor). A
replicate recording asks the question the noise-floor criterion is about: does the fitted
circuit simulate new recordings of the operating points it was identified on to the noise?

Per replicate session the nuisances are re-estimated with the physical parameters held: the
six sensor offsets (``kneeid fit``'s machinery with the ``effects`` group alone, 1 s windows)
and each test's initial state (:func:`kneeid.fit.estimate_initial_states`). Then every test is
simulated whole; the summary gives MAE / noise floor (0.80 sigma, sigma from the data) per
signal, separately for the replicates of the training tests and of the held-out tests (the
default split of the replicate is the bundled data's: same test ids). ``--truth`` adds the
rig's own circuit as the reference (whole-test x of the slow friction tests is not at the
floor even there: the position integrates what the estimated initial state and offsets miss).
``--replicate`` keeps the generated recording at that path (and reuses it if it exists).
"""

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)
from kneeid.batch import use_cpu_cores  # noqa: E402

use_cpu_cores()  # one host CPU device per core, before JAX starts its backend

import equinox as eqx  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from kneeid import read_recording, thesis_circuit  # noqa: E402
from kneeid.batch import measured  # noqa: E402
from kneeid.effects import SensorOffsets  # noqa: E402
from kneeid.fit import (STAGES, Parametrisation, default_split, estimate_initial_states, fit, metrics,  # noqa: E402
                        noise_level, simulate_tests)

ROOT = Path(__file__).resolve().parents[1]


def evaluate(circuit, rec, log=print) -> dict:
    """MAE / noise floor per (test, signal) of whole-test simulations of ``rec`` after the
    session's offsets and initial states are re-estimated (parameters held)."""
    ids = [t for t in rec.tests if rec.tests[t].configuration != "cylinder_driven"]
    circuit = eqx.tree_at(lambda c: c.effects, circuit, (SensorOffsets(),))
    res = fit(circuit, rec, ids, ("effects",), window=1.0, max_steps=4, log=log)
    init = estimate_initial_states(res.circuit, rec, ids)
    m = metrics(rec, simulate_tests(res.circuit, rec, ids, initial_states=init))
    out = {}
    for t in ids:
        y = measured(rec.tests[t])
        for k, v in m[t].items():
            if not k.startswith("_") and k in y:
                out[(t, k)] = v["mae"] / (np.sqrt(2 / np.pi) * noise_level(y[k]))
    return out


def fill_check(log=print) -> dict:
    """The bound on held-out orifice tests of the default split: with the *true* circuit and
    only the held-out tests' table nodes set to the mean of their two true neighbours (all of
    A_eff, b, a, beta), the whole-test p_vessel of each held-out orifice test against the true
    one (same estimated initial states), as mean |error| / sigma and as the MAE / floor ratio
    that error gives over white noise of the data's sigma."""
    rec = read_recording(ROOT / "data" / "default.h5")
    held = [t for t in default_split(rec)[1] if t.startswith("orifice")]
    truth = thesis_circuit()
    path_of = {("A", "charge"): "A_inlet", ("A", "discharge"): "A_exhaust", ("B", "charge"): "B_inlet",
               ("B", "discharge"): "B_exhaust"}
    grid = np.asarray(truth.valve.u_grid)
    c = truth
    for t in held:
        _, ch, kind, level = t.split("_")
        k = int(np.argmin(np.abs(grid - float(level.replace("p", ".")))))
        for f in ("A_eff", "b", "a", "beta"):
            get = lambda cc, path=path_of[(ch, kind)], f=f: getattr(getattr(cc.valve, path), f)
            v = np.asarray(get(c)).copy()
            v[k] = 0.5 * (v[k - 1] + v[k + 1])
            c = eqx.tree_at(get, c, jnp.asarray(v))
    init = estimate_initial_states(truth, rec, held)
    s0 = simulate_tests(truth, rec, held, initial_states=init)
    s1 = simulate_tests(c, rec, held, initial_states=init)
    rng = np.random.default_rng(0)
    out = {}
    for t in held:
        sig = noise_level(measured(rec.tests[t])["p_vessel"])
        e = s1[t]["p_vessel"] - s0[t]["p_vessel"]
        n = rng.normal(0.0, sig, (200, len(e)))
        out[t] = (float(np.mean(np.abs(e)) / sig), float(np.mean(np.abs(n + e)) / np.mean(np.abs(n))))
    log("held-out orifice tests, true tables with their nodes filled from the neighbours: mean |e| / sigma, "
        "MAE / floor over white noise")
    for t, (a, b) in sorted(out.items(), key=lambda kv: -kv[1][1]):
        log(f"  {t:28s} {a:8.2f} {b:8.2f}")
    log(f"above 1.2x: {sum(b > 1.2 for _, b in out.values())} of {len(out)}")
    return out


def summary(label, r, held):
    lines = [f"{label}:"]
    for part, keep in (("training tests' replicates", lambda t: t not in held), ("held-out tests' replicates", lambda t: t in held)):
        lines.append(f" {part}")
        for k in ("p_vessel", "p_A", "p_B", "x", "F"):
            v = np.asarray([x for (t, s), x in r.items() if s == k and keep(t)])
            if len(v):
                lines.append(f"  {k:9s} median {np.median(v):.2f}  max {v.max():.2f}  above 1.2: {int(np.sum(v > 1.2))}/{len(v)}")
        worst = sorted(((x, t, s) for (t, s), x in r.items() if keep(t)), reverse=True)[:5]
        lines.append("  worst: " + ", ".join(f"{t}.{s} {x:.2f}" for x, t, s in worst))
    return "\n".join(lines)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("checkpoints", nargs="*", help="checkpoint_joint.npz of kneeid fit runs on data/default.h5")
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--truth", action="store_true", help="also evaluate the rig's own circuit")
    ap.add_argument("--replicate", help="where to keep the generated recording (reused if it exists)")
    ap.add_argument("--json", help="write the per-test ratios here")
    ap.add_argument("--fill-check", action="store_true", help="only the held-out nodes' fill-in bound (fill_check)")
    a = ap.parse_args()
    if a.fill_check:
        fill_check()
        return
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(a.replicate) if a.replicate else Path(tmp) / "replicate.h5"
        if not path.exists():
            # The bundled data's own recipe (README), another seed.
            subprocess.run([sys.executable, "-m", "kneeid.cli", "generate", "--out", str(path), "--seed", str(a.seed),
                            "--sample-rate", "200"], check=True)
        rec = read_recording(path)
    held = set(default_split(rec)[1])
    base = eqx.tree_at(lambda c: c.effects, thesis_circuit(), (SensorOffsets(),))
    param = Parametrisation(base, tuple(STAGES["joint"][0]) + ("effects",))
    runs = [("truth (the rig's circuit)", thesis_circuit())] if a.truth else []
    for ck in a.checkpoints:
        theta = np.load(ck)["theta"][:len(param.names())]
        c = param.unpack(jnp.asarray(theta), base)
        runs.append((ck, eqx.tree_at(lambda cc: cc.effects, c, ())))
    doc = {}
    for label, c in runs:
        r = evaluate(c, rec)
        doc[label] = {f"{t}.{s}": x for (t, s), x in r.items()}
        print(summary(f"{label}, replicate seed {a.seed}", r, held), flush=True)
        if a.json:
            tmp = Path(a.json + ".tmp")
            tmp.write_text(json.dumps(doc, indent=1))
            tmp.replace(a.json)


if __name__ == "__main__":
    main()
