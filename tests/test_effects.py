"""Candidate physics (kneeid.effects): null = nominal, probe changes the signals, gradients."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from kneeid import make_inputs
from kneeid.effects import LIBRARY, SensorOffsets, make_effect
from kneeid.fit import Parametrisation
from kneeid.gas import P_ATM

FS, CONTROL = 200.0, 100.0


def _inputs(conf):
    t = np.arange(0.0, 1.0, 1.0 / FS)
    th = np.arange(0.0, 1.0, 1.0 / CONTROL)
    if conf == "vessel":
        return make_inputs(t, np.where(th < 0.5, 7.0, 3.0), th, np.full(t.shape, 7e5), channel=0, volume=4e-4,
                           initial=[P_ATM, P_ATM, 0.0])
    if conf == "cylinder_driven":
        return make_inputs(t, [5.0], [0.0], x_drive=0.02 * np.sin(2 * np.pi * 0.5 * t),
                           p_A_drive=np.full(t.shape, 4e5), piston_area=4.9e-4)
    return make_inputs(t, 5.1 + 0.8 * np.sin(2 * np.pi * 2.0 * th), th, np.full(t.shape, 7e5),
                       initial=[4e5, 4.6e5, 0.0])


def _with(circuit, *effects):
    return eqx.tree_at(lambda c: c.effects, circuit, tuple(effects))


#: Largest deviation at the null allowed per effect (SI of the signal): exact for every
#: candidate but the two whose lag needs a state (0.2 ms floor) and the heat-transfer and
#: tube and supply-droop states (which only change the solver's step sequence: measured 3.0 Pa
#: on the vessel's charge for the tube, whose own solution is within 3.0 Pa of one at 1e-10).
_NULL_TOL = {"frictional_lag": 200.0, "heat_transfer": 5.0, "presliding": 1.0, "tube_dynamics": 5.0,
             "supply_pressure_droop": 5.0}


@pytest.mark.parametrize("conf", ["vessel", "cylinder_fixed", "cylinder_free", "cylinder_driven"])
def test_all_candidates_together_reduce_to_the_nominal_model_at_their_null(circuit, conf):
    """One circuit carrying the whole library at its null (as the diagnosis's ranking does)."""
    inp = _inputs(conf)
    ref = circuit.simulate(conf, inp).signals
    sim = _with(circuit, *(make_effect(n) for n in LIBRARY)).simulate(conf, inp)
    assert int(sim.result) == 0
    for k in ref:
        tol = 250.0 if k.startswith("p") else 1e-5 if k == "x" else 0.05  # the 0.2 ms lag floors
        dev = float(np.max(np.abs(np.asarray(sim.signals[k]) - np.asarray(ref[k]))))
        assert dev <= tol, (k, dev)


@pytest.mark.slow
@pytest.mark.parametrize("conf", ["vessel", "cylinder_fixed", "cylinder_free", "cylinder_driven"])
def test_every_candidate_reduces_to_the_nominal_model_at_its_null(circuit, conf):
    inp = _inputs(conf)
    ref = circuit.simulate(conf, inp).signals
    for name in LIBRARY:
        sim = _with(circuit, make_effect(name)).simulate(conf, inp)
        assert int(sim.result) == 0
        for k in ref:
            tol = _NULL_TOL.get(name, 1e-6) * (1e-3 if k == "F" or k == "x" else 1.0)
            dev = float(np.max(np.abs(np.asarray(sim.signals[k]) - np.asarray(ref[k]))))
            # Floors: the round-off of another operation order in the rates (measured 1.02e-6 Pa
            # on a free rod's p_B, ~2e-12 relative).
            assert dev <= max(tol, 1e-3 if k.startswith("p") else 1e-6), (name, k, dev)


@pytest.mark.slow
@pytest.mark.parametrize("conf", ["vessel", "cylinder_free"])
def test_every_applicable_candidate_changes_the_signals_at_its_probe(circuit, conf):
    inp = _inputs(conf)
    ref = circuit.simulate(conf, inp).signals
    # At the probe magnitudes the deviation is above the sensor noise floor (0.3 kPa; 10 um).
    floor = {"p_vessel": 300.0, "p_A": 300.0, "p_B": 300.0, "x": 1e-5}
    for name, cls in LIBRARY.items():
        if conf not in cls.configurations or (conf == "vessel" and name == "valve_leakage"):
            continue
        sim = _with(circuit, make_effect(name, cls.probe)).simulate(conf, inp)
        dev = max(float(np.max(np.abs(np.asarray(sim.signals[k]) - np.asarray(ref[k])))) / floor[k] for k in floor if k in ref)
        assert dev > 1.0, (name, dev)


def test_valve_leakage_fills_a_closed_vessel():
    from kneeid import OrificeTable, thesis_circuit

    closed = OrificeTable.closed()
    c = eqx.tree_at(lambda c: (c.valve.A_inlet, c.valve.A_exhaust, c.valve.B_inlet, c.valve.B_exhaust),
                    thesis_circuit(), (closed,) * 4)
    t = np.arange(0.0, 2.0, 0.01)
    inp = make_inputs(t, [5.0, 5.0], [0.0, 1.0], np.full(t.shape, 7e5), channel=0, volume=4e-4, initial=[P_ATM, P_ATM, 0.0])
    g = 1e-11
    p = np.asarray(_with(c, make_effect("valve_leakage", {"G_kg_s_Pa": g})).simulate("vessel", inp).signals["p_vessel"])
    # Laminar leak in, G (p_s - p), and out, G (p - P_atm): from atmosphere only the first
    # flows, charging the vessel at alpha_in (Eq 4.4).
    assert p[-1] > P_ATM + 1e3 and p[-1] < 0.5 * (7e5 + P_ATM)
    rate0 = (p[1] - p[0]) / 0.01
    expect = 1.4 * 287.0 * 293.15 / 4e-4 * g * (7e5 - P_ATM)
    assert abs(rate0 / expect - 1) < 0.05
    # Each leak keeps the exponent of its own direction (alpha_in 1.4 in, alpha_ex 1.0 out), so
    # the vessel settles where alpha_in (p_s - p) = alpha_ex (p - P_atm), 4.51 bar, not at the
    # 4.01 bar mean a net flow with one exponent gives. G 1e-9: time constant ~2 s.
    t = np.arange(0.0, 15.0, 0.01)
    inp = make_inputs(t, [5.0, 5.0], [0.0, 1.0], np.full(t.shape, 7e5), channel=0, volume=4e-4, initial=[P_ATM, P_ATM, 0.0])
    p = np.asarray(_with(c, make_effect("valve_leakage", {"G_kg_s_Pa": 1e-9})).simulate("vessel", inp).signals["p_vessel"])
    balance = (1.4 * 7e5 + 1.0 * P_ATM) / 2.4
    assert abs(p[-1] / balance - 1) < 1e-3, (p[-1], balance)
    assert abs(p[-2] - p[-1]) < 1.0  # settled


def test_piston_leakage_flows_each_keep_the_exponent_of_their_direction(circuit):
    """Chamber B gains G_AB (p_A - p_B) from A (alpha_in) and loses G_rod (p_B - P_atm) to
    atmosphere (alpha_ex): Eq 4.4 per flow, on the rates of a rod held at mid-stroke with the
    valve closed (both leaks of the order of 1e-5 kg/s, far beyond the exponents' 1e-9 kg/s
    switch)."""
    from kneeid import OrificeTable

    closed = OrificeTable.closed()
    c = eqx.tree_at(lambda c: (c.valve.A_inlet, c.valve.A_exhaust, c.valve.B_inlet, c.valve.B_exhaust),
                    circuit, (closed,) * 4)
    g_ab, g_rod = 3e-11, 2e-11
    c = _with(c, make_effect("piston_leakage", {"G_AB_kg_s_Pa": g_ab, "G_rod_kg_s_Pa": g_rod}))
    t = np.arange(0.0, 0.1, 0.01)
    inp = make_inputs(t, [5.0], [0.0], np.full(t.shape, 7e5), x_fixed=0.0)
    p_a, p_b = 6e5, 4e5
    rates = np.asarray(c.rates("cylinder_fixed", 0.0, jnp.array([p_a, p_b]), inp))
    rt = 287.0 * 293.15
    v_a, v_b, _, _ = c.cylinder.volumes(0.0, 0.0)
    m_ab, m_rod = g_ab * (p_a - p_b), g_rod * (p_b - P_ATM)
    np.testing.assert_allclose(rates[0], rt / float(v_a) * (-1.0 * m_ab), rtol=1e-6)
    np.testing.assert_allclose(rates[1], rt / float(v_b) * (1.4 * m_ab - 1.0 * m_rod), rtol=1e-6)


def test_sensor_offsets_shift_the_reported_signals(circuit):
    inp = _inputs("cylinder_fixed")
    ref = circuit.simulate("cylinder_fixed", inp).signals
    off = SensorOffsets(o_p_A=250.0, o_p_B=-100.0, o_F=2.0)
    sim = _with(circuit, off).simulate("cylinder_fixed", inp).signals
    np.testing.assert_allclose(np.asarray(sim["p_A"]) - np.asarray(ref["p_A"]), 250.0, atol=1e-6)
    np.testing.assert_allclose(np.asarray(sim["p_B"]) - np.asarray(ref["p_B"]), -100.0, atol=1e-6)
    np.testing.assert_allclose(np.asarray(sim["F"]) - np.asarray(ref["F"]), 2.0, atol=1e-9)


def test_supply_offset_moves_a_charged_vessel_not_a_discharged_one(circuit):
    # The valve is fed from p_s,measured - o_p_supply: a vessel charged at 7 V settles at the
    # supply pressure the offset corrects; after the 3 V discharge it heads for atmosphere.
    inp = _inputs("vessel")
    ref = np.asarray(circuit.simulate("vessel", inp).signals["p_vessel"])
    sim = np.asarray(_with(circuit, SensorOffsets(o_p_supply=400.0)).simulate("vessel", inp).signals["p_vessel"])
    shift = sim - ref
    assert shift[99] == pytest.approx(-400.0, rel=0.02)        # t = 0.495 s: settled at supply
    assert abs(shift[-1]) < 0.3 * abs(shift[99])               # discharging towards P_ATM


def test_pressure_dependence_scales_the_friction_per_direction(circuit):
    """pressure_dependent_friction: F_f (1 + kappa(v) p_g / 5 bar), kappa_+ above v = 0,
    kappa_- below; the nominal force at the null and at atmospheric chambers. (Scaling only
    the dry part, F_f less C_v v, was tried: on the dev scenario it predicted the held-out
    tests worse, held-out LR 56.9 against 177.8.)"""
    from kneeid.gas import P_ATM

    fr = circuit.friction
    p_a = p_b = P_ATM + 5e5                                  # p_g = 5 bar
    c = _with(circuit, make_effect("pressure_dependent_friction", {"kappa": [0.2, -0.1]}))
    for v, kappa in ((0.3, 0.2), (-0.3, -0.1)):
        f0 = float(fr.force(v, None, 0.0, p_a, p_b))
        got = float(c.friction_force(v, jnp.zeros(0), 0.0, p_a, p_b, [jnp.zeros(0)]))
        assert got == pytest.approx(f0 * (1.0 + kappa), rel=1e-12)
    null = _with(circuit, make_effect("pressure_dependent_friction"))
    assert float(null.friction_force(0.3, jnp.zeros(0), 0.0, p_a, p_b, [jnp.zeros(0)])) == pytest.approx(
        float(fr.force(0.3, None, 0.0, p_a, p_b)), rel=1e-14)
    assert float(c.friction_force(0.3, jnp.zeros(0), 0.0, P_ATM, P_ATM, [jnp.zeros(0)])) == pytest.approx(
        float(fr.force(0.3, None, 0.0, P_ATM, P_ATM)), rel=1e-12)


def test_effect_parameters_are_trainable_leaves(circuit):
    c = _with(circuit, SensorOffsets(), make_effect("pressure_dependent_friction", {"kappa": [0.2, 0.1]}),
              make_effect("sensor_delay", {"delay_s": [0.0, 0.004, 0.0, 0.0, 0.0]}))
    param = Parametrisation(c, ("effects",))
    names = param.names()
    assert "effects.pressure_dependent_friction.kappa[1]" in names
    assert "effects.sensor_delay.delay_s[1]" in names
    theta = param.pack(c)
    back = param.unpack(theta, c)
    np.testing.assert_allclose(np.asarray(back.effects[1].kappa), [0.2, 0.1], rtol=1e-12)
    assert float(back.effects[2].delay_s[1]) == pytest.approx(0.004)
    # Only the effects acting in a configuration are relevant to its tests.
    rel_vessel = {names[i] for i in param.relevant("vessel", [5.0])}
    assert "effects.pressure_dependent_friction.kappa[0]" not in rel_vessel
    assert "effects.sensor_delay.delay_s[0]" in rel_vessel


@pytest.mark.parametrize("name,conf,signal,field", [
    ("valve_spool_dynamics", "vessel", "p_vessel", "tau_s"),
    ("valve_spool_dynamics", "vessel", "p_vessel", "tau2_s2"),
    ("supply_pressure_droop", "vessel", "p_vessel", "R_Pa_s_kg"),
    ("supply_pressure_droop", "vessel", "p_vessel", "K_Pa_s2_kg2"),
    ("supply_pressure_droop", "vessel", "p_vessel", "V_s_m3"),
    pytest.param("tube_dynamics", "vessel", "p_vessel", None, marks=pytest.mark.slow),
    ("pressure_dependent_friction", "cylinder_free", "x", None),
    pytest.param("frictional_lag", "cylinder_free", "x", None, marks=pytest.mark.slow),
    pytest.param("frictional_lag", "cylinder_free", "x", "tau2_s2", marks=pytest.mark.slow),
    pytest.param("heat_transfer", "cylinder_fixed", "p_A", None, marks=pytest.mark.slow),
])
def test_gradient_of_a_candidate_parameter_matches_finite_differences(circuit, name, conf, signal, field):
    from kneeid import SolverSettings

    # The spool sweeps the command through the table nodes, whose bends are C1 only: at 1e-10
    # the step sequence's noise was 0.4 % of this derivative (AD -1217.2, FD -1208.7), at 1e-12
    # AD -1211.8 against FD -1212.0 (h = 1e-3, 1e-2 relative: -1212.3).
    tol = 1e-12 if name == "valve_spool_dynamics" else 1e-10
    settings = SolverSettings(rtol=tol, atol=tol, max_steps=400_000)
    inp = _inputs(conf)
    cls = LIBRARY[name]
    field = field or next(iter(cls.parameters))
    probe = np.asarray(cls.probe[field], float)
    p0 = float(np.atleast_1d(probe)[0])

    def loss(val):  # the field's first entry (a vector field keeps its other probe entries)
        full = jnp.asarray(probe).at[0].set(val) if probe.ndim else val
        e = make_effect(name, {**cls.probe, field: full})
        y = _with(circuit, e).simulate(conf, inp, settings).signals[signal]
        return jnp.mean((y / (1e5 if signal.startswith("p") else 1e-2)) ** 2)

    g = float(jax.grad(loss)(jnp.asarray(p0)))
    h = 1e-3 * p0
    fd = float((loss(p0 + h) - loss(p0 - h)) / (2 * h))
    assert np.isfinite(g)
    assert g == pytest.approx(fd, rel=2e-3, abs=1e-12 * abs(fd) + 1e-14)


@pytest.mark.parametrize("tau", [0.0, 0.004])
def test_gradient_of_the_tube_lag_matches_finite_differences(circuit, tau):
    """At the null too: the lag's blend is smooth through tau = 0 (its derivative there is
    the first-order lag term, what the diagnosis's score reads)."""
    from kneeid import SolverSettings

    settings = SolverSettings(rtol=1e-10, atol=1e-10, max_steps=200_000)
    inp = _inputs("vessel")

    def loss(val):
        y = _with(circuit, make_effect("tube_dynamics", {"tau_s": val})).simulate("vessel", inp, settings).signals["p_vessel"]
        return jnp.mean((y / 1e5) ** 2)

    g = float(jax.grad(loss)(jnp.asarray(tau)))
    h = 1e-5
    fd = float((loss(tau + h) - loss(tau - h)) / (2 * h))
    assert abs(fd) > 1.0  # the lag moves this loss: a vanishing derivative would not test anything
    assert g == pytest.approx(fd, rel=2e-3)


def test_a_tube_lag_delays_a_vessel_charge_by_its_time_constant(circuit):
    """A first-order lag of the charging flow shifts the (nearly linear) early charge of a
    vessel by about tau; at tau = 0 the states ride along without changing the signals."""
    inp = _inputs("vessel")
    t = np.asarray(inp.t)
    y0 = np.asarray(circuit.simulate("vessel", inp).signals["p_vessel"])
    shifts = np.arange(0.0, 0.02, 0.0002)
    for tau in (0.005, 0.01):
        y1 = np.asarray(_with(circuit, make_effect("tube_dynamics", {"tau_s": tau})).simulate("vessel", inp).signals["p_vessel"])
        err = [np.mean((np.interp(t - s, t, y0)[10:90] - y1[10:90]) ** 2) for s in shifts]
        assert 0.7 * tau <= shifts[int(np.argmin(err))] <= 1.2 * tau, tau


@pytest.mark.parametrize("R,K", [(1e7, 0.0), (0.0, 2e9)])
def test_a_supply_droop_sags_a_choked_charge_and_its_lag_buffers_the_opening(circuit, R, K):
    """A vessel charging choked from atmosphere at a fixed opening (6 V, ~5 g/s, m = k p_in):
    the sag q settles where q = R m + K m^2 with m = k (p_s - q), and cuts the charge by
    q / p_s; the inlet volume's lag gives back the mass it delivers after the opening, at the
    line's lag T(q) = sqrt((C R_d(q))^2 + T_0^2), C = V_s / (R_air T), R_d = sqrt(R^2 + 4 K q)
    (at V_s = 0 the sag follows at the 2 ms floor T_0). A turbulent line's lag grows with the
    sag, so it gives back less than its settled lag would: 2/3 of it for R = 0."""
    from kneeid.effects import _TUBE_FLOOR

    t = np.arange(0.0, 0.1, 0.005)
    th = np.arange(0.0, 0.1, 0.01)
    p_s = 7e5
    inp = make_inputs(t, np.full(th.shape, 6.0), th, np.full(t.shape, p_s), channel=0, volume=4e-4,
                      initial=[P_ATM, P_ATM, 0.0])
    V_s = 5e-5

    def charge(**values):
        return np.asarray(_with(circuit, make_effect("supply_pressure_droop", values)).simulate("vessel", inp)
                          .signals["p_vessel"])

    p0 = charge()
    p_inst = charge(R_Pa_s_kg=R, K_Pa_s2_kg2=K)
    p_lag = charge(R_Pa_s_kg=R, K_Pa_s2_kg2=K, V_s_m3=V_s)
    gain = 1.4 * 287.0 * 293.15 / 4e-4         # dP/dm of the vessel's inflow (Eq 4.4, n = kappa)
    k = (p0[1] - p0[0]) / 0.005 / gain / p_s    # the nominal choked flow over the inlet pressure
    assert 4e-3 < k * p_s < 6e-3
    # w = p_s - q solves K k^2 w^2 + (R k + 1) w - p_s = 0
    w = p_s / (1 + R * k) if K == 0 else (-(R * k + 1) + np.sqrt((R * k + 1) ** 2 + 4 * K * k**2 * p_s)) / (2 * K * k**2)
    q = p_s - w
    C = V_s / (287.0 * 293.15)
    assert 0.004 < C * (R + 2 * K * k * w) < 0.012   # the settled lag: one the 5 ms samples resolve

    def buffered(lag):
        """The mass (as vessel pressure) the lag gives back while the sag rises, from
        q' = (s(k (p_s - q)) - q) / T(q): the integral of k (q_settled - q) dt, taken over q
        (for a constant T and linear s it is k q T / (1 + g), g the line's loop gain)."""
        r = (np.arange(20_000) + 0.5) / 20_000 * q
        mm = k * (p_s - r)
        return gain * k * np.sum((q - r) * lag(r) / ((R + K * mm) * mm - r)) * q / 20_000

    floor = lambda r: np.full_like(r, _TUBE_FLOOR)  # noqa: E731
    line = lambda r: np.hypot(C * np.sqrt(R**2 + 4 * K * r + 1e6), _TUBE_FLOOR)  # noqa: E731
    late = slice(6, 20)                         # 30-95 ms: choked throughout, past the lags' transients
    assert np.allclose(p_inst[late] - p0[late], -(p0[late] - P_ATM) * q / p_s + buffered(floor), rtol=0.03)
    extra = buffered(line) - buffered(floor)
    assert extra > 300.0
    assert np.allclose(p_lag[10:20] - p_inst[10:20], extra, rtol=0.03)


def test_a_supply_droop_lets_a_vessel_fill_to_supply():
    """The sag is read at the flow drawn at the inlet pressure, so it vanishes as the vessel
    fills: a full opening (10 V) charges to the supply whatever the restriction."""
    from kneeid import thesis_circuit

    t = np.arange(0.0, 1.5, 0.005)
    th = np.arange(0.0, 1.5, 0.01)
    inp = make_inputs(t, np.full(th.shape, 10.0), th, np.full(t.shape, 7e5), channel=0, volume=4e-4,
                      initial=[P_ATM, P_ATM, 0.0])
    for values in ({"K_Pa_s2_kg2": 6e8, "V_s_m3": 5e-5}, {"R_Pa_s_kg": 1e7, "K_Pa_s2_kg2": 1.3e8}):
        p = np.asarray(_with(thesis_circuit(), make_effect("supply_pressure_droop", values)).simulate("vessel", inp)
                       .signals["p_vessel"])
        assert abs(p[-1] - 7e5) < 500.0, values
        assert np.all(p > P_ATM - 500.0)


def test_a_supply_droop_reports_the_orifice_area_of_its_turbulent_part():
    from kneeid.effects import SupplyPressureDroop

    d = SupplyPressureDroop(R_Pa_s_kg=1e6, K_Pa_s2_kg2=6e8, V_s_m3=8e-5).derived()
    rho = 7e5 / (287.0 * 293.15)
    assert d["A_s_m2"] == pytest.approx((2 * rho * 6e8) ** -0.5, rel=1e-3)   # 1.0e-5 m^2
    assert d["sag_10g_s_Pa"] == pytest.approx(1e4 + 6e4, rel=1e-12)
    assert d["tau_10g_s_s"] == pytest.approx(8e-5 / (287.0 * 293.15) * (1e6 + 1.2e7), rel=1e-3)  # 12.4 ms
    assert "A_s_m2" not in SupplyPressureDroop(R_Pa_s_kg=1e6).derived()


def test_sensor_delay_has_finite_gradients_on_padded_times():
    """Batched tests are padded by repeating their last sample time; the delay's derivative
    must stay finite there."""
    from kneeid.effects import SensorDelay

    t = jnp.concatenate([jnp.arange(0.0, 0.1, 0.005), jnp.full(5, 0.095)])
    y = jnp.concatenate([jnp.sin(30.0 * jnp.arange(0.0, 0.1, 0.005)), jnp.full(5, jnp.sin(30.0 * 0.095))])

    def f(d):
        e = SensorDelay(delay_s=jnp.array([0.0, d, 0.0, 0.0, 0.0]))
        return jnp.sum(e.observe(t, {"p_A": y})["p_A"])

    assert np.isfinite(float(jax.jacfwd(f)(0.003)))
    assert np.isfinite(float(jax.grad(f)(0.0)))


@pytest.mark.parametrize("lags", [None, (0.0065, 0.0055), (0.01, 0.005)])
def test_the_frictional_lag_is_the_second_order_lag_of_the_signed_velocity(lags):
    """b = 0: a first-order lag of ~a behind a parasitic one of ~F (F the 0.2 ms floor);
    b = T1 T2, a = T1 + T2: the two lags T1, T2 in series. Checked against an explicit
    cascade of first-order lags on a velocity that reverses (the lagged q must pass zero)."""
    from scipy.integrate import solve_ivp

    from kneeid.effects import _TAU_FLOOR, FrictionalLag

    F = _TAU_FLOOR
    # as integrated A = a + F, B = b + F A; lags T1, T2 in series: A = T1 + T2, B = T1 T2
    a, b = (0.01, 0.0) if lags is None else (sum(lags) - F, lags[0] * lags[1] - F * sum(lags))
    e = FrictionalLag(tau_s=a, tau2_s2=b)
    v = lambda t: 0.1 * np.sin(2 * np.pi * 2.0 * t)  # noqa: E731
    t = np.linspace(0.0, 0.5, 501)
    z0 = np.asarray(e.initial_state("cylinder_free", {"v": v(0.0)}))
    sol = solve_ivp(lambda tt, z: np.asarray(e.state_rate(jnp.asarray(z), {"v": v(tt)})), (0, 0.5), z0,
                    t_eval=t, rtol=1e-10, atol=1e-12, method="LSODA")
    A = a + F
    B = b + F * A
    T1 = (A + np.sqrt(A * A - 4 * B)) / 2
    T2 = A - T1
    if lags is not None:
        assert (T1, T2) == pytest.approx(lags, rel=1e-6)
    else:
        assert T1 == pytest.approx(a, abs=1e-5) and T2 == pytest.approx(F, abs=1e-5)
    ref = solve_ivp(lambda tt, y: [(v(tt) - y[0]) / T1, (y[0] - y[1]) / T2], (0, 0.5), [0.0, 0.0], t_eval=t,
                    rtol=1e-10, atol=1e-12).y[1]
    late = t > 0.2                                   # past the start's transient
    np.testing.assert_allclose(sol.y[0][late], ref[late], atol=1e-6)
    # steady sine response: gain and phase lag of 1 / (1 + A s + B s^2) at 2 Hz
    w = 2 * np.pi * 2.0
    H = 1.0 / (1.0 + 1j * w * A - B * w * w)
    np.testing.assert_allclose(sol.y[0][late], 0.1 * np.abs(H) * np.sin(w * t[late] + np.angle(H)), atol=1e-6)
    # the lagged velocity passes zero after the reversal (t = 0.25 s), by about the delay A
    k = np.flatnonzero(late & (t < 0.35) & (np.sign(sol.y[0]) != np.sign(np.roll(sol.y[0], 1))))
    assert len(k) == 1 and t[k[0]] - 0.25 == pytest.approx(-np.angle(H) / w, abs=1.5e-3)
    d = e.derived()
    assert d["zeta"] == pytest.approx(A / (2 * np.sqrt(B)), rel=1e-9)
    assert d["T1_s"] == pytest.approx(T1, rel=1e-9) and d["T2_s"] == pytest.approx(T2, rel=1e-6)


def test_time_constants_below_the_floor_are_not_resolved():
    # The diagnosis does not report a lag or delay below _TAU_FLOOR (0.2 ms) as found.
    assert not make_effect("sensor_delay", {"delay_s": [5e-6, 1.8e-5, 0.0, 6.8e-5, 9e-6]}).resolved()
    assert make_effect("sensor_delay", {"delay_s": [0.0, 0.004, 0.0, 0.0, 0.0]}).resolved()
    assert not make_effect("frictional_lag", {"tau_s": 1e-4}).resolved()
    assert make_effect("frictional_lag", {"tau_s": 0.02}).resolved()
    assert make_effect("frictional_lag", {"tau_s": 0.0, "tau2_s2": 1e-6}).resolved()
    assert not make_effect("valve_spool_dynamics", {"tau_s": 0.0}).resolved()
    assert not make_effect("valve_spool_dynamics", {"tau_s": 1e-4, "tau2_s2": 1e-8}).resolved()
    assert make_effect("valve_spool_dynamics", {"tau_s": 0.0, "tau2_s2": 1e-6}).resolved()  # undamped 160 Hz
    assert make_effect("valve_null_offset", {"offset_V": 1e-4}).resolved()  # no floor on a command offset


@pytest.mark.parametrize("v0", [0.1, -0.05])
def test_a_dahl_element_starts_where_the_regularised_coulomb_term_is(circuit, v0):
    """A window that starts on a sliding rod starts its presliding element saturated at the
    direction's Coulomb level, so the effect adds no force at t0 (from w = 0 it would remove
    phi of the Coulomb force there)."""
    from kneeid.effects import Presliding

    c = _with(circuit, Presliding(phi=0.5, k_N_m=2e5))
    inp = make_inputs(np.arange(0.0, 0.1, 1.0 / FS), [5.0], [0.0], np.full(20, 7e5), initial=[4e5, 4.6e5, 0.01, v0])
    y0 = c.initial_state("cylinder_free", inp)
    w0 = float(y0[-1])
    branch = circuit.friction.positive if v0 > 0 else circuit.friction.negative
    f_ref = 0.5 * float(circuit.friction.positive.F_cf + circuit.friction.negative.F_cf)
    assert w0 * f_ref == pytest.approx(float(np.sign(v0) * branch.F_cf), rel=1e-6)  # saturated, this direction
    zf = circuit.friction.initial_state()
    f_nom = float(circuit.friction_force(jnp.asarray(v0), zf, 0.01, 4e5, 4.6e5))
    f_eff = float(c.friction_force(jnp.asarray(v0), zf, 0.01, 4e5, 4.6e5, (y0[-1:],)))
    assert f_eff == pytest.approx(f_nom, abs=1e-9)
    assert abs(f_nom) > 10.0  # the Coulomb level a start at w = 0 removed half of


@pytest.mark.parametrize("p_b", [4.5e5, 4.2e5, 3.5e5, 6.5e5])
def test_a_dahl_element_on_a_rod_at_rest_starts_carrying_the_pressure_load(circuit, p_b):
    """At rest the element starts loaded by the net pressure force F_p (Eq 4.3) up to its
    capacity phi F_c, so the rod does not spring by F_p / (phi k) at t0; at phi = 0 the start
    changes nothing."""
    from kneeid.effects import Presliding

    c = _with(circuit, Presliding(phi=0.8, k_N_m=2e5))
    inp = make_inputs(np.arange(0.0, 0.1, 1.0 / FS), [5.0], [0.0], np.full(20, 7e5), initial=[4e5, p_b, 0.01, 0.0])
    w0 = float(c.initial_state("cylinder_free", inp)[-1])
    f_p = float(circuit.cylinder.piston_force(4e5, p_b))
    f_c = 0.5 * float(circuit.friction.positive.F_cf + circuit.friction.negative.F_cf)
    cap = 0.8 * f_c
    assert abs(w0) <= 1.0
    assert np.sign(w0) == np.sign(f_p)
    if abs(f_p) < 0.5 * cap:       # held: the element carries the load (to 2 %)
        assert 0.8 * f_c * w0 == pytest.approx(f_p, rel=0.02)
    elif abs(f_p) > 3.0 * cap:     # beyond its capacity: saturated
        assert abs(w0) > 0.98
    # The null: phi = 0 adds no force whatever w0 is.
    c0 = _with(circuit, Presliding(phi=0.0, k_N_m=2e5))
    y0 = c0.initial_state("cylinder_free", inp)
    zf = circuit.friction.initial_state()
    assert float(c0.friction_force(jnp.asarray(0.0), zf, 0.01, 4e5, p_b, (y0[-1:],))) == pytest.approx(
        float(circuit.friction_force(jnp.asarray(0.0), zf, 0.01, 4e5, p_b)), abs=1e-12)


@pytest.mark.parametrize("tau,tau2", [
    (2.03e-3, 2.09e-6),        # 110 Hz, zeta 0.7
    (5e-3, 6.25e-6),           # critically damped
    (5e-3, 6.25e-6 * (1 + 1e-7)),  # just under, the near-critical series
    (5e-3, 1e-7),              # strongly overdamped
    (5e-3, 0.0),               # first-order lag
    (0.0, 1e-6),               # undamped
])
def test_the_spool_command_is_the_second_order_lag_of_the_held_command(tau, tau2):
    """The closed form per hold period (scan of the 2x2 transition matrix) against the lag
    b u_s'' + a u_s' + u_s = u integrated by LSODA through the same staircase command."""
    from scipy.integrate import solve_ivp

    th = np.arange(0.0, 0.2, 1.0 / CONTROL)
    uh = 5.0 + np.where(np.arange(th.size) % 7 < 3, 1.5, -0.7) + 0.1 * np.arange(th.size) / th.size
    t = np.linspace(0.0, 0.199, 397)
    inp = make_inputs(t, uh, th, np.full(t.shape, 7e5), initial=[4e5, 4.6e5, 0.0])
    e = make_effect("valve_spool_dynamics", {"tau_s": tau, "tau2_s2": tau2})
    ctx = {"inputs": inp, "aux": {e.name: e.prepare(inp)}}
    got = np.array([float(e.command(inp.command(s), None, {**ctx, "t": jnp.asarray(s)})) for s in t])

    ref = np.empty_like(t)
    y = np.array([uh[0], 0.0])
    for k in range(th.size):  # period by period: the ODE's right-hand side jumps at each hold
        sel = (t >= th[k]) & (t < (th[k + 1] if k + 1 < th.size else np.inf))
        end = th[k] + 1.0 / CONTROL
        if tau2 > 0:
            rhs = lambda s, z, u=uh[k]: [z[1], (u - z[0] - tau * z[1]) / tau2]
        else:
            rhs = lambda s, z, u=uh[k]: [(u - z[0]) / tau, 0.0]
        sol = solve_ivp(rhs, (th[k], end), y, t_eval=np.concatenate([t[sel], [end]]), rtol=1e-11, atol=1e-12,
                        method="LSODA")
        ref[sel] = sol.y[0, :-1]
        y = sol.y[:, -1]
    assert np.max(np.abs(got - ref)) <= 1e-7, np.max(np.abs(got - ref))
    assert np.max(np.abs(got - uh[np.searchsorted(th, t, side="right") - 1])) > 0.05  # the lag shows


def test_the_spool_lag_is_smooth_in_its_second_coefficient_through_zero():
    """tau2 -> 0 is the first-order lag (a pole at -inf): the closed form's derivative in tau2
    is finite there and matches a one-sided finite difference, and it is continuous through the
    near-critical branch boundary."""
    from kneeid.effects import _second_order_response

    def e_at(tau, tau2, s):
        phi = _second_order_response(tau + 1e-20, tau2 + 1e-60, s)
        return phi[0] * 1.0 + phi[1] * 30.0

    for s in (1e-3, 5e-3, 1e-2):
        g = float(jax.grad(e_at, argnums=1)(5e-3, 0.0, s))
        h = 1e-10
        fd = float((e_at(5e-3, h, s) - e_at(5e-3, 0.0, s)) / h)
        assert np.isfinite(g) and g == pytest.approx(fd, rel=1e-3), (s, g, fd)
    # Across the series' boundary |q| = 1e-4 at t = 5 ms: the response is continuous there.
    tau, s = 5e-3, 5e-3
    crit = tau**2 / 4.0
    tau2 = np.array([crit * (1 + d) for d in np.linspace(-2e-5, 2e-5, 81)])
    vals = np.array([float(e_at(tau, b, s)) for b in tau2])
    assert np.max(np.abs(np.diff(vals, 2))) < 1e-9


def test_the_spool_reports_its_natural_frequency_and_damping():
    e = make_effect("valve_spool_dynamics", {"tau_s": 2 * 0.7 / (2 * np.pi * 110.0), "tau2_s2": (2 * np.pi * 110.0) ** -2})
    d = e.derived()
    assert d["f_n_hz"] == pytest.approx(110.0, rel=1e-12) and d["zeta"] == pytest.approx(0.7, rel=1e-12)
    assert make_effect("valve_spool_dynamics", {"tau_s": 0.004}).derived() == {}  # first order: no frequency
