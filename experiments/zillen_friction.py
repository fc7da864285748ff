"""Friction identification on the real seal-friction recordings of Zillen, Vallery and Smit
(TU Delft 2021, CC0): the thesis's Stribeck model (Eq 4.7/4.8) fitted per seal and pressure
through the driven-piston model (F = F_p - F_f(v)), by the same block-sparse LM as every fit.

    python experiments/zillen_friction.py [../shared/real-data/zillen-seal-friction] [--out out/zillen]

Prints, per recording, the fitted parameters and the force residual (RMSE, MAE) before and
after, and writes a JSON summary.
"""

import argparse
import json
import sys
from pathlib import Path

import jax
import numpy as np

jax.config.update("jax_enable_x64", True)
from kneeid.batch import use_cpu_cores  # noqa: E402

use_cpu_cores()  # one host CPU device per core, before JAX starts its backend

from kneeid import thesis_circuit  # noqa: E402
from kneeid.fit import fit, metrics, simulate_tests  # noqa: E402
from kneeid.importers import import_zillen  # noqa: E402


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("folder", nargs="?", default=str(Path(__file__).resolve().parents[2] / "shared" / "real-data" / "zillen-seal-friction"))
    ap.add_argument("--out", default="out/zillen")
    ap.add_argument("--seals", nargs="*", default=["O-ring", "PK", "NAPN"])
    a = ap.parse_args()
    folder = Path(a.folder)
    if not folder.is_dir():
        sys.exit(f"{folder}: not found")
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    summary = {}
    for seal in a.seals:
        files = sorted(folder.glob(f"{seal}_*bar.csv"))
        rec = import_zillen(files)
        for tid in rec.tests:
            base = thesis_circuit()
            before = metrics(rec, simulate_tests(base, rec, [tid]))[tid]["F"]
            # One drive speed (about 10-15 mm/s) determines the friction level per direction, not
            # the Stribeck shape: fit the force levels of each branch, hold the shape.
            res = fit(base, rec, [tid], ("friction.levels",), max_steps=25, log=lambda s: None)
            after = metrics(rec, simulate_tests(res.circuit, rec, [tid]))[tid]["F"]
            fr = res.circuit.friction
            pars = {d: {k: float(getattr(getattr(fr, d), k)) for k in ("F_sf", "F_cf", "C_vf", "xdot_s", "delta")}
                    for d in ("positive", "negative")}
            v = np.gradient(rec.tests[tid].data["x"], rec.tests[tid].data["t"])
            pars["level_N"] = {d: float(np.mean(np.abs(fr(sg * np.median(np.abs(v[np.abs(v) > 5e-3]))))))
                               for d, sg in (("positive", 1.0), ("negative", -1.0))}
            summary[tid] = {"before": before, "after": after, "iterations": res.iterations,
                            "converged": res.converged, "parameters": pars}
            print(f"{tid:22s} F RMSE {before['rmse']:7.2f} -> {after['rmse']:6.2f} N  (MAE {after['mae']:5.2f} N, "
                  f"{res.iterations} it)  friction level + {pars['level_N']['positive']:6.2f} N, - {pars['level_N']['negative']:6.2f} N",
                  flush=True)
    (out / "zillen_friction.json").write_text(json.dumps(summary, indent=1))
    print(f"wrote {out / 'zillen_friction.json'}")


if __name__ == "__main__":
    main()
