"""Does the nominal model fit a clean rig that is not built like kneeid's own to its noise
floor?

    python experiments/foreign_rig.py [--out out/foreign_rig] [--only NAME ...] [--seed 952]

The project is judged on recordings from a rig simulator written independently of
kneeid's virtual rig, so the nominal model must reach the noise floor whoever wrote the rig.
kneeid's rig (`kneeid.rig.VirtualRig`) is built on the same circuit the diagnosis fits from:
the thesis's extended flow function with a constant discharge coefficient and its tables.
Each variant here records the diagnosis protocols (200 Hz, as
`experiments/diagnosis_scenarios.py`) from a clean rig -- no hidden effect -- whose circuit
differs from that start the way another author's might:

* ``home``: kneeid's own rig (the reference, the same seed);
* ``iso_constant``, ``theoretical_constant``: the valve described by ISO 6358 (1989) or the
  theoretical (Saint-Venant) flow function with the manufacturer's constant Cd, the thesis's
  tables for those models (Tables I.8-I.9, I.4-I.5);
* ``iso_pugi``: the valve described by ISO 6358 (1989) with a pressure-ratio discharge
  coefficient (Pugi), the thesis's own tables for that model (Tables I.10-I.11): another
  flow function and another table set, fitted independently by the thesis;
* ``theoretical_pugi``: the theoretical (Saint-Venant) flow function with Pugi's Cd, Tables
  I.6-I.7;
* ``extended_pugi``: the thesis's flow function with Pugi's Cd, Tables I.14-I.15;
* ``specimen``: the thesis's valve, but another cylinder specimen: friction levels, viscous
  coefficients and Stribeck velocities of each direction scaled by 0.8-1.25, dead volumes by
  1.3 and 0.8, and the valve's effective areas by a smooth +-8 % profile over the command;
* ``iso_specimen``: both.

For each it fits the nominal model as ``kneeid diagnose`` does
(:func:`kneeid.diagnose.nominal_fit`) and reports, per signal, the held-out tests' mean MAE
of whole-test simulations over the noise MAE sqrt(2 / pi) sigma (sigma the rig's known white
noise), the ratio the scenario table calls "nominal / noise". Rows go to ``foreign_rig.json``
after each variant (atomically; a rerun skips finished ones), each recording to
``<variant>_<seed>.h5`` (synthetic, says which variant made it), for ``kneeid fit`` or
``kneeid diagnose``.

Measured (seed 952, session 48, the nominal fit taking the thesis orifice model the fitted
vessel tests follow, :func:`kneeid.compare.select_flow_model`; held-out mean ratio p_vessel /
p_A / p_B / x / F, nominal loss): home 1.09 / 1.15 / 1.15 / 1.54 / 1.18, 2 565.8 (unchanged);
iso_constant 1.08 / 1.13 / 1.10 / 1.37 / 1.14, 2 332.7; theoretical_constant 1.09 / 1.09 / 1.08 /
1.41 / 1.11, 2 372.2; iso_pugi 1.03 / 1.04 / 1.08 / 1.41 / 1.09, 2 219.0; theoretical_pugi 1.03 /
1.04 / 1.05 / 1.36 / 1.10, 2 396.5; extended_pugi 1.04 / 1.16 / 1.09 / 1.26 / 1.14, 2 214.0. Each
rig's own model was chosen (score 1.3-1.5 against 2 460 or more for any other).

Before that choice (session 47: the extended function with a constant Cd always; held-out mean
ratio p_vessel / p_A / p_B / x / F, the fitted tests' in brackets where they matter):

* home 1.09 / 1.15 / 1.15 / 1.54 / 1.18, nominal loss 2 565.8;
* specimen 24.98 / 1.50 / 1.29 / 1.67 / 1.89 (fitted 1.05 / 1.11 / 1.04 / 1.18 / 1.04): fitted
  to the noise; the held-out vessel sine crosses table entries no fitted test visits, which
  keep the start's values (the diagnosis re-estimates them on each held-out test);
* iso_constant 11.32 / 30.11 / 37.77 / 14.76 / 12.02, loss 349 300.6; theoretical_constant
  22.15 / 32.88 / 43.39 / 16.58 / 16.05, loss 142 919.8; iso_pugi 66.69 / 47.90 / 59.49 / 48.17
  / 30.45 (fitted 39.83 / 23.39 / 25.33 / 46.01 / 7.62), loss 453 407.0; theoretical_pugi 67.73
  / 47.62 / 55.83 / 55.59 / 25.00, loss 447 205.0: a valve unlike the thesis's is not fitted.

With the cracking ratio a freed in the nominal fit (``kneeid.diagnose.NOMINAL_GROUPS`` plus
``valve.a``): iso_constant loss 2 731.0, fitted tests 1.03 / 1.37 / 1.42 / 1.54 / 1.14 (held
out 11.17 / 6.18 / 23.11 / 1.87 / 41.58, the unvisited entries), and its whole diagnosis
concludes none (2 891 s); theoretical_pugi loss 30 895.6 (12x the noise in 2 L / n), whole-test
fitted p_A 40x: a pressure-ratio Cd is not followed by the extended function's shape alone
(``kneeid compare-flow`` on it: extended/constant 0.60 kPa median MAE on the orifice tests,
any model with Pugi's Cd 0.13 kPa, the noise); home loss 2 501.6 but held out 1.18 / 1.78 /
1.32 / 1.61 / 2.01 (the extra freedom fits the fitted tests' nodes and predicts the others
worse).
"""

