"""Whole-circuit simulations: vessel, fixed rod, free rod, driven piston."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from kneeid import OrificeTable, SolverSettings, make_inputs, simulate_float32
from kneeid.gas import P_ATM


def square_inputs(u_values, durations, fs=1000.0, control=100.0, **kw):
    t_end = float(sum(durations))
    t = np.arange(0.0, t_end, 1.0 / fs)
    th = np.arange(0.0, t_end, 1.0 / control)
    edges = np.cumsum(durations)
    uh = np.asarray(u_values)[np.minimum(np.searchsorted(edges, th, side="right"), len(u_values) - 1)]
    return make_inputs(t, uh, th, np.full(t.shape, 7e5), **kw)


def closed_valve(circuit):
    closed = OrificeTable.closed()
    return eqx.tree_at(lambda c: (c.valve.A_inlet, c.valve.A_exhaust, c.valve.B_inlet, c.valve.B_exhaust),
                       circuit, (closed, closed, closed, closed))


def test_closed_vessel_holds_its_pressure(circuit):
    c = closed_valve(circuit)
    inp = square_inputs([8.0, 2.0], [0.5, 0.5], channel=0, volume=4e-4, initial=[3.3e5, P_ATM, 0.0])
    p = np.asarray(c.simulate("vessel", inp).signals["p_vessel"])
    np.testing.assert_allclose(p, 3.3e5, rtol=0, atol=1e-6)


def test_charged_vessel_settles_at_supply(circuit):
    inp = square_inputs([9.0], [1.5], channel=0, volume=4e-4, initial=[P_ATM, P_ATM, 0.0])
    sim = circuit.simulate("vessel", inp)
    p = np.asarray(sim.signals["p_vessel"])
    assert int(sim.result) == 0
    assert p[-1] == pytest.approx(7e5, rel=5e-4)
    assert np.all(np.diff(p) >= -1.0)  # monotone to within the solver tolerance (0.1 Pa)


def test_small_opening_settles_at_cracking_ratio(circuit):
    # Table I.12: channel A inlet at 5.4 V has a = 0.835; the vessel levels at a * supply.
    inp = square_inputs([5.4], [40.0], fs=50.0, channel=0, volume=4e-4, initial=[P_ATM, P_ATM, 0.0])
    p = np.asarray(circuit.simulate("vessel", inp).signals["p_vessel"])
    a = float(circuit.valve.A_inlet.a[27])
    assert a == 0.835
    assert p[-1] == pytest.approx(a * 7e5, rel=2e-3)
    assert p[-1] < 0.9 * 7e5


def test_vessel_discharges_to_exhaust_cracking_level(circuit):
    # Channel A exhaust at 0 V: a = 0.988, so discharge stops at P_atm / 0.988.
    inp = square_inputs([0.0], [2.0], channel=0, volume=4e-4, initial=[7e5, P_ATM, 0.0])
    p = np.asarray(circuit.simulate("vessel", inp).signals["p_vessel"])
    assert p[-1] == pytest.approx(P_ATM / 0.988, rel=2e-3)


def test_channel_B_charges_below_neutral(circuit):
    inp = square_inputs([1.0], [1.0], channel=1, volume=4e-4, initial=[P_ATM, P_ATM, 0.0])
    p = np.asarray(circuit.simulate("vessel", inp).signals["p_vessel"])
    assert p[-1] > 6.9e5


def test_fixed_rod_force_follows_pressures(circuit):
    inp = square_inputs([7.0, 3.0], [0.5, 0.5], initial=[3e5, 3e5, 0.0])
    sim = circuit.simulate("cylinder_fixed", inp)
    s = {k: np.asarray(v) for k, v in sim.signals.items()}
    np.testing.assert_allclose(s["F"], s["p_A"] * 1.96e-3 - s["p_B"] * 1.65e-3 - P_ATM * 3.14e-4, rtol=1e-12)
    assert s["F"][499] > 300 and s["F"][-1] < -300


def test_free_rod_hits_end_stops_and_stays_in_stroke(circuit):
    inp = square_inputs([7.0, 3.0], [1.0, 1.0], initial=[3e5, 3e5, 0.0])
    sim = circuit.simulate("cylinder_free", inp)
    x = np.asarray(sim.signals["x"])
    assert int(sim.result) == 0
    assert x[999] == pytest.approx(0.08, abs=2e-4)
    assert x[-1] == pytest.approx(-0.08, abs=2e-4)
    assert np.all(np.abs(x) < 0.0805)


def test_free_rod_sine_is_mid_stroke(circuit):
    t = np.arange(0.0, 2.0, 1e-3)
    th = np.arange(0.0, 2.0, 1e-2)
    inp = make_inputs(t, 5.1 + 0.8 * np.sin(2 * np.pi * 2.0 * th), th, np.full(t.shape, 7e5),
                      initial=[4e5, 4.6e5, 0.0])
    sim = circuit.simulate("cylinder_free", inp)
    x = np.asarray(sim.signals["x"])
    assert int(sim.result) == 0
    assert np.ptp(x[1000:]) > 1e-3 and np.all(np.abs(x) < 0.079)


def test_driven_piston_force_is_pressure_plus_friction(circuit):
    t = np.arange(0.0, 4.0, 0.01)
    x = 0.02 * np.sin(2 * np.pi * 0.25 * t)
    area = np.pi * 0.025**2 / 4
    inp = make_inputs(t, [5.0], [0.0], x_drive=x, p_A_drive=np.full(t.shape, 4e5),
                      piston_area=area, rod_area=0.0)
    F = np.asarray(circuit.simulate("cylinder_driven", inp).signals["F"])
    v = np.gradient(x, t)
    f_p = (4e5 - P_ATM) * area
    fric = np.asarray(jax.vmap(circuit.friction)(jnp.asarray(v)))
    np.testing.assert_allclose(F, f_p - fric, rtol=1e-10)


def test_simulations_batch_with_vmap(circuit):
    ins = [square_inputs([u], [0.5], channel=ch, volume=4e-4, initial=[P_ATM, P_ATM, 0.0])
           for u, ch in ((8.0, 0), (6.5, 0), (2.0, 1))]
    batch = jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *ins)
    sims = jax.vmap(lambda i: circuit.simulate("vessel", i))(batch)
    for k, i in enumerate(ins):
        single = circuit.simulate("vessel", i).signals["p_vessel"]
        np.testing.assert_allclose(sims.signals["p_vessel"][k], single, rtol=1e-9)


def test_float32_simulation_follows_float64_within_the_sensors_resolution(circuit):
    t = np.arange(0.0, 2.0, 1e-3)
    th = np.arange(0.0, 2.0, 1e-2)
    ins = [make_inputs(t, 5.1 + a * np.sin(2 * np.pi * 2.0 * th), th, np.full(t.shape, 7e5),
                       initial=[4e5, 4.6e5, 0.0]) for a in (0.8, 0.6)]
    ref = circuit.simulate("cylinder_free", ins[0], SolverSettings(rtol=1e-10, atol=1e-10)).signals
    sim = simulate_float32(circuit, "cylinder_free", ins[0])
    assert jax.config.jax_enable_x64  # the caller's setting is restored
    assert int(sim.result) == 0
    assert all(v.dtype == jnp.float32 for v in sim.signals.values())
    assert circuit.cylinder.mass.dtype == jnp.float64  # the caller's circuit is not cast
    # The free rod sine moves 10 mm here; float32 at FLOAT32_SETTINGS keeps within 1 um, 5 Pa.
    assert np.ptp(np.asarray(ref["x"])) > 5e-3
    np.testing.assert_allclose(np.asarray(sim.signals["x"], float), ref["x"], rtol=0, atol=1e-6)
    for k in ("p_A", "p_B"):
        np.testing.assert_allclose(np.asarray(sim.signals[k], float), ref[k], rtol=0, atol=5.0)
    batch = jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *ins)
    sims = simulate_float32(circuit, "cylinder_free", batch)
    assert sims.signals["x"].shape == (2, t.size)
    np.testing.assert_allclose(np.asarray(sims.signals["x"][0], float), ref["x"], rtol=0, atol=1e-6)


def _sensitivity_problem(circuit, inputs):
    """s -> (circuit, inputs): dead volume V_0A and Coulomb friction (relative), initial p_A
    (bar), and the time constant of a frictional lag (10 ms units)."""
    from kneeid.effects import make_effect

    c0 = eqx.tree_at(lambda c: c.effects, circuit, (make_effect("frictional_lag"),))

    def build(s):
        c = eqx.tree_at(lambda c: (c.cylinder.V_0A, c.friction.positive.F_cf, c.effects[0].tau_s), c0,
                        (c0.cylinder.V_0A * s[0], c0.friction.positive.F_cf * s[1], 0.01 * s[3]))
        return c, eqx.tree_at(lambda i: i.initial, inputs, inputs.initial.at[0].add(1e5 * (s[2] - 1.0)))

    return build


def test_sensitivities_match_finite_differences_on_a_sine(circuit):
    from kneeid.circuit import simulate_sensitivities

    t = np.arange(0.0, 1.0, 2e-3)
    th = np.arange(0.0, 1.0, 1e-2)
    inp = make_inputs(t, 5.1 + 0.8 * np.sin(2 * np.pi * 2.0 * th), th, np.full(t.shape, 7e5),
                      initial=[4e5, 4.6e5, 0.0])
    build = _sensitivity_problem(circuit, inp)
    s0 = jnp.ones(4)
    sim, J = jax.jit(lambda s: simulate_sensitivities(build, s, "cylinder_free", SolverSettings(rtol=1e-8, atol=1e-8)))(s0)
    assert int(sim.result) == 0
    fine = SolverSettings(rtol=1e-11, atol=1e-11, max_steps=400_000)
    f = jax.jit(lambda s: build(s)[0].simulate("cylinder_free", build(s)[1], fine).signals)
    h = 1e-3  # the adaptive solve's own error (rtol 1e-6) swamps central differences at smaller steps
    for j in range(4):
        e = np.zeros(4)
        e[j] = h
        plus, minus = f(s0 + e), f(s0 - e)
        for k in ("p_A", "p_B", "x"):
            fd = (np.asarray(plus[k]) - np.asarray(minus[k])) / (2 * h)
            err = np.abs(np.asarray(J[k][:, j]) - fd).max() / np.abs(fd).max()
            assert err < 5e-3, (k, j, err)


def test_sensitivities_through_end_stops_agree_with_the_discrete_derivative(circuit):
    """Where differentiating the solver is stable (no stiff effect), the forward sensitivities
    and ``jax.jacfwd`` through the solve give the same Jacobian, impacts included."""
    from kneeid.circuit import simulate_sensitivities

    inp = square_inputs([7.0, 3.0], [0.4, 0.6], fs=500.0, initial=[3e5, 3e5, 0.0])
    build = _sensitivity_problem(circuit, inp)
    s0 = jnp.ones(4)
    st = SolverSettings(rtol=1e-8, atol=1e-8, adjoint="forward")
    sim, J = jax.jit(lambda s: simulate_sensitivities(build, s, "cylinder_free", st))(s0)
    x = np.asarray(sim.signals["x"])
    assert x.max() > 0.0799 and x.min() < -0.0795  # both stops are hit
    Jd = jax.jit(jax.jacfwd(lambda s: build(s)[0].simulate("cylinder_free", build(s)[1], st).signals))(s0)
    for k in ("p_A", "p_B", "x"):
        a, b = np.asarray(J[k]), np.asarray(Jd[k])
        assert np.all(np.isfinite(a))
        err = np.abs(a - b) / np.abs(b).max(axis=0)
        # At an impact the two differ by a few percent of the column's peak (the discrete
        # derivative belongs to one step sequence through a 10 um contact); elsewhere they agree.
        assert np.all(err.max(axis=0) < 5e-2), (k, err.max(axis=0))
        assert np.all(np.quantile(err, 0.98, axis=0) < 2e-3), (k, np.quantile(err, 0.98, axis=0))


def test_driven_piston_with_a_friction_state_has_forward_mode_sensitivities(circuit):
    # The driven piston integrates a friction state (here the frictional lag) along the
    # measured motion; the fit's Jacobians take forward-mode derivatives through that solve.
    from kneeid.circuit import simulate_sensitivities
    from kneeid.effects import FrictionalLag

    t = np.arange(0.0, 2.0, 0.005)
    inp = make_inputs(t, [5.0], [0.0], x_drive=0.02 * np.sin(2 * np.pi * 1.0 * t), p_A_drive=np.full(t.shape, 4e5),
                      piston_area=4.9e-4)
    st = SolverSettings(adjoint="forward")

    def build(s):
        return eqx.tree_at(lambda c: c.effects, circuit, (FrictionalLag(tau_s=s[0]),)), inp

    s0 = jnp.array([0.02])
    sim, jac = simulate_sensitivities(build, s0, "cylinder_driven", st)
    assert int(sim.result) == 0
    h = 1e-3  # the adaptive solve's own error (rtol 1e-6) swamps central differences at smaller steps
    F = lambda tau: np.asarray(build(jnp.array([tau]))[0].simulate("cylinder_driven", inp, st).signals["F"])
    fd = (F(0.02 + h) - F(0.02 - h)) / (2 * h)
    J = np.asarray(jac["F"])[:, 0]
    assert np.max(np.abs(fd)) > 10.0  # N per s of lag: the lag matters on this motion
    np.testing.assert_allclose(J, fd, atol=0.03 * np.max(np.abs(fd)))  # measured: 1.2 %


def test_driven_piston_with_a_very_stiff_dahl_element_still_solves(circuit):
    # A Dahl element with k / F_c ~ 1e8 1/m (F_c at its 1 mN floor, as a real-data fit reached):
    # Kvaerno5's stage equations have no Newton solution at 10 ms samples; the implicit-Euler
    # fallback on the same grid solves it, and the element then tracks its saturated value.
    from kneeid.effects import Presliding

    t = np.arange(0.0, 4.0, 0.01)
    inp = make_inputs(t, [5.0], [0.0], x_drive=0.02 * np.sin(2 * np.pi * 0.5 * t), p_A_drive=np.full(t.shape, 2e5),
                      piston_area=4.9e-4)
    fr = eqx.tree_at(lambda f: (f.positive.F_cf, f.negative.F_cf), circuit.friction, (jnp.asarray(1e-3), jnp.asarray(1e-3)))
    c = eqx.tree_at(lambda c: (c.friction, c.effects), circuit, (fr, (Presliding(phi=0.3, k_N_m=2e5),)))
    sim = c.simulate("cylinder_driven", inp)
    assert int(sim.result) == 0
    F = np.asarray(sim.signals["F"])
    assert np.all(np.isfinite(F))
    ref = np.asarray(eqx.tree_at(lambda c: c.friction, circuit, fr).simulate("cylinder_driven", inp).signals["F"])
    # phi F_c (w - sat) is at most 0.3 mN x 2 here: the element cannot move F by more.
    assert np.max(np.abs(F - ref)) < 1e-3


@pytest.mark.parametrize("configuration", ["vessel", "cylinder_fixed", "cylinder_free"])
def test_valve_tables_read_once_per_hold_give_the_same_rates(circuit, configuration):
    """Circuit.prepare reads the valve tables at every held command; the rates from them equal
    those that read the tables at each evaluation (also mid-period, at a hold edge and for a
    channel-B vessel test), and an effect that changes the command turns the shortcut off."""
    from kneeid.effects import make_effect

    inp = square_inputs([7.3, 4.1, 5.02, 2.6], [0.25, 0.25, 0.25, 0.25], channel=1 if configuration == "vessel" else 0,
                        volume=4e-4, initial=[4e5, 2e5, 0.01, 0.02])
    aux = circuit.prepare(inp)
    assert aux["_valve"].shape == (inp.u_hold.shape[0], 4, 8)  # A_eff, b, a, beta and the extended flow's 4 knots
    y = circuit.initial_state(configuration, inp)
    for t in (0.0, 0.137, 0.25, 0.5 + 1e-9, 0.91):
        np.testing.assert_allclose(circuit.rates(configuration, t, y, inp, aux), circuit.rates(configuration, t, y, inp),
                                   rtol=1e-13, atol=1e-9)
    shifted = eqx.tree_at(lambda c: c.effects, circuit, (make_effect("valve_null_offset", {"offset_V": 0.3}),))
    assert "_valve" not in shifted.prepare(inp)
    plain = eqx.tree_at(lambda c: c.effects, circuit, (make_effect("valve_leakage"),))
    assert "_valve" in plain.prepare(inp)
    y = plain.initial_state(configuration, inp)
    np.testing.assert_allclose(plain.rates(configuration, 0.3, y, inp, plain.prepare(inp)),
                               plain.rates(configuration, 0.3, y, inp, {}), rtol=1e-13, atol=1e-9)


def test_hold_jump_clipping_takes_diffrax_s_steps(circuit):
    """kneeid's constant-cost jump clipping (_HoldJumps) against diffrax's own jump_ts on a
    free rod with a transport delay (jumps off the sample grid) and a square command: the
    same accepted and rejected steps, so the same trajectory to the last bit."""
    import diffrax

    from kneeid.circuit import _controller

    inp = square_inputs([7.0, 3.0, 6.0], [0.2, 0.25, 0.15], initial=[3e5, 3e5, 0.08], delay=1.3e-3)
    settings = SolverSettings()
    scale = circuit._scale("cylinder_free")
    aux = circuit.prepare(inp)
    y0 = circuit.initial_state("cylinder_free", inp) / scale

    def solve(controller):
        sol = diffrax.diffeqsolve(
            diffrax.ODETerm(lambda t, y, a: circuit.rates("cylinder_free", t, y * scale, inp, aux) / scale),
            diffrax.Tsit5(), inp.t[0], inp.t[-1], settings.dt0, y0, saveat=diffrax.SaveAt(ts=inp.t),
            stepsize_controller=controller, max_steps=settings.max_steps)
        return sol.ys, int(sol.stats["num_accepted_steps"]), int(sol.stats["num_rejected_steps"])

    ours = solve(_controller(settings, inp))
    theirs = solve(diffrax.PIDController(rtol=settings.rtol, atol=settings.atol, jump_ts=inp.t_hold[1:] + inp.delay))
    assert ours[1:] == theirs[1:]
    assert ours[1] > 60  # the 60 hold steps are all stepped to
    np.testing.assert_array_equal(np.asarray(ours[0]), np.asarray(theirs[0]))


def test_uniform_grids_index_and_interpolate_as_the_binary_search():
    """make_inputs marks grids within a quarter step of uniform; their hold and sample indices
    come from one division corrected by one knot each way (circuit._grid_index), which must
    give searchsorted's index and jnp.interp's numbers exactly: on a jittered grid, at and
    between knots, before and after its ends, on the repeated last times of a padded batch
    member, in the rates to the last bit, and through a solve."""
    import dataclasses

    from kneeid.batch import stack
    from kneeid.circuit import _grid_index, _interp, _uniform_step

    rng = np.random.default_rng(3)
    h = 1e-3
    xp = np.arange(400) * h + rng.uniform(-0.1, 0.1, 400) * h
    assert _uniform_step(xp) == pytest.approx(h, rel=1e-3)
    fp = np.sin(xp * 40.0) * 1e5 + 7e5
    x = np.concatenate([xp, xp + 1e-12, xp - 1e-12, rng.uniform(-0.01, 0.41, 500), [-1.0, 9.0]])
    step = _uniform_step(xp)
    fast = jax.vmap(lambda xx: _grid_index(jnp.asarray(xp), xx, step))(x)
    np.testing.assert_array_equal(np.asarray(fast), np.maximum(np.searchsorted(xp, x, side="right") - 1, 0))
    np.testing.assert_array_equal(np.asarray(jax.vmap(lambda xx: _interp(xx, jnp.asarray(xp), jnp.asarray(fp), step))(x)),
                                  np.asarray(jnp.interp(jnp.asarray(x), jnp.asarray(xp), jnp.asarray(fp))))
    # Beyond a quarter step off uniform, or uneven steps: the binary search.
    assert _uniform_step(np.arange(10) * h + np.r_[0, 0, 0, 0.3 * h, 0, 0, 0, 0, 0, 0]) is None
    assert _uniform_step(np.r_[0.0, 1.0, 3.0]) is None
    assert not make_inputs(np.r_[0.0, 1e-3, 3e-3], [5.0], [0.0]).uniform
    # A batch member padded by repeating its last time, held beyond its end.
    short = square_inputs([7.0, 3.0], [0.2, 0.1])
    short = eqx.tree_at(lambda i: i.p_supply, short, 7e5 + 1e4 * jnp.sin(50.0 * short.t))
    long = square_inputs([7.0, 3.0], [0.2, 0.25])
    batch, _ = stack([short, long], hold_time=True)
    first = jax.tree_util.tree_map(lambda a: a[0], batch)
    assert first.uniform
    slow = dataclasses.replace(first, uniform=False)
    for t in (0.0, 0.1, 0.1 + 5e-4, short.t[-1], 0.2999, 0.35):
        assert first.supply(t) == slow.supply(t) == jnp.interp(t, short.t, short.p_supply)
        assert first.hold_index(t) == slow.hold_index(t)
    inp = square_inputs([7.0, 3.0, 6.0], [0.2, 0.25, 0.15], initial=[3e5, 3e5, 0.08], delay=1.3e-3)
    assert inp.uniform
    from kneeid import thesis_circuit

    c = thesis_circuit()
    slow = dataclasses.replace(inp, uniform=False)
    aux = c.prepare(inp)
    y = c.initial_state("cylinder_free", inp)
    for t in (0.0, 0.2, 0.2 + 1.3e-3, 0.3337, 0.6 - 1e-4):
        np.testing.assert_array_equal(np.asarray(c.rates("cylinder_free", t, y, inp, aux)),
                                      np.asarray(c.rates("cylinder_free", t, y, slow, aux)))
    # Whole solves agree to the solver's tolerance (the two programs round differently).
    np.testing.assert_allclose(np.asarray(c.simulate("cylinder_free", inp).signals["x"]),
                               np.asarray(c.simulate("cylinder_free", slow).signals["x"]), rtol=0, atol=3e-7)


def test_hold_times_must_increase():
    with pytest.raises(ValueError, match="t_hold"):
        make_inputs(np.arange(0, 0.1, 1e-3), [5.0, 6.0, 7.0], [0.0, 0.05, 0.05])


def test_window_starts_read_the_recording_through_the_sensors(circuit):
    """A window starting mid-charge, recorded by a vessel sensor with a 4 ms delay: its first
    sample reports the state of 4 ms before the window. :meth:`Circuit.sensed_initial` reads
    the state at the window's start (the recording 4 ms later), and the circuit with that
    sensor simulated from it reproduces the recording from 4 ms on. A sensor offset is not
    taken out of the start (the window-state prior then holds it near zero); with no delay
    the start is the first sample itself."""
    from kneeid.effects import SensorDelay, SensorOffsets

    full = square_inputs([8.0], [0.3], channel=0, volume=4e-4, initial=[P_ATM, P_ATM, 0.0])
    p = np.asarray(circuit.simulate("vessel", full).signals["p_vessel"])
    t = np.asarray(full.t)
    d = 0.004
    recorded = np.interp(t - d, t, p)
    k0 = 50                                       # the window starts at 50 ms, mid-charge
    tw = t[k0:]
    win = square_inputs([8.0], [0.3], channel=0, volume=4e-4, initial=[recorded[k0], P_ATM, 0.0])
    win = eqx.tree_at(lambda i: (i.t, i.p_supply), win, (jnp.asarray(tw), win.p_supply[k0:]))
    rec = {"p_vessel": jnp.asarray(recorded[k0:])}
    delayed = eqx.tree_at(lambda c: c.effects, circuit, (SensorDelay(delay_s=jnp.array([d, 0.0, 0.0, 0.0, 0.0])),))
    init = np.asarray(delayed.sensed_initial("vessel", win, rec))
    assert abs(recorded[k0] - p[k0]) > 1e4        # the first sample: 32 kPa stale
    assert init[0] == pytest.approx(p[k0], abs=5.0)
    np.testing.assert_array_equal(init[1:], np.asarray(win.initial)[1:])
    sim = delayed.simulate("vessel", eqx.tree_at(lambda i: i.initial, win, jnp.asarray(init)))
    late = tw >= tw[0] + d
    np.testing.assert_allclose(np.asarray(sim.signals["p_vessel"])[late], recorded[k0:][late], atol=1.0)
    for c in (circuit, eqx.tree_at(lambda c: c.effects, circuit, (SensorOffsets(o_p_vessel=300.0),))):
        np.testing.assert_array_equal(np.asarray(c.sensed_initial("vessel", win, rec)), np.asarray(win.initial))


def _independent_rig():
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "experiments" / "independent_rig.py"
    spec = importlib.util.spec_from_file_location("independent_rig", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.mark.parametrize("test_id, signal, mae_max", [
    ("orifice_A_charge_7p0", "p_vessel", 5.0),      # measured 0.30 Pa
    ("orifice_B_discharge_5p4", "p_vessel", 30.0),  # 1.4 Pa: a small opening read on a node
    ("fixed_rod_sine_2Hz", "p_A", 15.0),            # 2.8 Pa
    ("fixed_rod_sine_2Hz", "F", 0.05),              # 0.009 N
    ("free_rod_sine_2Hz", "p_A", 30.0),             # 6.6 Pa
    ("free_rod_sine_2Hz", "x", 4e-5),               # 17 um: Eq 4.8's corner, rounded here
])
def test_the_circuit_agrees_with_an_independent_implementation_of_chapter_4(circuit, test_id, signal, mae_max):
    """kneeid's circuit against experiments/independent_rig.py (NumPy, SciPy's LSODA, sharp
    kinks, hard end stops), written from the thesis apart from the package, on the same
    protocol with the thesis's parameters. The pressures agree to a few Pa, far inside the
    sensors' noise (300 Pa on kneeid's rig), so neither carries an error of its own in Eq
    4.2-4.4, 4.13, 4.19 or 4.20 that the other lacks; x on the 2 Hz free-rod sine agrees to
    17 um, the rounding of Eq 4.8's corner at epsilon here (a swapped alpha or a missing
    atmospheric term would be kPa and mm). The small-opening discharge holds the command on
    a table node (5.4 V), where the tables must be read at their values: the corners rounded
    about the nodes read B exhaust's a there as 0.21009 and settled 213 Pa off (MAE 169 Pa)."""
    from kneeid.diagnose import simulate_whole
    from kneeid.protocols import diagnosis_protocols
    from kneeid.recording import Recording, Test

    ir = _independent_rig()
    proto = {p.test_id: p for p in diagnosis_protocols()}[test_id]
    data = ir.simulate(proto, rate_hz=200.0)
    attrs = {"kind": proto.kind, "configuration": proto.configuration, "channel": proto.channel,
             "signal": proto.signal, "sample_rate_hz": 200.0, "control_rate_hz": 100.0,
             "cycles": proto.cycles, "averaged": False}
    if proto.configuration == "vessel":
        attrs["vessel_volume_m3"] = 4.0e-4
    rec = Recording(tests={test_id: Test(test_id, attrs, data)}, rig="independent rig",
                    provenance="synthetic: experiments/independent_rig.py, noise-free", attrs={})
    sim = simulate_whole(circuit, rec, [test_id], log=lambda s: None)[test_id]
    mae = float(np.mean(np.abs(np.asarray(sim[signal]) - data[signal])))
    assert mae < mae_max, (test_id, signal, mae)
