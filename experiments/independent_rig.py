"""A second rig, written apart from kneeid: does the nominal model fit it to its noise floor?

    python experiments/independent_rig.py [--out out/independent_rig] [--seed 953]
        [--rate 1000] [--flow extended|iso] [--stop hard|spring] [--only-record]

The project is judged on recordings from a rig simulator written by someone else. Every rig
kneeid had tried (``kneeid.rig.VirtualRig`` and ``experiments/foreign_rig.py``'s variants) is
built on kneeid's own circuit code: the same smoothed kinks, the same end-stop contact, the
same file writer. This one shares nothing with the package but the thesis's tables (``data/
thesis``, appendix I) and the test protocols (appendix H, ``kneeid.protocols``). It is what
another author would write from chapter 4 of the thesis, in NumPy and SciPy:

* the valve's four flow paths (inlet and exhaust of each channel), each the orifice equation
  Eq 4.13 with Festo's constant Cd (0.575, Table I.3) and the extended flow function Eq 4.19
  (``--flow extended``, Tables I.12-I.13) or ISO 6358 (1989), Eq 4.15-4.17 (``--flow iso``,
  Tables I.8-I.9), with the errata's squares; the table columns read by linear interpolation
  over the command (a Simulink lookup table), the kinks left sharp (choked/subsonic at b, the
  closed path at r = a, the reversal of a path whose downstream pressure exceeds its upstream);
* the chambers' pressures, Eq 4.4, and the vessel's, Eq 4.20: alpha_in on the inflow, alpha_ex
  on the outflow of each chamber, alpha on the volume change, one temperature (Table 4.1);
* the piston, Eq 4.2-4.3, with the friction of Eq 4.7-4.8 as printed (the linear branch below
  epsilon unsmoothed, Table I.2 per direction), and end stops either hard (``--stop hard``,
  the default: the piston stops dead at +-L/2 and stays until the net force pulls it back
  into the stroke; the solver stops on the contact event) or a spring-damper (``--stop
  spring``: 2e7 N/m, 2e3 N s/m, pushing only);
* the command held at 100 Hz, a constant 7 bar abs supply, white Gaussian sensor noise of its
  own levels (pressure 200 Pa, x 5 um, F 0.8 N) and one constant offset per sensor and file
  (uniform in +-200 Pa, +-10 um, +-0.8 N), no quantisation; captured at ``--rate`` Hz (1 kHz,
  the reference rig's, by default);
* integrated by ``scipy.integrate.solve_ivp`` (LSODA, rtol 1e-7) over each hold period;
* written to HDF5 with h5py directly from the recording-format spec, not with
  ``kneeid.recording.write_recording`` (so kneeid's reader meets another writer too).

It records the diagnosis protocols (``kneeid.protocols.diagnosis_protocols``), clean (no hidden
effect), then fits the nominal model as ``kneeid diagnose`` does
(:func:`kneeid.diagnose.nominal_fit`) and reports per signal the held-out and fitted tests'
mean MAE of whole-test simulations over the noise MAE sqrt(2 / pi) sigma, the ratio
``experiments/foreign_rig.py`` reports. Rows go to ``independent_rig.json`` (atomically).
:func:`simulate` is also what ``tests/test_circuit.py`` compares kneeid's circuit against.

Measured (seed 953, 1 kHz, extended flow, hard stops; session 49; held-out mean ratio p_vessel /
p_A / p_B / x / F, fitted tests' in brackets): with the stroke held at Table I.1's 160 mm, 1.08
/ 1.14 / 1.41 / 2.82 / 1.28 (x 2.12): the piston rests on the hard stops 10 um short of where
kneeid's 1e8 N/m contact puts it; with the stroke trained (``cylinder.stroke``) and a window at
rest kept at each end of a test's travel, 1.08 / 1.15 / 1.40 / 1.53 / 1.29 (1.07 / 1.01 / 1.03 /
1.20 / 1.01), kneeid's own rig's x (1.53). The held-out p_B's worst, 1.97 on the fixed-rod
square, is a 1 kPa transient after its step to 6.1 V, where the fitted tables extrapolate (with
the thesis's parameters the two implementations agree on that test within 3 Pa). kneeid's
table corners were rounded over +-5 mV about each node, and the protocols' commands sit on the
nodes: the cracking ratio read there was off (0.21009 for 0.21 at 5.4 V), a small-opening
vessel settled 213 Pa from this rig's, and this rig's clean 200 Hz recording was diagnosed as
a valve null offset. Since session 50 ``kneeid.valve.interp_c1`` bends the corners beside the
node, through its value (that vessel: 1.4 Pa MAE from this rig's, was 169). Its clean 200 Hz
recording was then diagnosed as a piston leakage: kneeid fed the valve the recorded supply
averaged over 3 samples, and a chamber at rest against the supply rectified that noise (it
fills to a p_s on the peaks and the path is closed above). Since session 51 the model is fed
the supply denoised (``kneeid.batch.supply_estimate``), and that recording is diagnosed
``none`` (2 402 s; nominal loss 2 318.4, was 2 415.0).
"""

