"""Issue 4's recovery study: how close a fit started far from the truth came to it.

Reads a ``fit.json`` written by ``kneeid fit FILE --start perturbed:SEED`` on virtual-rig data
with no hidden effect (the truth is then the thesis circuit the rig runs) and reports: the
A_eff error over the open, determined table entries (target 3 %), the friction and dead-volume
errors (target 10 %), and the held-out MAE per signal against the sensor noise floor
(sqrt(2/pi) sigma, sigma estimated from each held-out recording; target 1.2x).

    kneeid fit data/default.h5 --out out/perturbed --start perturbed:1 --max-steps 30
    python experiments/perturbed_recovery.py out/perturbed/fit.json [--json out.json]
"""

import argparse
import json
from pathlib import Path

import numpy as np

from kneeid import read_recording, thesis_circuit
from kneeid.batch import measured
from kneeid.fit import noise_level
from kneeid.valve import PATHS


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("fit_json")
    ap.add_argument("--json", default=None)
    a = ap.parse_args()
    doc = json.loads(Path(a.fit_json).read_text())
    rec = read_recording(doc["recording"])
    truth = thesis_circuit()
    undetermined = set()
    for st in doc["optimizer"]["stages"]:
        undetermined |= set(st.get("undetermined", []))
    out = {"tables": {}, "friction": {}, "dead_volumes": {}, "heldout": {}}
    errs = []
    for p in PATHS:
        fitted = np.asarray(doc["parameters"]["valve"]["tables"][p]["A_eff_m2"])
        true = np.asarray(getattr(truth.valve, p).A_eff)
        det = [k for k in np.flatnonzero(true > 0) if f"valve.{p}.A_eff[{k}]" not in undetermined]
        e = np.abs(fitted[det] / true[det] - 1.0)
        errs += list(e)
        out["tables"][p] = {"determined": len(det), "open": int(np.sum(true > 0)), "max_error": float(e.max()),
                            "median_error": float(np.median(e)), "within_3pct": float(np.mean(e <= 0.03))}
    out["tables"]["all"] = {"max_error": float(np.max(errs)), "within_3pct": float(np.mean(np.asarray(errs) <= 0.03))}
    fr = doc["parameters"]["friction"]
    for d in ("positive", "negative"):
        tb = getattr(truth.friction, d)
        for k, f in (("F_sf_N", "F_sf"), ("F_cf_N", "F_cf"), ("C_vf_Ns_m", "C_vf"), ("xdot_s_m_s", "xdot_s"),
                     ("delta", "delta")):
            out["friction"][f"{d}.{f}"] = fr[d][k] / float(getattr(tb, f)) - 1.0
    for k, f in (("V_0A_m3", "V_0A"), ("V_0B_m3", "V_0B")):
        out["dead_volumes"][f] = doc["parameters"]["cylinder"][k] / float(getattr(truth.cylinder, f)) - 1.0
    ratios = {}
    for tid in doc["split"]["heldout"]:
        m = doc["metrics"].get(tid)
        if not m:
            continue
        for name, y in measured(rec.tests[tid]).items():
            if name in m and m[name]["mae"] is not None:
                floor = np.sqrt(2 / np.pi) * noise_level(y)
                ratios.setdefault(name, []).append(m[name]["mae"] / floor)
    out["heldout"] = {k: {"median_ratio": float(np.median(v)), "max_ratio": float(np.max(v)), "tests": len(v)}
                      for k, v in ratios.items()}
    print(json.dumps(out, indent=1))
    if a.json:
        Path(a.json).write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
