"""Identification: parametrisation, recovery of perturbed parameters on virtual-rig data,
checkpoint and resume."""

import dataclasses
import sys

import equinox as eqx
import jax.numpy as jnp
import numpy as np
import pytest

from kneeid import thesis_circuit
from kneeid.fit import Parametrisation, fit, noise_level
from kneeid.gas import P_CR
from kneeid.protocols import Protocol
from kneeid.rig import VirtualRig


def test_parametrisation_trains_only_the_table_columns_the_flow_function_reads():
    """Table 4.2: the theoretical function reads A_eff, ISO 6358 A_eff and b, the extended one
    all four columns; a column the model never reads is not one of its parameters."""
    groups = ("valve.A_eff", "valve.b", "valve.a", "valve.beta", "friction")
    cols = lambda flow: {n.split("[")[0].rsplit(".", 1)[1] for n in Parametrisation(thesis_circuit(flow), groups).names()
                         if n.startswith("valve.")}
    assert cols("theoretical") == {"A_eff"}
    assert cols("iso1989") == {"A_eff", "b"}
    assert cols("iso2013") == {"A_eff", "b", "beta"}
    assert cols("extended") == {"A_eff", "b", "a", "beta"}
    assert Parametrisation(thesis_circuit("iso1989"), groups).groups == ("valve.A_eff", "valve.b", "friction")


def test_parametrisation_round_trip_and_bounds(circuit):
    p = Parametrisation(circuit, ("valve.A_eff", "valve.b", "valve.a", "valve.beta", "valve.cd", "valve.u_neutral",
                                  "cylinder.dead_volumes", "friction", "vessel.dead_volume"))
    th = p.pack(circuit)
    assert len(th) == len(p.names())
    back = p.unpack(th, circuit)
    np.testing.assert_allclose(back.valve.A_inlet.A_eff, circuit.valve.A_inlet.A_eff, rtol=1e-12)
    np.testing.assert_allclose(float(back.friction.positive.F_sf), 21.065, rtol=1e-12)
    # Closed entries stay exactly zero whatever theta does; bounds hold at extreme theta.
    wild = p.unpack(th + 50.0, circuit)
    assert np.all(np.asarray(wild.valve.A_inlet.A_eff)[np.asarray(circuit.valve.A_inlet.A_eff) == 0] == 0)
    for name in ("b",):
        assert np.all(np.asarray(getattr(wild.valve.A_inlet, name)) <= P_CR + 1e-12)
    low = p.unpack(th - 50.0, circuit)
    assert np.all(np.asarray(low.valve.A_exhaust.a)[np.asarray(circuit.valve.A_exhaust.A_eff) > 0] >= 1e5 / 7e5 - 1e-12)
    assert 0 < float(wild.valve.cd.value) <= 1
    # Friction parameters are boxed to their physical limits (a "log" leaf: a box on theta).
    lo, hi = p.bounds()
    i = p.names().index("friction.positive.delta")
    assert np.exp([lo[i], hi[i]]) == pytest.approx([0.25, 4.0], rel=1e-12)
    assert np.isinf(hi[p.names().index("valve.A_inlet.A_eff[30]")])
    far = eqx.tree_at(lambda c: c.friction.negative.xdot_s, circuit, jnp.asarray(50.0))
    assert float(p.unpack(p.pack(far), circuit).friction.negative.xdot_s) == pytest.approx(1.0, rel=1e-12)


def test_noise_level_estimate(rng):
    t = np.linspace(0, 1, 5000)
    y = 1e5 * np.sin(2 * np.pi * t) + 300.0 * rng.standard_normal(len(t))
    assert noise_level(y) == pytest.approx(300.0, rel=0.08)