import argparse
import datetime
import json
import os
import sys
import time
from pathlib import Path

import numpy as np
from scipy.integrate import solve_ivp

DATA = Path(__file__).resolve().parents[1] / "data" / "thesis"

# Table 4.1 and Table I.1.
P_ATM = 1.0e5
T_0 = 293.15
C_P, C_V = 1005.0, 718.0
R = C_P - C_V
GAMMA = 1.4  # Table I.1 (c_p / c_v of its rounded heats is 1.3997)
PSI_CHOKED = (2.0 / (GAMMA + 1.0)) ** (1.0 / (GAMMA - 1.0)) * np.sqrt(GAMMA / (GAMMA + 1.0))  # Eq 4.12
CD = 0.575  # Table I.3, Festo's ISO 6358 data
P_SUPPLY = 7.0e5

NOISE = {"pressure": 200.0, "x": 5e-6, "F": 0.8}
OFFSET = {"pressure": 200.0, "x": 1e-5, "F": 0.8}
SIGNALS = ("p_vessel", "p_A", "p_B", "x", "F")

TABLES = {"extended": ("table_I_12_extended_constcd_inlet.csv", "table_I_13_extended_constcd_exhaust.csv"),
          "iso": ("table_I_8_iso_constcd_inlet.csv", "table_I_9_iso_constcd_exhaust.csv")}


def _scalars() -> dict:
    return json.loads((DATA / "scalars_and_protocols.json").read_text())


class Valve:
    """The four flow paths of the MPYE valve: ``path(channel, side)`` reads A_eff, b, a, beta at
    a command by linear interpolation of the thesis's table for that path."""

    def __init__(self, flow: str = "extended"):
        if flow not in TABLES:
            raise ValueError(f"flow must be one of {sorted(TABLES)}, not {flow!r}")
        self.flow = flow
        self.tables = {}
        for side, name in zip(("inlet", "exhaust"), TABLES[flow]):
            raw = np.genfromtxt(DATA / name, delimiter=",", names=True)
            for ch in "AB":
                self.tables[ch, side] = (raw["u_V"], np.stack([raw[f"{ch}_Aeff_m2"], raw[f"{ch}_b"],
                                                                raw[f"{ch}_a"], raw[f"{ch}_beta"]]))

    def path(self, channel: str, side: str, u: float):
        grid, cols = self.tables[channel, side]
        return [float(np.interp(u, grid, c)) for c in cols]

    def psi(self, r: float, b: float, a: float, beta: float) -> float:
        """Flow function at the pressure ratio r = P_d / P_u <= 1."""
        if self.flow == "iso":  # Eq 4.16-4.17 (errata 1: the quarter ellipse), a = 1, beta = 1/2
            a, beta = 1.0, 0.5
        if r <= b:
            return PSI_CHOKED
        if r >= a:
            return 0.0
        return PSI_CHOKED * (1.0 - ((r - b) / (a - b)) ** 2) ** beta  # Eq 4.19 (errata 1)

    def mass_flow(self, channel: str, side: str, u: float, p_up: float, p_down: float) -> float:
        """Mass flow (kg/s) from the path's nominal upstream to its downstream, Eq 4.13;
        negative when the pressures are the other way round (the path then carries the
        flow back, with the same orifice)."""
        A, b, a, beta = self.path(channel, side, u)
        if A <= 0.0:
            return 0.0
        if p_up < p_down:
            return -self.mass_flow(channel, side, u, p_down, p_up)
        # For ISO 6358 Eq 4.15-4.16 give m = rho_0 q = Cd A P_u sqrt(2 / (R T_0)) psi_choked psi_ISO.
        return A * CD * self.psi(p_down / p_up, b, a, beta) * p_up * np.sqrt(2.0 / (R * T_0))

    def chamber_flows(self, channel: str, u: float, p: float, p_supply: float) -> tuple:
        """(inflow, outflow) of the load on ``channel`` at pressure p, both >= 0 (kg/s)."""
        inlet = self.mass_flow(channel, "inlet", u, p_supply, p)     # supply -> load
        exhaust = self.mass_flow(channel, "exhaust", u, p, P_ATM)    # load -> atmosphere
        return max(inlet, 0.0) + max(-exhaust, 0.0), max(-inlet, 0.0) + max(exhaust, 0.0)


