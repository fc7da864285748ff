"""What the pressure-dependence candidate's kappa should read for the virtual rig's.

The rig (``kneeid.rig``) scales the static and Coulomb levels by (1 + kappa_rig (p_g / 5 bar)^0.8);
the candidate (``kneeid.effects.PressureDependentFriction``) scales the whole friction, viscous
part included, by (1 + kappa p_g / 5 bar), the Stribeck levels re-fitted with it. Along the
free-rod trajectories of a recording (velocity from the smoothed recorded position, p_g the mean
chamber gauge pressure, samples with |v| > 1 cm/s), this finds per direction the kappa whose
candidate form, its three levels fitted by least squares, best matches the rig's friction with
the thesis's Stribeck parameters (the rig's own): a quasi-static reading of the two forms'
equivalence, independent of any fit.

    python experiments/pressure_friction_form.py RECORDING.h5 [--kappa 0.15 0.2]
"""

import argparse

import numpy as np

from kneeid.friction import thesis_friction
from kneeid.gas import P_ATM
from kneeid.recording import read_recording


def samples(rec, smooth: int = 5):
    """(v, p_g) of the free-rod tests' samples, the ``smooth``-sample edges dropped."""
    V, PG = [], []
    for t in rec.tests.values():
        if t.configuration != "cylinder_free":
            continue
        tt, x, pa, pb = (np.asarray(t.data[k]) for k in ("t", "x", "p_A", "p_B"))
        v = np.gradient(np.convolve(x, np.ones(smooth) / smooth, mode="same"), tt)
        V.append(v[smooth:-smooth])
        PG.append((0.5 * (pa + pb) - P_ATM)[smooth:-smooth])
    return np.concatenate(V), np.maximum(np.concatenate(PG), 0.0)


def equivalent_kappa(v, p_g, kappa_rig: float, branch, grid=np.linspace(0.0, 0.5, 501)) -> tuple:
    """(kappa, viscous share of |F|): the candidate's kappa closest to the rig's form on these
    samples (one direction's, ``branch`` its Stribeck parameters)."""
    sp, p = np.abs(v), p_g / 5e5
    st = np.exp(-((sp / float(branch.xdot_s)) ** float(branch.delta)))
    sc = 1.0 + kappa_rig * (p + 1e-12) ** 0.8
    viscous = float(branch.C_vf) * sp
    F = sc * (np.asarray(branch.magnitude(sp)) - viscous) + viscous  # Eq 4.7 with F_s, F_c scaled
    basis = np.stack([np.ones_like(sp), sp, st], 1)
    cost = []
    for k in grid:
        A = (1.0 + k * p)[:, None] * basis
        c = np.linalg.lstsq(A, F, rcond=None)[0]
        cost.append(float(np.sum((A @ c - F) ** 2)))
    return float(grid[int(np.argmin(cost))]), float(np.mean(viscous / F))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("recording")
    ap.add_argument("--kappa", type=float, nargs="+", default=[0.15, 0.2])
    a = ap.parse_args()
    v, p_g = samples(read_recording(a.recording))
    fr = thesis_friction()
    print(f"{len(v)} samples; p_g 5/50/95 % quantiles {np.round(np.quantile(p_g, [0.05, 0.5, 0.95]) / 1e5, 2)} bar")
    for kr in a.kappa:
        row = []
        for name, sel, br in (("+", v > 0.01, fr.positive), ("-", v < -0.01, fr.negative)):
            k, visc = equivalent_kappa(v[sel], p_g[sel], kr, br)
            row.append(f"kappa_{name} {k:.3f} (viscous share {visc:.2f}, {int(sel.sum())} samples)")
        print(f"rig kappa {kr}: candidate's " + "; ".join(row))


if __name__ == "__main__":
    main()
