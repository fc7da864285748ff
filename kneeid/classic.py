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



def _psi_extended(r, b, a, beta):
    """Eq 4.19 (square restored, errata item 1) without the model's smoothing (NumPy)."""
    s = np.clip((r - b) / max(a - b, 1e-9), 0.0, 1.0)
    return np.where(r >= a, 0.0, PSI_CHOKED * (1.0 - s**2) ** beta)


def _segment(test) -> tuple[slice, float]:
    """The hold of an orifice test at its test command: of the holds between command changes,
    the one over which the vessel pressure rises most (a charge) or falls most (a discharge);
    the other hold only resets the vessel. Returns (samples, command in V)."""
    u = np.asarray(test.data["u"])
    p = np.asarray(test.data["p_vessel"])
    kind = test.attrs.get("kind", "")
    if kind not in ("orifice_charge", "orifice_discharge"):
        raise ValueError(f"test kind {kind!r} is not an orifice charge or discharge")
    edges = np.concatenate([[0], np.flatnonzero(np.abs(np.diff(u)) > 1e-3) + 1, [len(u)]])
    holds = [slice(int(a), int(b)) for a, b in zip(edges[:-1], edges[1:]) if b - a >= 10]
    if not holds:
        raise ValueError("no command hold of 10 samples or more")
    sign = 1.0 if kind == "orifice_charge" else -1.0
    sl = max(holds, key=lambda h: sign * (p[h.stop - 1] - p[h.start]))
    return sl, float(np.median(u[sl]))


def flow_function_fit(test, circuit: Circuit, smooth: int = 9) -> dict:
    """The thesis's per-test orifice identification (section 4.4.2, Table 4.2, extended
    column): Eq 4.20 with Eq 4.13 and the extended flow function (Eq 4.19) fitted by least
    squares to the discrete derivative of the moving-averaged vessel pressure over the test's
    hold, with the cracking ratio ``a`` predetermined as the largest recorded downstream to
    upstream pressure ratio (at most 1), Cd at the circuit's constant value and the vessel
    volume plus the circuit's dead volume. Bounds as Table 4.2: 0 <= b <= P_cr, 0 <= beta <= 1.
    Returns the command (V), path kind (``inlet`` / ``exhaust``), A_eff (m^2), b, a, beta and
    the RMS of the dP/dt residual (Pa/s)."""
    from scipy.optimize import least_squares

    from .gas import P_CR

    sl, u_test = _segment(test)
    d = test.data
    t = np.asarray(d["t"])[sl]
    p = moving_average(np.asarray(d["p_vessel"])[sl], smooth)
    ps = moving_average(np.asarray(d["p_supply"])[sl], smooth)
    dpdt = np.gradient(p, t)
    volume = float(test.attrs["vessel_volume_m3"]) + float(circuit.vessel.dead_volume)
    charge = test.attrs["kind"] == "orifice_charge"
    p_u, p_d = (ps, p) if charge else (p, np.full_like(p, P_ATM))
    r = p_d / p_u
    a = float(min(np.max(r), 1.0))
    alpha = float(circuit.heat.alpha_in if charge else circuit.heat.alpha_ex)
    cd = float(circuit.valve.cd(0.0))
    k = alpha * R_AIR * T_REF / volume * cd * p_u * np.sqrt(2.0 / (R_AIR * T_REF)) * (1.0 if charge else -1.0)
    # The first samples carry the command step's transient and the moving average's edge.
    keep = np.arange(len(t)) >= smooth
    scale = max(float(np.std(dpdt[keep])), 1.0)
    a0 = (choked_slope_area(t, p, ps, volume, circuit) if charge else exponential_discharge_area(t, p, volume, circuit))
    a0 = a0 if np.isfinite(a0) and a0 > 0 else 1e-7

    def res(x):
        A, b, beta = np.exp(x[0]), x[1], x[2]
        return (k * A * _psi_extended(r, b, a, beta) - dpdt)[keep] / scale

    b_hi = min(P_CR, a - 1e-6)
    x0 = np.array([np.log(a0), min(0.3, 0.9 * b_hi), 0.5])
    sol = least_squares(res, x0, bounds=([np.log(1e-12), 0.0, 1e-3], [np.log(1e-2), b_hi, 1.0]), x_scale=[1.0, 0.1, 0.1])
    rms = float(np.sqrt(np.mean((sol.fun * scale) ** 2)))
    return {"test": test.attrs.get("test_id"), "u": u_test, "path": "inlet" if charge else "exhaust",
            "A_eff": float(np.exp(sol.x[0])), "b": float(sol.x[1]), "a": a, "beta": float(sol.x[2]),
            "rms_Pa_s": rms, "converged": bool(sol.success)}


def classic_valve(circuit: Circuit, rec: Recording, test_ids, log=print) -> tuple[Circuit, list]:
    """The valve tables the thesis's procedure gives: :func:`flow_function_fit` on every
    orifice test of ``test_ids``, each estimate placed at its test command's grid node of its
    path (channel and inlet / exhaust), nodes between estimated ones linearly interpolated in
    u (as the thesis's lookup tables), nodes outside the tested range of a path left at the
    ``circuit``'s values. Returns the circuit and the per-test estimates."""
    v = circuit.valve
    grid = np.asarray(v.u_grid) + float(v.u_neutral) - float(v.u_nominal)
    est = {}
    rows = []
    for tid in test_ids:
        test = rec.tests[tid]
        if test.attrs.get("kind") not in ("orifice_charge", "orifice_discharge"):
            continue
        try:
            e = flow_function_fit(test, circuit)
        except (ValueError, KeyError) as exc:
            log(f"  classic orifice fit: {tid} skipped ({exc})")
            continue
        e["test"] = tid
        rows.append(e)
        path = f"{test.attrs['channel']}_{e['path']}"
        node = int(np.argmin(np.abs(grid - e["u"])))
        est.setdefault(path, {})[node] = e
    tables = {}
    for path, by_node in est.items():
        tb = getattr(v, path)
        nodes = np.array(sorted(by_node))
        vals = {f: np.asarray(getattr(tb, f), float).copy() for f in ("A_eff", "b", "a", "beta")}
        span = np.arange(nodes[0], nodes[-1] + 1)
        for f in vals:
            y = np.array([by_node[n][f] for n in nodes])
            vals[f][span] = np.interp(span, nodes, y)
        tables[path] = dataclasses.replace(tb, **{f: jnp.asarray(x) for f, x in vals.items()})
    for path, tb in tables.items():
        circuit = eqx.tree_at(lambda c, p=path: getattr(c.valve, p), circuit, tb)
    return circuit, rows