class Cylinder:
    """DNC-50-160 (Table I.1) with the friction of Table I.2 (Eq 4.7-4.8)."""

    def __init__(self, stop: str = "hard"):
        s = _scalars()
        a = s["actuator_table_I_1"]
        self.L = a["L_stroke_m"]
        self.A_pA, self.A_pB, self.A_r = a["A_pA_m2"], a["A_pB_m2"], a["A_r_m2"]
        self.V_0A, self.V_0B = a["V_0A_m3"], a["V_0B_m3"]
        self.alpha_in, self.alpha_ex, self.alpha = a["alpha_in"], a["alpha_ex"], a["alpha"]
        self.mass = a["m_L_kg"] + a["m_p_kg"] + a["m_r_kg"]
        self.friction_table = s["friction_table_I_2"]
        if stop not in ("hard", "spring"):
            raise ValueError(f"stop must be 'hard' or 'spring', not {stop!r}")
        self.stop = stop
        self.k_stop, self.c_stop = 2e7, 2e3

    def friction(self, v: float) -> float:
        """Eq 4.8 with S(v) of Eq 4.7, the branch of v's sign (v = 0 gives 0)."""
        br = self.friction_table["positive_velocity" if v >= 0 else "negative_velocity"]
        speed = abs(v)
        S = br["F_cf_N"] + br["C_vf_Ns_m"] * speed + (br["F_sf_N"] - br["F_cf_N"]) * np.exp(
            -((speed / br["xdot_s_m_s"]) ** br["delta"]))
        if speed > br["epsilon_m_s"]:
            return float(np.sign(v) * S)
        return float(v / br["epsilon_m_s"] * S)

    def piston_force(self, p_A, p_B):
        return p_A * self.A_pA - p_B * self.A_pB - P_ATM * self.A_r  # Eq 4.3

    def stop_force(self, x: float, v: float) -> float:
        if self.stop != "spring":
            return 0.0
        h = 0.5 * self.L
        if x > h:
            return min(0.0, -self.k_stop * (x - h) - self.c_stop * v)
        if x < -h:
            return max(0.0, self.k_stop * (-h - x) - self.c_stop * v)
        return 0.0