def test_initial_velocity_of_an_accelerating_window(rng):
    # Position samples of a piston accelerating at 6 m/s^2 from 0.1 m/s, 200 Hz, 5 um noise:
    # the parabola's first-sample derivative is unbiased where a line's slope is 0.15 m/s off.
    fit = sys.modules["kneeid.fit"]
    t = np.arange(11) * 0.005
    x = 0.1 * t + 3.0 * t**2
    v0, extra = fit._initial_velocity(t, x)
    assert v0 == pytest.approx(0.1, abs=1e-9)
    assert extra == pytest.approx(6.0 * 0.025, rel=1e-6)       # a times half the span
    # A violent start (the velocity rises 0 -> 0.7 m/s in 15 ms, then falls): no parabola
    # follows it, and the uncertainty says so.
    jolt = np.cumsum(0.005 * np.array([0.0, 0.2, 0.5, 0.7, 0.75, 0.73, 0.66, 0.6, 0.55, 0.52, 0.5]))
    assert fit._initial_velocity(t, jolt)[1] > 0.3
    sd = fit._state_prior_sd("cylinder_free", {"x": 5e-6, "p_A": 100.0, "p_B": 100.0}, 0.005)[3] / 3.0
    est = [fit._initial_velocity(t, x + 5e-6 * rng.standard_normal(11))[0] for _ in range(2000)]
    assert np.std(est) == pytest.approx(sd, rel=0.1)          # the prior's noise term is the estimate's


def test_huber_loss_and_weights():
    fit = sys.modules["kneeid.fit"]
    r = np.array([0.0, 1.0, -3.0, 6.0, -30.0])
    np.testing.assert_allclose(fit._huber_rho(r, 3.0), [0.0, 0.5, 4.5, 13.5, 85.5])
    np.testing.assert_allclose(fit._huber_weight(r, 3.0), [1.0, 1.0, 1.0, 0.5, 0.1])
    np.testing.assert_allclose(fit._huber_rho(r, None), 0.5 * r**2)
    # IRLS: the weighted gradient w r is Huber's psi(r) = clip(r, -c, c).
    np.testing.assert_allclose(fit._huber_weight(r, 3.0) * r, np.clip(r, -3.0, 3.0))


def test_lm_stops_on_a_trusted_tiny_decrease_but_not_on_a_rise_of_the_plain_loss():
    stop = sys.modules["kneeid.fit"]._stop_after_step
    ftol = 1e-4
    # A decrease of 0.1 on 2 757 (below ftol) with a trusted model: converged.
    assert stop([2757.4, 2757.3], 0.9, 1e-3, False, 0, ftol) == (True, 1)
    # The same decrease after a heavily damped step, or an untrusted model: one stall.
    assert stop([2757.4, 2757.3], 0.9, 3.0, False, 0, ftol) == (False, 1)
    assert stop([2757.4, 2757.3], 0.2, 1e-3, False, 0, ftol) == (False, 1)
    # A rise of the plain loss (1 907.0 -> 1 916.9) with rho > 0.5 is a stall, not convergence.
    assert stop([1907.0, 1916.9], 0.9, 3e-4, False, 0, ftol) == (False, 1)
    # Three stalls in a row stop the run; a real decrease resets the count.
    assert stop([1907.0, 1916.9], 0.9, 3e-4, False, 2, ftol) == (True, 3)
    assert stop([1916.9, 1800.0], 0.9, 3e-4, False, 2, ftol) == (False, 0)
    # A step below xtol stops whatever the loss did.
    assert stop([1907.0, 1916.9], 0.9, 3e-4, True, 0, ftol)[0]


def _vessel_protocols():
    sq = lambda lo, hi, duty: {"type": "square", "amplitude": (hi - lo) / 2, "offset": (hi + lo) / 2,
                               "frequency": 0.5, "duty": duty}
    return [Protocol("A_charge_7p0", "orifice_charge", "vessel", sq(0.0, 7.0, 0.5), 2.0, "A", (1e5, 1e5, 0.0)),
            Protocol("A_discharge_3p0", "orifice_discharge", "vessel", sq(3.0, 10.0, 0.5), 2.0, "A", (1e5, 1e5, 0.0))]


@pytest.fixture(scope="module")
def vessel_rec():
    return VirtualRig(seed=11).record(_vessel_protocols())


