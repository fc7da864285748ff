"""A virtual rig: synthetic recordings of the A/P circuit, optionally with hidden physics.

No real recordings ship with the thesis, so kneeid generates its own. The rig is the thesis
model (sections 4.2-4.6, parameters of appendix I) plus

* a supply line that sags under the valve's flow and ripples slowly (appendix E): a 10 l
  supply node fed from a 7 bar regulator through a restriction; the recorded ``p_supply`` is
  that node's pressure (the model is driven by it, as the thesis's Simulink model was);
* an acquisition chain: capture at 1 kHz, command held at 100 Hz, 16-bit converters over
  +-10 V, sensor noise and offsets (SDET pressure transducers 1 bar/V gauge, LVDT 10 mm/V,
  load cell 500 N/V);
* any combination of **hidden effects** from the diagnosis vocabulary, each with a
  documented truth model and a physically sensible default magnitude (:data:`EFFECTS`).

The truth models are written here, in the rig, and deliberately differ from the simpler
candidate models a diagnosis fits (e.g. a three-element Maxwell-slip friction for
pre-sliding, a second-order velocity lag for frictional lag, an energy equation with wall heat
exchange for heat transfer, a lumped tube with its own volume and restriction). Everything is
seeded and deterministic.
"""

import dataclasses
import json

import diffrax
import jax
import jax.numpy as jnp
import numpy as np

from .circuit import Circuit, thesis_circuit
from .cylinder import chamber_pressure_rate
from .friction import _soft_saturate, _smoothstep
from .gas import C_P, C_V, P_ATM, R_AIR, T_REF
from .protocols import Protocol, command
from .recording import Recording, Test
from .signals import decimate

#: Hidden effects: truth model and default parameters (SI).
EFFECTS = {
    "frictional_lag": {
        "doc": "Stribeck velocity-weakening term driven by the velocity through a critically damped "
               "second-order lag of time constant tau (s): friction memory in gross sliding.",
        "defaults": {"tau_s": 0.03},
    },
    "presliding": {
        "doc": "Coulomb part replaced by three Maxwell-slip elements (stiffness k_i N/m, saturating at "
               "w_i * F_cf): elastic pre-sliding displacement and hysteresis at reversal and rest.",
        "defaults": {"k_N_m": [4e5, 1.5e5, 5e4], "w": [0.4, 0.35, 0.25]},
    },
    "pressure_dependent_friction": {
        "doc": "F_sf and F_cf scaled by (1 + kappa * (p_mean_gauge / 5 bar)^0.8), p_mean the mean chamber "
               "gauge pressure: seal contact force grows with pressure.",
        "defaults": {"kappa": 0.35},
    },
    "position_dependent_friction": {
        "doc": "F_sf and F_cf scaled by (1 + bump * exp(-((x - x_b)/w_b)^2) + slope * x / (L/2)).",
        "defaults": {"bump": 0.35, "x_b_m": 0.03, "w_b_m": 0.02, "slope": 0.1},
    },
    "valve_spool_dynamics": {
        "doc": "Spool position follows the command through a second-order lag (natural frequency f_n Hz, "
               "damping zeta); the tables are read at the spool's command-equivalent position.",
        "defaults": {"f_n_hz": 18.0, "zeta": 0.8},
    },
    "valve_null_offset": {
        "doc": "The valve's tables are shifted by offset_V: the closed position is not at the nominal command.",
        "defaults": {"offset_V": 0.08},
    },
    "valve_leakage": {
        "doc": "Laminar leakage across the spool lands, at every command: G (kg/(s Pa)) times the "
               "pressure difference, supply -> chamber and chamber -> exhaust, on both channels.",
        "defaults": {"G_kg_s_Pa": 1.2e-11},
    },
    "piston_leakage": {
        "doc": "Laminar leakage past the piston seal between the chambers, G_AB (p_A - p_B), and past the "
               "rod seal, G_rod (p_B - P_a).",
        "defaults": {"G_AB_kg_s_Pa": 1.5e-11, "G_rod_kg_s_Pa": 0.3e-11},
    },
    "tube_dynamics": {
        "doc": "A tube of length L and inner diameter D between each valve port and its load, lumped as a "
               "volume at the valve port and a laminar-turbulent restriction to the load.",
        "defaults": {"length_m": 2.5, "inner_diameter_m": 0.006},
    },
    "supply_pressure_droop": {
        "doc": "A restriction (area A_s m^2) and a small volume V_s (m^3) between the supply sensor and the "
               "valve inlet: the valve sees a pressure that sags below the measured supply under flow.",
        "defaults": {"A_s_m2": 1.6e-5, "V_s_m3": 5e-5},
    },
    "heat_transfer": {
        "doc": "Chamber gas temperature from the energy equation (adiabatic inflow at T_0, wall heat "
               "exchange hA (T_w - T), hA = m c_v / tau_th) instead of the polytropic alphas of Eq 4.4.",
        "defaults": {"tau_th_s": 0.6},
    },
    "sensor_delay": {
        "doc": "One sensor channel (``signal``) lags the others by delay_s.",
        "defaults": {"signal": "p_A", "delay_s": 0.006},
    },
}

