"""Size a diagnosis scenario's concealed effect to the issue's "nominal fit's error at most
about twice the noise floor", from the nominal fit alone (no diagnosis is run, so no
candidate's result is seen).

    python experiments/size_scenarios.py [--out out/sizing] [--only NAME ...]

Each trial records the diagnosis protocols (200 Hz) from the virtual rig concealing one effect
at a trial magnitude, at a seed of its own (not a scenario's), fits the nominal model as
``kneeid diagnose`` does (:func:`kneeid.diagnose.nominal_fit`) and gives, per signal, the
held-out MAE of the whole-test simulations over the noise MAE sqrt(2 / pi) sigma (sigma the
rig's known noise; the ratio the scenario table reports as "nominal / noise"). The clean rig
at the same seed gives each signal's ratio r0 with nothing concealed. To first order the
effect's misfit m (in noise MAEs) is linear in its magnitude and adds to what the clean fit
leaves as sqrt(r0^2 + m^2). Sized so that the effect alone would put a perfect model's
residual at twice the noise (m = sqrt(3), the dev set's rule, session 23), on the signal the
effect shows on most, the magnitude is scaled by sqrt(3 / (r^2 - r0^2)): the ``scale``
column, applied to the trial's magnitude knob (``KNOBS``: which fields grow with the effect;
presliding's stiffnesses shrink). Where the clean fit itself is above the noise (whole-test x
of the free rod integrates its initial-state error: r0 1.79 on the clean trial) the scenario's
ratio is then sqrt(r0^2 + 3), not 2.

Rows are written to ``sizing.json`` after each trial (atomically; a rerun skips finished
trials).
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

from kneeid.diagnose import nominal_fit, simulate_whole  # noqa: E402
from kneeid.fit import metrics  # noqa: E402
from kneeid.protocols import diagnosis_protocols  # noqa: E402
from kneeid.rig import EFFECTS, VirtualRig  # noqa: E402

RATE_HZ = 200.0  # as experiments/diagnosis_scenarios.py
SEED = 950  # the trials' seed (no scenario uses it)

#: (trial name, {effect: overrides}) at a trial magnitude (the dev set's, where it had one).
TRIALS = [
    ("clean", {}),
    ("piston_leakage", {"piston_leakage": {"G_AB_kg_s_Pa": 0.8e-11, "G_rod_kg_s_Pa": 0.15e-11}}),
    ("position_dependent_friction", {"position_dependent_friction": {"bump": 0.2, "slope": 0.05}}),
    ("presliding", {"presliding": {}}),
    ("tube_dynamics", {"tube_dynamics": {"length_m": 1.5}}),
    ("valve_leakage", {"valve_leakage": {"G_kg_s_Pa": 0.6e-11}}),
]

#: Per effect: (field, +1 where the field grows with the effect, -1 where it shrinks).
KNOBS = {
    "piston_leakage": [("G_AB_kg_s_Pa", 1), ("G_rod_kg_s_Pa", 1)],
    "position_dependent_friction": [("bump", 1), ("slope", 1)],
    "presliding": [("k_N_m", -1)],
    "tube_dynamics": [("length_m", 1)],
    "valve_leakage": [("G_kg_s_Pa", 1)],
}


def ratios(effects: dict, seed: int, log) -> dict:
    """Held-out MAE of the nominal fit's whole-test simulations over the noise MAE, per signal."""
    rig = VirtualRig(effects=effects, seed=seed)
    rec = rig.record(diagnosis_protocols(), output_rate_hz=RATE_HZ)
    nf = nominal_fit(rec, log=log)
    m = metrics(rec, simulate_whole(nf.circuit, rec, list(rec.tests), log))
    out = {}
    for sig in ("p_vessel", "p_A", "p_B", "x", "F"):
        maes = [m[t][sig]["mae"] for t in nf.held if sig in m[t]]
        if maes:
            out[sig] = float(np.mean(maes)) / (np.sqrt(2.0 / np.pi) * rig.noise_std(sig, RATE_HZ))
    return out


def sized(effects: dict, r: dict, r0: dict) -> dict:
    """The signal the effect shows on most (largest r^2 - r0^2) and the magnitude scale that
    makes the effect's own misfit there sqrt(3) noise MAEs (None where the effect does not
    raise any ratio)."""
    excess = {s: r[s] ** 2 - r0.get(s, 1.0) ** 2 for s in r}
    sig = max(excess, key=excess.get)
    if excess[sig] <= 0:
        return {"signal": sig, "scale": None}
    scale = float(np.sqrt(3.0 / excess[sig]))
    name, over = next(iter(effects.items()))
    truth = {**EFFECTS[name]["defaults"], **over}
    new = {}
    for field, sign in KNOBS[name]:
        v = np.asarray(truth[field], float)
        new[field] = (v * scale if sign > 0 else v / scale).tolist()
    return {"signal": sig, "scale": scale, "sized": {name: new}}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default="out/sizing")
    ap.add_argument("--only", nargs="*")
    a = ap.parse_args()
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    path = out / "sizing.json"
    rows = json.loads(path.read_text()) if path.exists() else {}
    for name, effects in TRIALS:
        if a.only and name not in a.only and name != "clean":
            continue
        if name not in rows:
            t0 = time.time()
            r = ratios(effects, SEED, log=lambda s: print(f"[{name}] {s}", flush=True))
            rows[name] = {"effects": effects, "seed": SEED, "ratio": r, "seconds": time.time() - t0}
        for k, row in rows.items():  # every row from its stored ratios: the rule is applied here only
            if k != "clean":
                row |= sized(row["effects"], row["ratio"], rows["clean"]["ratio"])
        tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp")
        tmp.write_text(json.dumps(rows, indent=1))
        tmp.replace(path)
        row = rows[name]
        print(f"{name}: " + ", ".join(f"{s} {v:.2f}" for s, v in row["ratio"].items())
              + (f"; scale {row['scale']:.3g} on {row['signal']}: {row.get('sized')}" if row.get("scale") else "")
              + f" ({row['seconds']:.0f} s)", flush=True)


if __name__ == "__main__":
    sys.exit(main())