def test_joint_fit_recovers_perturbed_orifice_areas(vessel_rec, tmp_path):
    truth = thesis_circuit()
    start = truth
    factors = {"A_inlet": 0.65, "A_exhaust": 1.4}
    for path, f in factors.items():
        a = np.asarray(getattr(truth.valve, path).A_eff)
        start = eqx.tree_at(lambda c, p=path: getattr(c.valve, p).A_eff, start, jnp.asarray(a * f))
    res = fit(start, vessel_rec, list(vessel_rec.tests), ("valve.A_eff",), max_steps=15,
              checkpoint=tmp_path / "ck.npz", log=lambda s: None)
    assert res.loss_history[-1] < 0.05 * res.loss_history[0]
    for path, idx in (("A_inlet", 35), ("A_exhaust", 15), ("A_exhaust", 0), ("A_inlet", 50)):
        got = float(getattr(res.circuit.valve, path).A_eff[idx])
        want = float(getattr(truth.valve, path).A_eff[idx])
        assert got == pytest.approx(want, rel=0.03), (path, idx)
    # Entries no test visits are reported as undetermined; the smoothness prior carries the
    # correction found at the visited neighbours (35 and 50, both x 1/0.65 here) into them, so
    # the uniformly scaled start table comes back to the truth there too.
    assert any("A_inlet.A_eff[45]" in n for n in res.undetermined)
    d = {k: np.log(float(res.circuit.valve.A_inlet.A_eff[k]) / float(start.valve.A_inlet.A_eff[k])) for k in (35, 45, 50)}
    assert d[45] == pytest.approx(d[35] + (10 / 15) * (d[50] - d[35]), abs=2e-3)
    assert float(res.circuit.valve.A_inlet.A_eff[45]) == pytest.approx(float(truth.valve.A_inlet.A_eff[45]), rel=0.03)
    assert (tmp_path / "ck.npz").exists()


def test_a_fit_far_from_the_noise_goes_on_past_max_steps(vessel_rec):
    """extend_above: where max_steps leaves the loss far above the noise (2 L / n over the
    threshold), the fit goes on, max_steps at a time, to convergence or below the threshold,
    along the same path; without it it stops at max_steps."""
    truth = thesis_circuit()
    start = truth
    for path, f in {"A_inlet": 0.65, "A_exhaust": 1.4}.items():
        start = eqx.tree_at(lambda c, p=path: getattr(c.valve, p).A_eff, start,
                            getattr(truth.valve, path).A_eff * f)
    tests = list(vessel_rec.tests)
    short = fit(start, vessel_rec, tests, ("valve.A_eff",), max_steps=2, log=lambda s: None)
    lines = []
    longer = fit(start, vessel_rec, tests, ("valve.A_eff",), max_steps=2, log=lines.append, extend_above=1.5,
                 extend_factor=5)
    n = next(int(s.split(" residuals")[0].split()[-1]) for s in lines if s.startswith("fit:"))
    assert short.iterations == 2 and 2 * short.loss_history[-1] / n > 1.5
    assert any("going on to 4" in s for s in lines)
    assert 2 < longer.iterations <= 10
    assert longer.converged or 2 * longer.loss_history[-1] / n <= 1.5
    assert 2 * longer.loss_history[-1] / n < 0.1 * (2 * short.loss_history[-1] / n)
    np.testing.assert_allclose(longer.loss_history[:3], short.loss_history, rtol=1e-12)


