"""Property-based tests (hypothesis) over the whole domain of the flow functions, the valve
interpolation and the friction model: finite values and gradients, and the physical
invariants (bounded, non-increasing in pressure ratio, zero at equal pressures, flow
reverses with the pressure difference, friction dissipates)."""

import jax
import jax.numpy as jnp
import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from kneeid.flow import FLOW_FUNCTIONS, ConstantCd, PugiCd, orifice_mass_flow
from kneeid.friction import StribeckBranch, StribeckFriction
from kneeid.gas import P_CR, PSI_CHOKED
from kneeid.valve import U_GRID, interp_c1

SETTINGS = settings(max_examples=150, deadline=None)
FLOWS = {name: cls() for name, cls in FLOW_FUNCTIONS.items()}
FLOWS["iso2013_cracking"] = FLOW_FUNCTIONS["iso2013"](cracking_pressure=2e3)

pressure = st.floats(1e4, 1.2e6)
ratio = st.floats(1e-3, 1.0)
orifice = st.tuples(st.floats(0.0, P_CR), st.floats(0.0, 1.0), st.floats(0.05, 1.0)).map(
    lambda t: (t[0], t[0] + 1e-3 + t[1] * (1.0 - t[0] - 1e-3), t[2]))  # b, a in (b, 1], beta


def _psi_and_grad(flow):
    f = lambda p_u, p_d, b, a, beta: flow.psi(p_u, p_d, b, a, beta)
    return jax.jit(f), jax.jit(jax.grad(f, argnums=(0, 1, 2, 3, 4)))


PSI = {name: _psi_and_grad(fl) for name, fl in FLOWS.items()}


@SETTINGS
@given(name=st.sampled_from(sorted(FLOWS)), p_u=pressure, r=ratio, r2=ratio, par=orifice)
def test_flow_function_bounded_monotone_with_finite_gradients(name, p_u, r, r2, par):
    psi, grad = PSI[name]
    b, a, beta = par
    lo, hi = sorted((r, r2))
    v_lo, v_hi = float(psi(p_u, lo * p_u, b, a, beta)), float(psi(p_u, hi * p_u, b, a, beta))
    assert 0.0 <= v_hi <= PSI_CHOKED * (1 + 1e-9) and 0.0 <= v_lo <= PSI_CHOKED * (1 + 1e-9)
    # Non-increasing in the pressure ratio (more back pressure never gives more flow).
    assert v_hi <= v_lo + 1e-9 * PSI_CHOKED
    g = np.asarray(grad(p_u, r * p_u, b, a, beta))
    assert np.all(np.isfinite(g)), g
    # Zero flow at equal pressures, whatever the orifice.
    assert float(psi(p_u, p_u, b, a, beta)) <= 1e-12


cd_models = st.sampled_from([ConstantCd(0.575), PugiCd()])


@SETTINGS
@given(name=st.sampled_from(sorted(FLOWS)), cd=cd_models, p1=pressure, p2=pressure, par=orifice,
       area=st.floats(0.0, 5e-5))
def test_mass_flow_reverses_with_the_pressure_difference(name, cd, p1, p2, par, area):
    b, a, beta = par
    flow = FLOWS[name]
    m12 = float(orifice_mass_flow(flow, cd, area, p1, p2, b, a, beta))
    m21 = float(orifice_mass_flow(flow, cd, area, p2, p1, b, a, beta))
    assert np.isfinite(m12)
    assert m12 == -m21 or abs(m12 + m21) <= 1e-12 * max(abs(m12), 1e-30)
    assert m12 * (p1 - p2) >= 0.0
    g = jax.grad(lambda q1, q2, A: orifice_mass_flow(flow, cd, A, q1, q2, b, a, beta), argnums=(0, 1, 2))(p1, p2, area)
    assert np.all(np.isfinite(np.asarray(g)))
    # Through the kink at equal pressures the gradient stays finite as well.
    g0 = jax.grad(lambda q1: orifice_mass_flow(flow, cd, area, q1, p1, b, a, beta))(p1)
    assert np.isfinite(float(g0))


tables = st.lists(st.floats(0.0, 1e-5), min_size=len(U_GRID), max_size=len(U_GRID)).map(np.asarray)


@SETTINGS
@given(values=tables, u=st.floats(-1.0, 11.0))
def test_valve_interpolation_stays_in_range_with_finite_bounded_slope(values, u):
    grid = jnp.asarray(U_GRID)
    y = float(interp_c1(u, grid, jnp.asarray(values)))
    slopes = np.diff(values) / np.diff(U_GRID)
    tol = 1e-15 * max(values.max(), 1e-30)
    assert values.min() - tol <= y <= values.max() + tol
    du = float(jax.grad(lambda uu: interp_c1(uu, grid, jnp.asarray(values)))(u))
    # The bend on the steeper side of a node overshoots its slope by at most 0.512 of the change.
    assert np.isfinite(du) and abs(du) <= 1.52 * np.max(np.abs(slopes), initial=0.0) * (1 + 1e-9) + 1e-18
    # A constant added to every value is added to the result: the value gradient sums to 1.
    dv = np.asarray(jax.grad(lambda vv: interp_c1(u, grid, vv))(jnp.asarray(values)))
    assert abs(dv.sum() - 1.0) < 1e-9 and np.all(np.isfinite(dv))


branch = st.builds(lambda fs, fc, cv, xs, de, ep: StribeckBranch(fs, fc, cv, xs, de, ep),
                   st.floats(1.0, 150.0), st.floats(1.0, 150.0), st.floats(0.0, 500.0), st.floats(1e-3, 0.5),
                   st.floats(0.5, 3.0), st.floats(1e-3, 0.05))


@SETTINGS
@given(pos=branch, neg=branch, v=st.floats(-2.0, 2.0))
def test_friction_dissipates_is_bounded_and_differentiable(pos, neg, v):
    fr = StribeckFriction(pos, neg)
    f = float(fr(v))
    assert np.isfinite(f)
    assert f * v >= 0.0  # friction opposes motion: it never does positive work
    br = pos if v > 0 else neg
    bound = max(float(pos.F_sf), float(pos.F_cf), float(neg.F_sf), float(neg.F_cf)) + \
        max(float(pos.C_vf), float(neg.C_vf)) * abs(v)
    assert abs(f) <= bound * (1 + 1e-9)
    assert float(fr(0.0)) == 0.0
    dv = float(jax.grad(lambda vv: fr(vv))(v))
    assert np.isfinite(dv)
    dp = jax.grad(lambda b: StribeckFriction(b, neg)(v) + StribeckFriction(pos, b)(v))(br)
    assert all(np.isfinite(float(x)) for x in jax.tree_util.tree_leaves(dp))
