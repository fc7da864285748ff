"""The thesis's own identification procedures, as baselines and as cheap starting points.

* :func:`friction_map` -- the quasi-static friction map of section 4.3.3: in mid-stroke
  windows of the friction tests where the piston moves at constant velocity (Fig 4.7), the
  piston's acceleration is nil, so the friction force equals the pressure force of Eq 4.3;
  one (velocity, force) point per window.
* :func:`fit_stribeck` -- the Stribeck curve of Eq 4.7 fitted to that map, per direction
  (Table I.2), by Levenberg-Marquardt (optimistix) on log-parameters.
* :func:`choked_slope_area` -- A_eff from the choked charge slope, Eq 4.21.
* :func:`exponential_discharge_area` -- A_eff from the choked discharge of Eq 4.23.

None of these solves the circuit ODE; they need seconds, and a joint fit started from them
begins near the answer (the map is the default first step of ``kneeid fit``).
"""

import dataclasses

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from .circuit import Circuit
from .friction import StribeckFriction
from .gas import P_ATM, PSI_CHOKED, R_AIR, T_REF
from .recording import Recording
from .signals import constant_velocity_windows, moving_average

_FIELDS = ("F_sf", "F_cf", "C_vf", "xdot_s", "delta")


def friction_map(rec: Recording, test_ids, circuit: Circuit, min_samples: int | None = None) -> list[dict]:
    """Quasi-static friction points: one per constant-velocity mid-stroke window of the
    free-rod tests ``test_ids``: velocity (m/s, slope of x), friction force (N, mean pressure
    force minus m a, Eq 4.2-4.3), the window's test and sample range."""
    cyl = circuit.cylinder
    out = []
    for tid in test_ids:
        test = rec.tests[tid]
        if test.configuration != "cylinder_free":
            continue
        d = test.data
        t = d["t"]
        fs = 1.0 / float(np.median(np.diff(t)))
        n_min = min_samples or max(10, int(0.05 * fs))
        for w in constant_velocity_windows(t, d["x"], stroke=float(cyl.stroke), min_samples=n_min):
            sl = slice(w["start"], w["stop"])
            f_p = np.asarray(cyl.piston_force(d["p_A"][sl], d["p_B"][sl]))
            acc = 2.0 * np.polyfit(t[sl] - t[sl][0], d["x"][sl], 2)[0]
            out.append({"test": tid, "start": w["start"], "stop": w["stop"], "velocity": w["velocity"],
                        "force": float(np.mean(f_p) - float(cyl.mass) * acc), "linear_fit_mae": w["linear_fit_mae"]})
    return out


def fit_stribeck(points: list[dict], start: StribeckFriction, max_steps: int = 200) -> tuple[StribeckFriction, dict]:
    """Fit Eq 4.7 per direction to friction-map points (least squares in force, parameters
    on a log scale so they stay positive). A direction with fewer than 3 points keeps its
    start values. Returns the friction model and a report (points and RMS residual per
    direction)."""
    import optimistix as optx

    report = {}
    branches = {}
    for name, sign in (("positive", 1.0), ("negative", -1.0)):
        br = getattr(start, name)
        pts = [(abs(p["velocity"]), sign * p["force"]) for p in points if np.sign(p["velocity"]) == sign]
        if len(pts) < 3:
            branches[name] = br
            report[name] = {"points": len(pts), "rms_N": None, "fitted": False}
            continue
        v, f = (jnp.asarray(a) for a in zip(*pts))
        free = _FIELDS if len(pts) >= 5 else ("F_cf", "C_vf")
        th0 = jnp.log(jnp.asarray([float(getattr(br, k)) for k in free]))

        def model(th, br=br, free=free):
            return eqx.tree_at(lambda b: [getattr(b, k) for k in free], br, list(jnp.exp(th)))

        def resid(th, args, v=v, f=f):
            return model(th).magnitude(v) - f

        sol = optx.least_squares(resid, optx.LevenbergMarquardt(rtol=1e-10, atol=1e-10), th0, max_steps=max_steps,
                                 throw=False)
        branches[name] = model(sol.value)
        r = np.asarray(resid(sol.value, None))
        report[name] = {"points": len(pts), "rms_N": float(np.sqrt(np.mean(r**2))), "fitted": True,
                        "parameters": list(free)}
    return dataclasses.replace(start, positive=branches["positive"], negative=branches["negative"]), report


def _choked_rate_factor(circuit: Circuit, volume: float, p_up: float | None = None) -> float:
    """dP/dt per unit A_eff in choked flow (Eq 4.20 with Eq 4.13 at psi = psi_choked):
    alpha R T / V * Cd * psi* * sqrt(2 / (R T)) [* p_up]."""
    heat = circuit.heat
    cd = float(circuit.valve.cd(0.0))
    k = cd * PSI_CHOKED * np.sqrt(2.0 / (R_AIR * T_REF)) * R_AIR * T_REF / volume
    return k * (float(heat.alpha_in) if p_up is not None else float(heat.alpha_ex))


def choked_slope_area(t, p_vessel, p_supply, volume: float, circuit: Circuit, b: float = 0.528) -> float:
    """Eq 4.21: in the choked part of a charge (p_v / p_s < b), dP_v/dt = alpha_in R T / V *
    A_eff Cd psi* p_s sqrt(2/(R T)); A_eff from the slope of a line through it (m^2)."""
    t, p = np.asarray(t), np.asarray(p_vessel)
    ps = float(np.median(p_supply))
    sel = (p / ps < b) & (p > 1.05 * P_ATM)
    if sel.sum() < 5:
        return float("nan")
    slope = np.polyfit(t[sel], moving_average(p[sel], 5), 1)[0]
    return float(slope / (_choked_rate_factor(circuit, volume, ps) * ps))


def exponential_discharge_area(t, p_vessel, volume: float, circuit: Circuit, b: float = 0.528) -> float:
    """Eq 4.23: in the choked part of a discharge (P_atm / p_v < b) the vessel pressure decays
    as P_v(0) exp(-A_eff Cd alpha psi* sqrt(2RT)/V t); A_eff from the slope of log p (m^2)."""
    t, p = np.asarray(t), np.asarray(p_vessel)
    sel = P_ATM / p < b
    if sel.sum() < 5:
        return float("nan")
    slope = np.polyfit(t[sel] - t[sel][0], np.log(p[sel]), 1)[0]
    return float(-slope / _choked_rate_factor(circuit, volume))


def initial_friction_from_map(circuit: Circuit, rec: Recording, test_ids, log=print) -> tuple[Circuit, dict]:
    """The circuit with its Stribeck friction replaced by the fit to the quasi-static map of
    the free-rod tests (unchanged if the map has too few points or the friction is not a
    :class:`StribeckFriction`)."""
    if not isinstance(circuit.friction, StribeckFriction):
        return circuit, {"points": 0}
    pts = friction_map(rec, test_ids, circuit)
    if len(pts) < 3:
        log(f"  friction map: {len(pts)} constant-velocity windows, too few; friction kept")
        return circuit, {"points": len(pts)}
    fr, rep = fit_stribeck(pts, circuit.friction)
    log(f"  friction map: {len(pts)} constant-velocity windows; Stribeck fit RMS "
        + ", ".join(f"{k} {v['rms_N']:.3g} N ({v['points']} points)" for k, v in rep.items() if v["rms_N"] is not None))
    return eqx.tree_at(lambda c: c.friction, circuit, fr), {"points": len(pts), **rep}