def test_table_prior_on_the_tables_interpolates_unvisited_entries_from_their_neighbours(vessel_rec):
    # A start of unknown quality: A_inlet scattered entry by entry. With the prior on the
    # table itself ("table"), an entry no test visits is the log-linear interpolation of its
    # fitted neighbours; with the prior on the correction ("start") it keeps the start's scatter.
    truth = thesis_circuit()
    a = np.asarray(truth.valve.A_inlet.A_eff)
    scatter = np.random.default_rng(3).uniform(0.6, 1.4, a.shape)
    start = eqx.tree_at(lambda c: c.valve.A_inlet.A_eff, truth, jnp.asarray(a * scatter))
    got = {}
    for mode in ("table", "start"):
        res = fit(start, vessel_rec, list(vessel_rec.tests), ("valve.A_eff",), max_steps=8, log=lambda s: None,
                  table_prior=mode)
        A = np.asarray(res.circuit.valve.A_inlet.A_eff)
        assert A[35] == pytest.approx(a[35], rel=0.03) and A[50] == pytest.approx(a[50], rel=0.03), mode
        got[mode] = A
    lg = {k: np.log(got["table"][k]) for k in (35, 45, 50)}
    assert lg[45] == pytest.approx(lg[35] + (10 / 15) * (lg[50] - lg[35]), abs=2e-3)
    lg0 = {k: np.log(got["start"][k] / (a[k] * scatter[k])) for k in (35, 45, 50)}  # the correction, instead
    assert lg0[45] == pytest.approx(lg0[35] + (10 / 15) * (lg0[50] - lg0[35]), abs=2e-3)
    assert abs(np.log(got["table"][45] / got["start"][45])) > 0.05


def test_fit_resumes_from_checkpoint(vessel_rec, tmp_path):
    start = eqx.tree_at(lambda c: c.valve.A_inlet.A_eff, thesis_circuit(),
                        thesis_circuit().valve.A_inlet.A_eff * 0.8)
    ck = tmp_path / "ck.npz"
    once = fit(start, vessel_rec, list(vessel_rec.tests), ("valve.A_eff",), max_steps=4, log=lambda s: None)
    fit(start, vessel_rec, list(vessel_rec.tests), ("valve.A_eff",), max_steps=2, checkpoint=ck, log=lambda s: None)
    lines = []
    resumed = fit(start, vessel_rec, list(vessel_rec.tests), ("valve.A_eff",), max_steps=4, checkpoint=ck,
                  log=lines.append)
    assert any("resumed" in s for s in lines)
    np.testing.assert_allclose(resumed.theta, once.theta, rtol=1e-9, atol=1e-12)


def test_friction_levels_fit_on_real_seal_recording():
    from kneeid.fit import metrics, simulate_tests
    from kneeid.importers import import_zillen

    from .conftest import REAL_DATA

    f = REAL_DATA / "O-ring_5bar.csv"
    if not f.exists():
        pytest.skip("../shared/real-data not present")
    rec = import_zillen([f])
    tid = list(rec.tests)[0]
    base = thesis_circuit()
    before = metrics(rec, simulate_tests(base, rec, [tid]))[tid]["F"]["rmse"]
    res = fit(base, rec, [tid], ("friction.levels",), max_steps=15, log=lambda s: None)
    after = metrics(rec, simulate_tests(res.circuit, rec, [tid]))[tid]["F"]["rmse"]
    assert after < 0.3 * before and after < 3.0
    # Compression (v < 0) costs more force than extension on this rig at 5 bar.
    assert float(res.circuit.friction.negative.F_cf + res.circuit.friction.negative.F_sf) > \
        float(res.circuit.friction.positive.F_cf + res.circuit.friction.positive.F_sf)


def test_stribeck_fit_on_a_narrow_band_of_speeds_stays_within_physical_limits():
    """The real PK seal recording at 1 bar moves at a narrow band of speeds; unbounded, the
    full Stribeck fit ran xdot_s and delta off to infinity (NaN Jacobians, every window lost)."""
    from kneeid.fit import FRICTION_BOUNDS, metrics, simulate_tests
    from kneeid.importers import import_zillen

    from .conftest import REAL_DATA

    f = REAL_DATA / "PK_1bar.csv"
    if not f.exists():
        pytest.skip("../shared/real-data not present")
    rec = import_zillen([f])
    tid = list(rec.tests)[0]
    base = thesis_circuit()
    before = metrics(rec, simulate_tests(base, rec, [tid]))[tid]["F"]["rmse"]
    res = fit(base, rec, [tid], ("friction",), max_steps=12, log=lambda s: None)
    assert not res.failures
    for d in ("positive", "negative"):
        for k, (lo, hi) in FRICTION_BOUNDS.items():
            assert lo * (1 - 1e-9) <= float(getattr(getattr(res.circuit.friction, d), k)) <= hi * (1 + 1e-9), (d, k)
    after = metrics(rec, simulate_tests(res.circuit, rec, [tid]))[tid]["F"]["rmse"]
    assert np.isfinite(after) and after < 0.3 * before