#: Sensor chain: (full scale per volt in SI, noise std, offset half-range), 16 bit over +-10 V.
SENSORS = {
    "pressure": {"per_volt": 1e5, "noise": 300.0, "offset": 300.0},
    "x": {"per_volt": 0.01, "noise": 1e-5, "offset": 2e-5},
    "F": {"per_volt": 500.0, "noise": 1.0, "offset": 1.0},
}
ADC_BITS = 16
_SOLVERS: dict = {}


def _quantise(value_volts):
    lsb = 20.0 / 2**ADC_BITS
    return np.clip(np.round(value_volts / lsb) * lsb, -10.0, 10.0 - lsb)


@dataclasses.dataclass
class VirtualRig:
    """Settings of the virtual rig. ``effects`` maps effect names to parameter overrides
    (empty dict for the defaults). ``noise_scale`` scales every sensor's noise and offset."""

    effects: dict = dataclasses.field(default_factory=dict)
    seed: int = 0
    sample_rate_hz: float = 1000.0
    control_rate_hz: float = 100.0
    supply_setpoint_Pa: float = 7.0e5
    supply_feed_area_m2: float = 1.2e-4
    supply_volume_m3: float = 1.0e-2
    supply_ripple_Pa: float = 1.5e3
    noise_scale: float = 1.0
    circuit: Circuit | None = None
    #: What ``circuit`` is, for the recording's provenance.
    circuit_label: str = "thesis model (appendix I parameters)"

    def __post_init__(self):
        unknown = set(self.effects) - set(EFFECTS)
        if unknown:
            raise ValueError(f"unknown effects {sorted(unknown)}; known: {sorted(EFFECTS)}")
        self.params = {k: {**EFFECTS[k]["defaults"], **(v or {})} for k, v in self.effects.items()}
        if self.circuit is None:
            self.circuit = thesis_circuit()

    def settings(self) -> dict:
        return {"effects": self.params, "seed": self.seed, "sample_rate_hz": self.sample_rate_hz,
                "control_rate_hz": self.control_rate_hz, "supply_setpoint_Pa": self.supply_setpoint_Pa,
                "supply_feed_area_m2": self.supply_feed_area_m2, "supply_volume_m3": self.supply_volume_m3,
                "supply_ripple_Pa": self.supply_ripple_Pa, "noise_scale": self.noise_scale,
                "sensors": SENSORS, "adc_bits": ADC_BITS}

    def noise_std(self, signal: str, output_rate_hz: float | None = None) -> float:
        """Standard deviation of the white measurement noise on ``signal`` as recorded at
        ``output_rate_hz`` [SI]: the sensor's noise and the ADC's quantisation (LSB^2 / 12,
        16 bit over +-10 V) at the capture rate, divided by sqrt(factor) by the block average
        of :meth:`record`. The floor a perfect model's residual reaches (its MAE is
        sqrt(2 / pi) times this); the sensor's offset (one per recording) is not in it."""
        if signal not in ("p_supply", "p_vessel", "p_A", "p_B", "x", "F"):
            raise ValueError(f"virtual rig: no sensor records {signal!r}")
        sp = SENSORS["x" if signal == "x" else "F" if signal == "F" else "pressure"]
        lsb = 20.0 / 2**ADC_BITS * sp["per_volt"]
        var = (self.noise_scale * sp["noise"]) ** 2 + lsb**2 / 12.0
        factor = round(self.sample_rate_hz / (output_rate_hz or self.sample_rate_hz))
        return float(np.sqrt(var / factor))

    # ------------------------------------------------------------------ true physics
    def _true_run(self, proto: Protocol, t: np.ndarray, t_hold: np.ndarray, u_hold: np.ndarray,
                  ripple_phase: float) -> dict:
        c = self.circuit
        P = self.params
        conf = proto.configuration
        vessel = conf == "vessel"
        fixed = conf == "cylinder_fixed"
        channel = 0 if proto.channel == "A" else 1
        has = lambda k: k in P
        s = self

        def cmd(tt, args):
            t_hold_j, u_hold_j, _ = args
            k = jnp.clip(jnp.searchsorted(t_hold_j, tt, side="right") - 1, 0, u_hold_j.shape[0] - 1)
            return u_hold_j[k]

        def regulator(tt, args):
            return s.supply_setpoint_Pa + s.supply_ripple_Pa * jnp.sin(2 * jnp.pi * 0.13 * tt + args[2])

        # State (dict, scaled units: pressures in bar, x in cm, v in dm/s, T in 100 K).
        y0 = {"p_sup": jnp.asarray(self.supply_setpoint_Pa / 1e5)}
        loads = ["v"] if vessel else ["A", "B"]
        init_p = {"v": proto.initial[0], "A": proto.initial[0], "B": proto.initial[1]}
        for ld in loads:
            y0[f"p_{ld}"] = jnp.asarray(init_p[ld] / 1e5)
            if has("tube_dynamics"):
                y0[f"pt_{ld}"] = jnp.asarray(init_p[ld] / 1e5)
            if has("heat_transfer"):
                y0[f"T_{ld}"] = jnp.asarray(T_REF / 100.0)
        if not (vessel or fixed):
            y0["x"] = jnp.asarray(proto.initial[2] / 1e-2)
            y0["v"] = jnp.asarray(0.0)
            if has("frictional_lag"):
                y0["vl"] = jnp.asarray(0.0)
                y0["dvl"] = jnp.asarray(0.0)
            if has("presliding"):
                y0["z"] = jnp.zeros(3)
        if has("valve_spool_dynamics"):
            y0["us"] = jnp.asarray(float(u_hold[0]))
            y0["dus"] = jnp.asarray(0.0)
        if has("supply_pressure_droop"):
            y0["p_vin"] = jnp.asarray(self.supply_setpoint_Pa / 1e5)

        geo = c.cylinder
        fr = c.friction
        heat = c.heat
        vol_vessel = 4.0e-4

        def restriction(p1, p2, area):
            """Rig-only laminar/turbulent restriction: m = area * sqrt(2 rho) * dp / (|dp| + dp0)^0.5."""
            dp = p1 - p2
            rho = jnp.maximum(p1, p2) / (R_AIR * T_REF)
            return area * jnp.sqrt(2 * rho) * dp / jnp.sqrt(jnp.abs(dp) + 2e3)

        def field(tt, y, args):
            d = {}
            u = cmd(tt, args)
            if has("valve_spool_dynamics"):
                wn = 2 * jnp.pi * P["valve_spool_dynamics"]["f_n_hz"]
                z = P["valve_spool_dynamics"]["zeta"]
                d["us"] = y["dus"]
                d["dus"] = wn**2 * (u - y["us"]) - 2 * z * wn * y["dus"]
                u_valve = y["us"]
            else:
                u_valve = u
            if has("valve_null_offset"):
                u_valve = u_valve - P["valve_null_offset"]["offset_V"]
            p_sup = y["p_sup"] * 1e5
            p_in = y["p_vin"] * 1e5 if has("supply_pressure_droop") else p_sup

            if vessel or fixed:
                xpos, vel = 0.0, 0.0
            else:
                xpos, vel = y["x"] * 1e-2, y["v"] * 1e-1
            total_valve_inflow = 0.0
            port_flows = {}
            for ld in loads:
                ch = channel if vessel else (0 if ld == "A" else 1)
                p_port = y[f"pt_{ld}"] * 1e5 if has("tube_dynamics") else y[f"p_{ld}"] * 1e5
                m_in, m_ex = c.valve.channel_flows(ch, u_valve, p_in, p_port)
                if has("valve_leakage"):
                    g = P["valve_leakage"]["G_kg_s_Pa"]
                    m_in = m_in + g * (p_in - p_port)
                    m_ex = m_ex + g * (p_port - P_ATM)
                total_valve_inflow = total_valve_inflow + m_in
                port_flows[ld] = (m_in, m_ex, p_port)

            if has("supply_pressure_droop"):
                ps = P["supply_pressure_droop"]
                m_s = restriction(p_sup, p_in, ps["A_s_m2"])
                d["p_vin"] = R_AIR * T_REF / ps["V_s_m3"] * (m_s - total_valve_inflow) / 1e5
                supply_draw = m_s
            else:
                supply_draw = total_valve_inflow
            m_feed = restriction(regulator(tt, args), p_sup, s.supply_feed_area_m2)
            d["p_sup"] = R_AIR * T_REF / s.supply_volume_m3 * (m_feed - supply_draw) / 1e5

            if vessel:
                volumes = {"v": (vol_vessel, 0.0)}
            else:
                v_a, v_b, dv_a, dv_b = geo.volumes(xpos, vel)
                volumes = {"A": (v_a, dv_a), "B": (v_b, dv_b)}
            # Flows into each load besides the valve's, each path apart (Eq 4.4's exponent, or
            # the enthalpy it carries, by its own direction).
            extra_in = {ld: [] for ld in loads}
            if has("piston_leakage") and not vessel:
                pl = P["piston_leakage"]
                m_ab = pl["G_AB_kg_s_Pa"] * (y["p_A"] - y["p_B"]) * 1e5
                extra_in["A"].append(-m_ab)
                extra_in["B"] += [m_ab, -pl["G_rod_kg_s_Pa"] * (y["p_B"] * 1e5 - P_ATM)]
            for ld in loads:
                m_in, m_ex, p_port = port_flows[ld]
                p = y[f"p_{ld}"] * 1e5
                vol, dvol = volumes[ld]
                if has("tube_dynamics"):
                    tb = P["tube_dynamics"]
                    v_t = jnp.pi * tb["inner_diameter_m"] ** 2 / 4 * tb["length_m"]
                    a_t = jnp.pi * tb["inner_diameter_m"] ** 2 / 4 * 0.35
                    m_t = restriction(p_port, p, a_t)
                    d[f"pt_{ld}"] = chamber_pressure_rate(heat, p_port, v_t, 0.0, jnp.stack([m_in, -m_ex, -m_t])) / 1e5
                    flows = jnp.stack([m_t] + [jnp.asarray(m, dtype=float) for m in extra_in[ld]])
                else:
                    flows = jnp.stack([m_in, -m_ex] + [jnp.asarray(m, dtype=float) for m in extra_in[ld]])
                if has("heat_transfer"):
                    temp = y[f"T_{ld}"] * 100.0
                    mass = p * vol / (R_AIR * temp)
                    m_pos = jnp.sum(jnp.maximum(flows, 0.0))
                    m_neg = jnp.sum(jnp.minimum(flows, 0.0))
                    h_a = mass * C_V / P["heat_transfer"]["tau_th_s"]
                    q = h_a * (T_REF - temp)
                    dT = (m_pos * C_P * T_REF + m_neg * C_P * temp - p * dvol + q - C_V * temp * (m_pos + m_neg)) / (mass * C_V)
                    d[f"T_{ld}"] = dT / 100.0
                    d[f"p_{ld}"] = (R_AIR / vol * (temp * (m_pos + m_neg) + mass * dT) - p * dvol / vol) / 1e5
                else:
                    d[f"p_{ld}"] = chamber_pressure_rate(heat, p, vol, dvol, flows) / 1e5

            if not (vessel or fixed):
                p_a, p_b = y["p_A"] * 1e5, y["p_B"] * 1e5
                f_f = friction_force(vel, xpos, p_a, p_b, y, d)
                acc = (geo.piston_force(p_a, p_b) - f_f + geo.stop_force(xpos, vel)) / geo.mass
                d["x"] = vel / 1e-2
                d["v"] = acc / 1e-1
            return d

        def friction_force(vel, xpos, p_a, p_b, y, d):
            scale = 1.0
            if has("pressure_dependent_friction"):
                pg = jnp.maximum(0.5 * (p_a + p_b) - P_ATM, 0.0)
                scale = scale * (1.0 + P["pressure_dependent_friction"]["kappa"] * (pg / 5e5 + 1e-12) ** 0.8)
            if has("position_dependent_friction"):
                pp = P["position_dependent_friction"]
                scale = scale * (1.0 + pp["bump"] * jnp.exp(-((xpos - pp["x_b_m"]) / pp["w_b_m"]) ** 2)
                                 + pp["slope"] * xpos / (0.5 * geo.stroke))
            lam = _smoothstep(0.5 + vel / (2 * 0.1 * 0.01))
            br = lambda name: lam * getattr(fr.positive, name) + (1 - lam) * getattr(fr.negative, name)
            f_sf, f_cf, c_vf, xs, dl, eps = (br(n) for n in ("F_sf", "F_cf", "C_vf", "xdot_s", "delta", "epsilon"))
            f_sf, f_cf = f_sf * scale, f_cf * scale
            speed = jnp.sqrt(vel**2 + 1e-24)
            sat = _soft_saturate(vel / eps, 0.1)
            if has("frictional_lag"):
                tau = P["frictional_lag"]["tau_s"]
                d["vl"] = y["dvl"]
                d["dvl"] = (vel / 1e-1 - y["vl"]) / tau**2 - 2.0 * y["dvl"] / tau
                s_speed = jnp.sqrt((y["vl"] * 1e-1) ** 2 + 1e-24)
            else:
                s_speed = speed
            stribeck = (f_sf - f_cf) * jnp.exp(-((s_speed / xs) ** dl))
            if has("presliding"):
                ps = P["presliding"]
                k = jnp.asarray(ps["k_N_m"])
                w = jnp.asarray(ps["w"]) * f_cf
                z = y["z"] * 1e-3
                d["z"] = (vel - speed * k * z / w) / 1e-3
                return jnp.sum(k * z) + c_vf * vel + sat * stribeck
            return sat * (f_cf + c_vf * speed + stribeck)

        key = (conf, channel, json.dumps(P, sort_keys=True), id(c), len(t), len(t_hold),
               self.supply_setpoint_Pa, self.supply_feed_area_m2, self.supply_volume_m3, self.supply_ripple_Pa)
        if key not in _SOLVERS:
            def solve(ts, th, uh, y_init, phase):
                ctrl = diffrax.PIDController(rtol=1e-7, atol=1e-7, jump_ts=th[1:])
                return diffrax.diffeqsolve(diffrax.ODETerm(field), diffrax.Tsit5(), t0=ts[0], t1=ts[-1], dt0=1e-5,
                                           y0=y_init, args=(th, uh, phase), saveat=diffrax.SaveAt(ts=ts),
                                           stepsize_controller=ctrl, max_steps=2_000_000, throw=False)
            _SOLVERS[key] = jax.jit(solve)
        sol = _SOLVERS[key](jnp.asarray(t), jnp.asarray(t_hold), jnp.asarray(u_hold), y0, jnp.asarray(ripple_phase))
        if not bool(diffrax.is_successful(sol.result)):
            raise RuntimeError(f"virtual rig: the solve of test {proto.test_id} failed: {sol.result}")
        ys = {k: np.asarray(v) for k, v in sol.ys.items()}
        out = {"p_supply": ys["p_sup"] * 1e5}
        if vessel:
            out["p_vessel"] = ys["p_v"] * 1e5
        else:
            out["p_A"], out["p_B"] = ys["p_A"] * 1e5, ys["p_B"] * 1e5
            if fixed:
                out["F"] = np.asarray(geo.piston_force(out["p_A"], out["p_B"]))
            else:
                out["x"] = ys["x"] * 1e-2
        return out

    # ------------------------------------------------------------------ acquisition
    def record(self, protos: list[Protocol], output_rate_hz: float | None = None, progress=None) -> Recording:
        """Run the protocols and return a :class:`Recording` (synthetic, seeded).
        ``output_rate_hz`` decimates the 1 kHz capture by block averaging."""
        rng = np.random.default_rng(self.seed)
        tests = {}
        out_rate = output_rate_hz or self.sample_rate_hz
        factor = int(round(self.sample_rate_hz / out_rate))
        if abs(factor * out_rate - self.sample_rate_hz) > 1e-9 or factor < 1:
            raise ValueError("output rate must divide the capture rate")
        offsets = {name: rng.uniform(-1, 1) for name in ("p_supply", "p_vessel", "p_A", "p_B", "x", "F")}
        for i, proto in enumerate(protos):
            fs, fc = self.sample_rate_hz, self.control_rate_hz
            n = int(round(proto.duration * fs))
            t = np.arange(n) / fs
            t_hold = np.arange(int(np.ceil(proto.duration * fc))) / fc
            u_hold = np.clip(_quantise(command(proto.signal, t_hold) - 0.0), 0.0, 10.0)
            true = self._true_run(proto, t, t_hold, u_hold, ripple_phase=float(rng.uniform(0, 2 * np.pi)))
            k = np.clip(np.searchsorted(t_hold, t, side="right") - 1, 0, len(u_hold) - 1)
            data = {"t": t, "u": u_hold[k]}
            for name, y in true.items():
                y = np.asarray(y, dtype=float)
                if "sensor_delay" in self.params and self.params["sensor_delay"]["signal"] == name:
                    y = np.interp(t - self.params["sensor_delay"]["delay_s"], t, y)
                kind = "x" if name == "x" else "F" if name == "F" else "pressure"
                sp = SENSORS[kind]
                meas = y + self.noise_scale * (sp["offset"] * offsets[name] + sp["noise"] * rng.standard_normal(n))
                ref = P_ATM if kind == "pressure" else 0.0  # gauge pressure transducers
                volts = _quantise((meas - ref) / sp["per_volt"])
                data[name] = volts * sp["per_volt"] + ref
            if factor > 1:
                tt, rest = decimate(t, {k2: v for k2, v in data.items() if k2 != "t"}, factor)
                data = {"t": tt, **rest}  # block-centre times: no time shift
            attrs = {"kind": proto.kind, "configuration": proto.configuration, "channel": proto.channel,
                     "signal": proto.signal, "sample_rate_hz": float(out_rate), "control_rate_hz": float(fc),
                     "cycles": int(proto.cycles), "averaged": False}
            if proto.configuration == "vessel":
                attrs["vessel_volume_m3"] = 4.0e-4
            tests[proto.test_id] = Test(proto.test_id, attrs, data)
            if progress is not None:
                progress(i + 1, len(protos), proto.test_id)
        prov = (f"synthetic: kneeid.rig.VirtualRig, {self.circuit_label} with hidden effects "
                f"{sorted(self.params) or 'none'}; settings " + json.dumps(self.settings(), sort_keys=True)
                + (f"; decimated from {self.sample_rate_hz:g} Hz to {out_rate:g} Hz by block averaging" if factor > 1 else ""))
        return Recording(tests=tests, rig="virtual rig: SU knee simulator A/P circuit (kneeid)", provenance=prov,
                         attrs={"synthetic": True, "hidden_effects": json.dumps(self.params, sort_keys=True),
                                "seed": self.seed})