def _rhs(conf, valve, cyl, u, p_supply, channel, volume, x_fixed):
    """Right-hand side of one hold period (command u constant)."""
    h = 0.5 * cyl.L

    def vessel(t, y):
        m_in, m_out = valve.chamber_flows(channel, u, y[0], p_supply)
        return [R * T_0 / volume * (cyl.alpha_in * m_in - cyl.alpha_ex * m_out)]  # Eq 4.20, each flow its alpha

    def chambers(p_A, p_B, x, v):
        V_A = cyl.V_0A + cyl.A_pA * (h + x)
        V_B = cyl.V_0B + cyl.A_pB * (h - x)
        out = []
        for ch, p, V, dV in (("A", p_A, V_A, cyl.A_pA * v), ("B", p_B, V_B, -cyl.A_pB * v)):
            m_in, m_out = valve.chamber_flows(ch, u, p, p_supply)
            out.append(R * T_0 / V * (cyl.alpha_in * m_in - cyl.alpha_ex * m_out) - cyl.alpha * p * dV / V)  # Eq 4.4
        return out

    def fixed(t, y):
        return chambers(y[0], y[1], x_fixed, 0.0)

    def free(t, y):
        p_A, p_B, x, v = y
        dp = chambers(p_A, p_B, x, v)
        acc = (cyl.piston_force(p_A, p_B) - cyl.friction(v) + cyl.stop_force(x, v)) / cyl.mass  # Eq 4.2
        return dp + [v, acc]

    def parked(side):
        def f(t, y):
            dp = chambers(y[0], y[1], side * h, 0.0)
            return dp + [0.0, 0.0]
        return f

    return {"vessel": vessel, "cylinder_fixed": fixed, "cylinder_free": free}[conf], parked


def simulate(proto, rate_hz: float = 1000.0, control_hz: float = 100.0, flow: str = "extended",
             stop: str = "hard", p_supply: float = P_SUPPLY, valve=None, cylinder=None) -> dict:
    """Noise-free signals of one protocol (``kneeid.protocols.Protocol``) at ``rate_hz``:
    {"t", "u", "p_supply", and p_vessel or p_A, p_B (and x or F)}."""
    from kneeid.protocols import command

    valve = valve or Valve(flow)
    cyl = cylinder or Cylinder(stop)
    n = int(round(proto.duration * rate_hz))
    t = np.arange(n) / rate_hz
    t_hold = np.arange(int(np.ceil(proto.duration * control_hz))) / control_hz
    u_hold = np.clip(command(proto.signal, t_hold), 0.0, 10.0)
    conf = proto.configuration
    p0, p1, x0 = proto.initial
    y = {"vessel": [p0], "cylinder_fixed": [p0, p1]}.get(conf, [p0, p1, x0, 0.0])
    y = np.asarray(y, float)
    h = 0.5 * cyl.L
    parked_at = 0  # +1 / -1: resting on the stop at +-L/2 (hard stops)
    ys = np.zeros((n, len(y)))
    k_sample = 0
    for k, u in enumerate(u_hold):
        ta = t_hold[k]
        tb = t_hold[k + 1] if k + 1 < len(t_hold) else proto.duration
        f, parked = _rhs(conf, valve, cyl, float(u), p_supply, proto.channel, 4.0e-4, x0)
        sel = np.flatnonzero((t >= ta - 1e-12) & (t < tb - 1e-12))
        while ta < tb - 1e-12:
            if conf == "cylinder_free" and cyl.stop == "hard" and parked_at:
                # Resting on a stop: stays while the net force presses it there.
                fp = cyl.piston_force(y[0], y[1])
                if parked_at * fp > 0 or abs(fp) <= 0.0:
                    rhs = parked(parked_at)

                    def leave(t_, y_, s=parked_at):
                        return s * cyl.piston_force(y_[0], y_[1])
                    leave.terminal, leave.direction = True, -1
                    sol = solve_ivp(rhs, (ta, tb), y, method="LSODA", rtol=1e-7, atol=_ATOL[conf],
                                    dense_output=True, events=leave)
                else:
                    parked_at = 0
                    continue
            else:
                events = None
                if conf == "cylinder_free" and cyl.stop == "hard":
                    def hit_hi(t_, y_):
                        return y_[2] - h
                    def hit_lo(t_, y_):
                        return y_[2] + h
                    hit_hi.terminal = hit_lo.terminal = True
                    hit_hi.direction, hit_lo.direction = 1, -1
                    events = [hit_hi, hit_lo]
                sol = solve_ivp(f, (ta, tb), y, method="LSODA", rtol=1e-7, atol=_ATOL[conf],
                                dense_output=True, events=events)
            if not sol.success:
                raise RuntimeError(f"independent rig: the solve of {proto.test_id} failed at t = {ta:.3f} s: "
                                   f"{sol.message}")
            t_end = sol.t[-1]
            inside = sel[(t[sel] >= ta - 1e-12) & (t[sel] <= t_end + 1e-12)]
            inside = inside[inside >= k_sample]
            if len(inside):
                ys[inside] = sol.sol(t[inside]).T
                k_sample = inside[-1] + 1
            y = sol.y[:, -1].copy()
            ta = t_end
            if sol.status == 1:  # an event ended the piece
                if parked_at:  # leaving the stop
                    parked_at = 0
                else:
                    parked_at = 1 if y[2] > 0 else -1
                    y[2], y[3] = parked_at * h, 0.0
    out = {"t": t, "u": u_hold[np.clip(np.searchsorted(t_hold, t, side="right") - 1, 0, len(u_hold) - 1)],
           "p_supply": np.full(n, p_supply)}
    if conf == "vessel":
        out["p_vessel"] = ys[:, 0]
    else:
        out["p_A"], out["p_B"] = ys[:, 0], ys[:, 1]
        if conf == "cylinder_fixed":
            out["F"] = cyl.piston_force(ys[:, 0], ys[:, 1])
        else:
            out["x"] = ys[:, 2]
    return out