def test_a_failing_solve_is_reported_by_name_and_the_fit_goes_on(vessel_rec):
    import dataclasses

    from kneeid.circuit import SolverSettings

    good = vessel_rec.tests["A_charge_7p0"]
    data = {k: v.copy() for k, v in good.data.items()}
    data["p_supply"][len(data["t"]) // 2:] = np.nan  # the vector field turns NaN half way
    broken = dataclasses.replace(good, test_id="A_charge_broken", data=data)
    rec = dataclasses.replace(vessel_rec, tests={**vessel_rec.tests, "A_charge_broken": broken})
    truth = thesis_circuit()
    start = eqx.tree_at(lambda c: c.valve.A_inlet.A_eff, truth, truth.valve.A_inlet.A_eff * 0.7)
    lines = []
    res = fit(start, rec, list(rec.tests), ("valve.A_eff",), max_steps=8, log=lines.append,
              settings=SolverSettings(max_steps=4000))
    assert [f["test"] for f in res.failures] == ["A_charge_broken"]
    assert "steps" in res.failures[0]["solver"] or "non-finite" in res.failures[0]["solver"]
    assert any("A_charge_broken" in s and "left out" in s for s in lines)
    assert np.isfinite(res.loss_history[-1]) and res.loss_history[-1] < 0.05 * res.loss_history[0]
    got = float(res.circuit.valve.A_inlet.A_eff[35])
    assert got == pytest.approx(float(truth.valve.A_inlet.A_eff[35]), rel=0.03)


def test_table_entries_restrict_the_trained_entries_of_a_table():
    fit_mod = sys.modules["kneeid.fit"]
    c = thesis_circuit()
    n = len(c.valve.u_grid)
    only = np.zeros(n, bool)
    only[[22, 27]] = True
    entries = {"valve.A_exhaust.a": only, "valve.A_inlet.a": np.zeros(n, bool)}
    param = fit_mod.Parametrisation(c, ("valve.a",), entries)
    names = param.names()
    open_ex = np.asarray(c.valve.A_exhaust.A_eff) > 0
    assert [nm for nm in names if nm.startswith("valve.A_exhaust.a")] == \
        [f"valve.A_exhaust.a[{k}]" for k in (22, 27) if open_ex[k]]
    assert not any(nm.startswith("valve.A_inlet.a") for nm in names)  # an empty restriction drops the leaf
    assert any(nm.startswith("valve.B_inlet.a") for nm in names)      # unrestricted tables keep all open entries
    th = np.asarray(param.pack(c)).copy()
    th[0] += 0.5  # the first trained entry moves (a in units of 0.1), nothing else does
    moved = param.unpack(jnp.asarray(th), c)
    k = int(names[0].split("[")[1].rstrip("]"))
    leaf = names[0].split("[")[0].split(".")[1]
    before, after = np.asarray(getattr(c.valve, leaf).a), np.asarray(getattr(moved.valve, leaf).a)
    assert after[k] == pytest.approx(min(before[k] + 0.05, 1.0), abs=1e-12)
    assert np.all(np.delete(after, k) == np.delete(before, k))


def test_initial_tables_keep_a_good_start_and_replace_a_far_one():
    """Per path, the start's tables or the classic per-test ones, by the path's own tests."""
    from pathlib import Path

    from kneeid.fit import initial_tables, perturb
    from kneeid.recording import read_recording

    rec = read_recording(Path(__file__).resolve().parents[1] / "data" / "default.h5")
    ids = ["orifice_A_charge_6p0", "orifice_A_charge_7p0", "orifice_B_discharge_6p0", "orifice_B_discharge_7p0"]
    truth = thesis_circuit()
    kept, rep = initial_tables(truth, rec, ids, log=lambda s: None)
    assert set(rep) == {"A_inlet", "B_exhaust"} and all(r["choice"] == "start" for r in rep.values())
    assert np.array_equal(np.asarray(kept.valve.A_inlet.A_eff), np.asarray(truth.valve.A_inlet.A_eff))
    far = perturb(truth, 1)
    new, rep = initial_tables(far, rec, ids, log=lambda s: None)
    assert rep["A_inlet"]["choice"] == "classic"
    assert rep["A_inlet"]["mae_sum_classic_Pa"] < 0.8 * rep["A_inlet"]["mae_sum_start_Pa"]  # measured 0.57
    k = 30  # 6.0 V: a tested node; the classic estimate is near the truth there
    assert float(new.valve.A_inlet.A_eff[k]) == pytest.approx(float(truth.valve.A_inlet.A_eff[k]), rel=0.03)
    # Paths without tests of their own are left alone.
    assert np.array_equal(np.asarray(new.valve.A_exhaust.A_eff), np.asarray(far.valve.A_exhaust.A_eff))


def test_estimated_initial_states_keep_a_free_rod_simulation_at_the_noise_floor(monkeypatch):
    """The first recorded sample carries sensor noise into the state; on a free rod the
    position is an integrator and keeps that error for the whole test. Estimated from the first
    0.5 s, the whole-test simulation of the true model comes down to the noise floor."""
    from kneeid import rig as rig_mod
    from kneeid.batch import measured
    from kneeid.protocols import dynamic_protocols

    fit_mod = sys.modules["kneeid.fit"]
    for kind in ("pressure", "x", "F"):  # the true circuit below has no sensor offsets
        monkeypatch.setitem(rig_mod.SENSORS, kind, dict(rig_mod.SENSORS[kind], offset=0.0))
    protos = [dataclasses.replace(p, duration=2.5) for p in dynamic_protocols() if p.test_id == "free_rod_sine_2Hz"]
    rec = VirtualRig(seed=5).record(protos, output_rate_hz=200.0)
    truth, tid = thesis_circuit(), "free_rod_sine_2Hz"
    init = fit_mod.estimate_initial_states(truth, rec, [tid])
    first = fit_mod.metrics(rec, fit_mod.simulate_tests(truth, rec, [tid]))[tid]
    est = fit_mod.metrics(rec, fit_mod.simulate_tests(truth, rec, [tid], initial_states=init))[tid]
    y = measured(rec.tests[tid])
    ratio = {k: est[k]["mae"] / (np.sqrt(2 / np.pi) * noise_level(y[k])) for k in y}
    ratio_first = {k: first[k]["mae"] / (np.sqrt(2 / np.pi) * noise_level(y[k])) for k in y}
    assert ratio["x"] < 1.3, (ratio, ratio_first)
    assert ratio_first["x"] > 1.5 * ratio["x"], (ratio, ratio_first)
    for k in ("p_A", "p_B"):
        assert ratio[k] < 1.3 and ratio[k] <= 1.05 * ratio_first[k], (ratio, ratio_first)
    assert init[tid].shape == (4,) and np.all(np.isfinite(init[tid]))


def test_perturbed_start_scales_open_entries_and_keeps_the_closed_convention():
    from kneeid.fit import perturb
    from kneeid.valve import PATHS

    truth = thesis_circuit()
    far, again = perturb(truth, 1), perturb(truth, 1)
    moved = 0
    for p in PATHS:
        t, f = getattr(truth.valve, p), getattr(far.valve, p)
        open_ = np.asarray(t.A_eff) > 0
        ratio = np.asarray(f.A_eff)[open_] / np.asarray(t.A_eff)[open_]
        assert np.all((ratio >= 0.5) & (ratio <= 1.5)) and np.std(ratio) > 0.1
        for k in ("A_eff", "b", "a", "beta"):
            # Closed entries hold the convention of no orifice (b = P_cr, a = 1, beta = 0.5), which
            # the interpolation towards the first open entry uses: not a parameter to perturb.
            assert np.array_equal(np.asarray(getattr(f, k))[~open_], np.asarray(getattr(t, k))[~open_]), (p, k)
            moved += int(np.sum(np.asarray(getattr(f, k))[open_] != np.asarray(getattr(t, k))[open_]))
        assert np.array_equal(np.asarray(f.b), np.asarray(getattr(again.valve, p).b))
    assert moved > 0.8 * 4 * sum(int(np.sum(np.asarray(getattr(truth.valve, p).A_eff) > 0)) for p in PATHS)


def test_windows_chunked_by_cost_give_the_same_loss_and_normal_equations():
    """chunk_windows regroups windows into equal-shape chunks of similar solver cost (the last
    padded with empty-mask copies); the fit's loss, gradient and J^T J must not change."""
    from kneeid.protocols import dynamic_protocols

    fit_mod = sys.modules["kneeid.fit"]
    protos = [dataclasses.replace(p, duration=3.0) for p in dynamic_protocols() if p.test_id == "free_rod_sine_2Hz"]
    rec = VirtualRig(seed=8).record(protos, output_rate_hz=200.0)
    ids = list(rec.tests)
    truth = thesis_circuit()
    param = fit_mod.Parametrisation(truth, ("friction", "cylinder.dead_volumes"))
    batches = fit_mod.make_windows(rec, ids, 0.25)
    n_windows = sum(len(b.window_ids) for b in batches)
    chunked = fit_mod.chunk_windows(batches, truth, fit_mod.FIT_SETTINGS, size=4)
    assert n_windows > 8 and len(chunked) == -(-n_windows // 4)
    assert len({(b.configuration, b.mask.shape) for b in chunked}) == 1
    real = [w for b in chunked for w, r in zip(b.window_ids, b.real) if r]
    assert sorted(real) == sorted(w for b in batches for w in b.window_ids)
    for b in chunked:
        assert not b.mask[~b.real].any()
    # sorted by cost: each chunk's windows take no fewer steps than the previous chunk's
    sim = fit_mod._batched_simulator("cylinder_free", fit_mod.FIT_SETTINGS)
    steps = [np.asarray(sim(truth, b.inputs).num_steps)[b.real] for b in chunked]
    assert all(a.max() <= b.min() for a, b in zip(steps[:-1], steps[1:]))
    sig = fit_mod._sigmas(rec, ids)
    theta = jnp.asarray(param.pack(truth)) * 1.02  # off the optimum: a gradient to compare
    out = []
    for bs in (batches, chunked):
        lm = fit_mod.SparseLM(param, truth, bs, sig, fit_mod.FIT_SETTINGS)
        assert lm.L == 4 * n_windows  # no window state for the padding
        full = jnp.concatenate([theta, jnp.zeros(lm.L)])
        f, A, g = lm.normal_equations(full)
        # the same window-state names in another order: compare by name
        names = param.names() + lm.local_names
        perm = np.argsort(names)
        out.append((f, lm.loss(full), A[np.ix_(perm, perm)], g[perm]))
    (f1, l1, A1, g1), (f2, l2, A2, g2) = out
    assert f2 == pytest.approx(f1, rel=1e-9) and l2 == pytest.approx(l1, rel=1e-9)
    np.testing.assert_allclose(g2, g1, rtol=1e-7, atol=1e-9 * np.abs(g1).max())
    np.testing.assert_allclose(A2, A1, rtol=1e-7, atol=1e-9 * np.abs(A1).max())


@pytest.mark.parametrize("configuration,channel", [("vessel", 0), ("vessel", 1), ("cylinder_fixed", 0)])
def test_relevant_entries_hold_every_nonzero_column_of_a_tests_jacobian(configuration, channel):
    """Parametrisation.relevant leaves out the entries a test cannot inform (a vessel test's
    other channel, the offsets and delays of signals its configuration does not report): the
    fits then carry no column for them. Every column left out must be zero in the full
    Jacobian of the test's signals, and leaving out must not be vacuous."""
    import jax

    from kneeid.circuit import SIGNALS, SolverSettings, make_inputs
    from kneeid.effects import SensorOffsets, make_effect
    from kneeid.gas import P_ATM

    c = eqx.tree_at(lambda c: c.effects, thesis_circuit(), (SensorOffsets(), make_effect("sensor_delay")))
    param = Parametrisation(c, ("valve.A_eff", "valve.b", "effects", "cylinder.dead_volumes", "vessel.dead_volume"))
    t = np.arange(0.0, 0.3, 1e-3)
    th = np.arange(0.0, 0.3, 1e-2)
    # Both flow directions of each port, midway between table nodes (0.2 V apart), where no
    # weak tie (below min_weight) is left out by design.
    u = np.where(th < 0.15, 6.5, 3.5)
    inputs = make_inputs(t, u, th, np.full(t.shape, 7e5), channel=channel, volume=4e-4,
                         initial=[3e5, 3e5, 0.0] if configuration == "cylinder_fixed" else [3e5, P_ATM, 0.0])
    settings = SolverSettings(adjoint="forward")
    theta = param.pack(c)

    def signals(th_):
        sim = param.unpack(th_, c).simulate(configuration, inputs, settings)
        return jnp.concatenate([sim.signals[k] for k in SIGNALS[configuration]])

    J = np.asarray(jax.jacfwd(signals)(theta))
    assert np.all(np.isfinite(J))
    rel = param.relevant(configuration, u, float(c.valve.u_neutral) - 5.0, channel=channel)
    names = np.asarray(param.names())
    out = np.setdiff1d(np.arange(len(names)), rel)
    scale = np.abs(J).max(axis=0)
    assert np.all(scale[out] == 0.0), names[out][scale[out] != 0.0]
    # What was left out would have been carried before: the other channel's table entries at
    # these commands, the other signals' offsets and delays.
    everything = param.relevant(configuration, u, float(c.valve.u_neutral) - 5.0)
    dropped = set(names[np.setdiff1d(everything, rel)])
    if configuration == "vessel":
        other = "B" if channel == 0 else "A"
        assert any(n.startswith(f"valve.{other}_") for n in dropped)
        assert {"effects.sensor_offsets.o_p_A", "effects.sensor_delay.delay_s[3]"} <= set(names[out])
    # Each signal's own offset and delay are informed.
    for k in SIGNALS[configuration]:
        assert scale[list(names).index(f"effects.sensor_offsets.o_{k}")] > 0.0
    assert scale[list(names).index("effects.sensor_offsets.o_p_supply")] > 0.0


def test_the_stroke_is_identified_where_the_piston_rests_on_its_end_stops():
    """A rig whose stroke is 0.6 mm longer than Table I.1's (a catalogue tolerance; or stops
    harder than the model's): x sits off by 0.3 mm at each stop, 80 noise levels, which the x
    sensor's offset cannot take up at both ends. Fitted with the offsets, the stroke comes back
    to within 5 um and x to its noise."""
    from kneeid.batch import measured
    from kneeid.effects import SensorOffsets
    from kneeid.protocols import friction_protocols

    fit_mod = sys.modules["kneeid.fit"]
    truth = eqx.tree_at(lambda c: c.cylinder.stroke, thesis_circuit(), jnp.asarray(0.1606))
    protos = [dataclasses.replace(p, duration=4.0) for p in friction_protocols() if p.test_id == "friction_15"]
    rec = VirtualRig(seed=8, circuit=truth).record(protos, output_rate_hz=200.0)
    start = eqx.tree_at(lambda c: c.effects, thesis_circuit(), (SensorOffsets(),))
    tid = "friction_15"

    def mae(c):
        init = fit_mod.estimate_initial_states(c, rec, [tid], log=lambda s: None)
        return fit_mod.metrics(rec, fit_mod.simulate_tests(c, rec, [tid], initial_states=init))[tid]["x"]["mae"]

    before = mae(start)
    res = fit(start, rec, [tid], ("cylinder.stroke", "effects"), max_steps=10, log=lambda s: None)
    after = mae(res.circuit)
    floor = np.sqrt(2 / np.pi) * noise_level(measured(rec.tests[tid])["x"])
    assert float(res.circuit.cylinder.stroke) == pytest.approx(0.1606, abs=5e-6)
    assert before > 20 * floor and after < 1.3 * floor, (before / floor, after / floor)
    assert "cylinder.stroke" in res.names
