"""Validation on a replicate recording (issue 4): the fitted circuit against a second run of
the virtual rig -- every protocol of the bundled data, another seed (new noise, new sensor
offsets, new supply ripple) -- that the fit never saw.

    python experiments/replicate_validation.py CHECKPOINT_JOINT.npz [...] [--seed 7] [--truth]
        [--replicate REP.h5] [--json OUT.json]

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
jax.config.update("jax_num_cpu_devices", len(__import__("os").sched_getaffinity(0)))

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
    a = ap.parse_args()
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