_ATOL = {"vessel": [0.5], "cylinder_fixed": [0.5, 0.5], "cylinder_free": [0.5, 0.5, 1e-9, 1e-7]}


def noise_std(signal: str) -> float:
    return NOISE["x" if signal == "x" else "F" if signal == "F" else "pressure"]


def record(path: Path, protos, seed: int, rate_hz: float = 1000.0, flow: str = "extended",
           stop: str = "hard", log=print) -> Path:
    """Record ``protos`` with noise and write the HDF5 file (atomically; never over an
    existing file)."""
    import h5py

    path = Path(path)
    if path.exists():
        raise FileExistsError(f"{path} exists; not overwritten")
    rng = np.random.default_rng(seed)
    offsets = {k: rng.uniform(-1.0, 1.0) for k in ("p_supply",) + SIGNALS}
    valve, cyl = Valve(flow), Cylinder(stop)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    settings = {"seed": seed, "capture_rate_hz": rate_hz, "control_rate_hz": 100.0, "flow": flow, "Cd": CD,
                "stop": stop, "noise_std": NOISE, "offset_half_range": OFFSET, "supply_Pa": P_SUPPLY,
                "solver": "scipy solve_ivp LSODA rtol 1e-7 per hold period"}
    with h5py.File(tmp, "w") as f:
        f.attrs["format"] = "kneeid-recording"
        f.attrs["format_version"] = 1
        f.attrs["rig"] = "independent rig (experiments/independent_rig.py): SU knee simulator A/P circuit"
        f.attrs["provenance"] = ("synthetic: experiments/independent_rig.py, NumPy/SciPy, written apart from "
                                 "kneeid from thesis chapter 4, clean (no hidden effect); settings "
                                 + json.dumps(settings, sort_keys=True))
        f.attrs["created"] = datetime.datetime.now(datetime.timezone.utc).isoformat()
        g = f.create_group("tests")
        for i, p in enumerate(protos):
            t0 = time.time()
            sim = simulate(p, rate_hz, flow=flow, stop=stop, valve=valve, cylinder=cyl)
            tg = g.create_group(p.test_id)
            tg.attrs["kind"] = p.kind
            tg.attrs["configuration"] = p.configuration
            tg.attrs["channel"] = p.channel
            tg.attrs["signal"] = json.dumps(p.signal)
            tg.attrs["sample_rate_hz"] = float(rate_hz)
            tg.attrs["control_rate_hz"] = 100.0
            tg.attrs["cycles"] = int(p.cycles)
            tg.attrs["averaged"] = False
            if p.configuration == "vessel":
                tg.attrs["vessel_volume_m3"] = 4.0e-4
            units = {"t": "s", "u": "V", "x": "m", "F": "N"}
            for name, y in sim.items():
                if name not in ("t", "u"):
                    kind = "x" if name == "x" else "F" if name == "F" else "pressure"
                    y = y + OFFSET[kind] * offsets[name] + NOISE[kind] * rng.standard_normal(len(y))
                ds = tg.create_dataset(name, data=np.asarray(y, float))
                ds.attrs["units"] = units.get(name, "Pa")
            log(f"  recorded {p.test_id} ({i + 1}/{len(protos)}, {time.time() - t0:.1f} s)")
    os.replace(tmp, path)
    return path