import argparse
import json
import os
import sys
import time
from pathlib import Path

import jax
import numpy as np

jax.config.update("jax_enable_x64", True)

import equinox as eqx  # noqa: E402
import jax.numpy as jnp  # noqa: E402

from kneeid.batch import use_cpu_cores  # noqa: E402
from kneeid.circuit import thesis_circuit  # noqa: E402
from kneeid.diagnose import nominal_fit, simulate_whole  # noqa: E402
from kneeid.fit import metrics  # noqa: E402
from kneeid.protocols import diagnosis_protocols  # noqa: E402
from kneeid.recording import write_recording  # noqa: E402
from kneeid.rig import VirtualRig  # noqa: E402

RATE_HZ = 200.0
SIGNALS = ("p_vessel", "p_A", "p_B", "x", "F")


def _specimen(c):
    """Another specimen of the same circuit: each direction's Stribeck parameters scaled,
    dead volumes changed, effective areas on a smooth profile over the command."""
    scale = {"positive": {"F_sf": 1.25, "F_cf": 0.85, "C_vf": 1.2, "xdot_s": 0.8},
             "negative": {"F_sf": 0.8, "F_cf": 1.15, "C_vf": 0.85, "xdot_s": 1.2}}
    for branch, s in scale.items():
        for field, f in s.items():
            c = eqx.tree_at(lambda cc: getattr(getattr(cc.friction, branch), field), c,
                            getattr(getattr(c.friction, branch), field) * f)
    c = eqx.tree_at(lambda cc: (cc.cylinder.V_0A, cc.cylinder.V_0B), c,
                    (c.cylinder.V_0A * 1.3, c.cylinder.V_0B * 0.8))
    u = c.valve.u_grid
    for k, path in enumerate(("A_inlet", "A_exhaust", "B_inlet", "B_exhaust")):
        profile = 1.0 + 0.08 * jnp.sin(2 * np.pi * u / 10.0 * (1.5 + 0.5 * k) + k)
        c = eqx.tree_at(lambda cc: getattr(cc.valve, path).A_eff, c, getattr(c.valve, path).A_eff * profile)
    return c


VARIANTS = {
    "home": lambda: thesis_circuit(),
    "iso_constant": lambda: thesis_circuit("iso1989", "constant"),
    "theoretical_constant": lambda: thesis_circuit("theoretical", "constant"),
    "iso_pugi": lambda: thesis_circuit("iso1989", "pugi"),
    "extended_pugi": lambda: thesis_circuit("extended", "pugi"),
    "theoretical_pugi": lambda: thesis_circuit("theoretical", "pugi"),
    "specimen": lambda: _specimen(thesis_circuit()),
    "iso_specimen": lambda: _specimen(thesis_circuit("iso1989", "pugi")),
}


def ratios(name: str, circuit, seed: int, log, save: Path | None = None) -> dict:
    """Held-out MAE of the nominal fit's whole-test simulations over the noise MAE, per
    signal (mean and max over the held-out tests), and the fitted tests' mean."""
    rig = VirtualRig(seed=seed, circuit=circuit, circuit_label=f"foreign rig variant {name!r} "
                     f"(experiments/foreign_rig.py)")
    rec = rig.record(diagnosis_protocols(), output_rate_hz=RATE_HZ)
    if save is not None and not save.exists():
        write_recording(rec, save)
    nf = nominal_fit(rec, log=log)
    m = metrics(rec, simulate_whole(nf.circuit, rec, list(rec.tests), log))
    out = {}
    for sig in SIGNALS:
        floor = np.sqrt(2.0 / np.pi) * rig.noise_std(sig, RATE_HZ)
        held = [m[t][sig]["mae"] / floor for t in nf.held if sig in m[t]]
        fitted = [m[t][sig]["mae"] / floor for t in nf.train if sig in m[t]]
        if held:
            worst = max(range(len(held)), key=held.__getitem__)
            out[sig] = {"held_mean": float(np.mean(held)), "held_max": float(held[worst]),
                        "held_worst_test": [t for t in nf.held if sig in m[t]][worst],
                        "fitted_mean": float(np.mean(fitted)) if fitted else None}
    return out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default="out/foreign_rig")
    ap.add_argument("--only", nargs="*", choices=sorted(VARIANTS))
    ap.add_argument("--seed", type=int, default=952, help="the rig's seed (no scenario's)")
    a = ap.parse_args()
    use_cpu_cores()
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    path = out / "foreign_rig.json"
    rows = json.loads(path.read_text()) if path.exists() else {}
    for name, make in VARIANTS.items():
        if a.only and name not in a.only:
            continue
        key = f"{name}@{a.seed}"
        if key not in rows:
            t0 = time.time()
            r = ratios(name, make(), a.seed, log=lambda s: print(f"[{name}] {s}", flush=True),
                       save=out / f"{key.replace('@', '_')}.h5")
            rows[key] = {"variant": name, "seed": a.seed, "ratio": r, "seconds": time.time() - t0}
            tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp")
            tmp.write_text(json.dumps(rows, indent=1))
            tmp.replace(path)
        row = rows[key]
        print(f"{name} (seed {a.seed}): " + ", ".join(
            f"{s} {v['held_mean']:.2f} (max {v['held_max']:.2f} {v['held_worst_test']})" for s, v in row["ratio"].items())
            + f" ({row['seconds']:.0f} s)", flush=True)


if __name__ == "__main__":
    sys.exit(main())