def ratios(rec_path: Path, log=print) -> dict:
    """Nominal fit (as ``kneeid diagnose``) and the MAE ratios to the rig's noise floor."""
    from kneeid.diagnose import nominal_fit, simulate_whole
    from kneeid.fit import metrics
    from kneeid.recording import read_recording

    rec = read_recording(rec_path)
    nf = nominal_fit(rec, log=log)
    m = metrics(rec, simulate_whole(nf.circuit, rec, list(rec.tests), log))
    out = {"orifice_model": nf.orifice_model, "signals": {}}
    for sig in SIGNALS:
        floor = np.sqrt(2.0 / np.pi) * noise_std(sig)
        held = [m[t][sig]["mae"] / floor for t in nf.held if sig in m[t]]
        fitted = [m[t][sig]["mae"] / floor for t in nf.train if sig in m[t]]
        row = {"fitted_mean": float(np.mean(fitted)) if fitted else None,
               "fitted_max": float(np.max(fitted)) if fitted else None,
               "fitted_worst_test": [t for t in nf.train if sig in m[t]][int(np.argmax(fitted))] if fitted else None}
        if held:
            row.update(held_mean=float(np.mean(held)), held_max=float(np.max(held)),
                       held_worst_test=[t for t in nf.held if sig in m[t]][int(np.argmax(held))])
        out["signals"][sig] = row
    out["per_test"] = {t: {s: v["mae"] for s, v in m[t].items()} for t in m}
    return out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default="out/independent_rig")
    ap.add_argument("--seed", type=int, default=953, help="the rig's noise seed (no scenario's)")
    ap.add_argument("--rate", type=float, default=1000.0, help="capture rate, Hz")
    ap.add_argument("--flow", choices=sorted(TABLES), default="extended")
    ap.add_argument("--stop", choices=("hard", "spring"), default="hard")
    ap.add_argument("--only-record", action="store_true")
    a = ap.parse_args()

    import jax

    jax.config.update("jax_enable_x64", True)
    from kneeid.batch import use_cpu_cores
    from kneeid.protocols import diagnosis_protocols

    use_cpu_cores()
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    key = f"{a.flow}_{a.stop}_{a.rate:g}Hz_{a.seed}"
    rec_path = out / f"{key}.h5"
    if not rec_path.exists():
        t0 = time.time()
        record(rec_path, diagnosis_protocols(), a.seed, a.rate, a.flow, a.stop)
        print(f"recorded {rec_path} in {time.time() - t0:.0f} s", flush=True)
    if a.only_record:
        return 0
    path = out / "independent_rig.json"
    rows = json.loads(path.read_text()) if path.exists() else {}
    if key not in rows:
        t0 = time.time()
        r = ratios(rec_path, log=lambda s: print(f"[{key}] {s}", flush=True))
        rows[key] = {"flow": a.flow, "stop": a.stop, "rate_hz": a.rate, "seed": a.seed, "ratio": r,
                     "seconds": time.time() - t0}
        tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp")
        tmp.write_text(json.dumps(rows, indent=1))
        tmp.replace(path)
    row = rows[key]
    print(f"{key}: chose {row['ratio']['orifice_model']}; " + ", ".join(
        f"{s} held {v.get('held_mean', float('nan')):.2f} (max {v.get('held_max', float('nan')):.2f} "
        f"{v.get('held_worst_test')}), fitted {v['fitted_mean']:.2f} (max {v['fitted_max']:.2f} {v['fitted_worst_test']})"
        for s, v in row["ratio"]["signals"].items() if v["fitted_mean"] is not None)
        + f" ({row['seconds']:.0f} s)", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
