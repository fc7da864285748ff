"""Orifice flow (Eq 4.10-4.19): physics invariants and gradients at the kinks."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from kneeid import (ConstantCd, ExtendedFlow, ISO1989Flow, ISO2013Flow, PugiCd, TheoreticalFlow,
                    effective_area, orifice_mass_flow, sonic_conductance)
from kneeid.gas import PSI_CHOKED, P_CR

from .conftest import central_difference

FLOWS = [TheoreticalFlow(), ISO1989Flow(), ExtendedFlow(), ISO2013Flow()]
CD = ConstantCd(0.575)


def test_psi_choked_value():
    # Eq 4.12 first branch for gamma = 1.4.
    assert PSI_CHOKED == pytest.approx(0.484178, abs=1e-6)
    assert P_CR == pytest.approx(0.5283, abs=1e-4)


@pytest.mark.parametrize("flow", FLOWS, ids=lambda f: f.name)
@pytest.mark.parametrize("p", [1.2e5, 4e5, 7e5])
def test_zero_flow_at_equal_pressures(flow, p):
    m = orifice_mass_flow(flow, CD, 3e-5, p, p, 0.4, 1.0, 0.5)
    assert float(m) == 0.0


@pytest.mark.parametrize("flow", FLOWS, ids=lambda f: f.name)
def test_zero_flow_through_closed_orifice(flow):
    m = orifice_mass_flow(flow, CD, 0.0, 7e5, 1e5, 0.4, 1.0, 0.5)
    assert float(m) == 0.0
    g = jax.grad(lambda area: orifice_mass_flow(flow, CD, area, 7e5, 1e5, 0.4, 1.0, 0.5))(0.0)
    assert np.isfinite(float(g)) and float(g) > 0.0


@pytest.mark.parametrize("flow", FLOWS, ids=lambda f: f.name)
def test_choked_flow_independent_of_downstream(flow):
    b = 0.3
    m1 = orifice_mass_flow(flow, CD, 2e-5, 7e5, 1.0e5, b, 1.0, 0.5)
    m2 = orifice_mass_flow(flow, CD, 2e-5, 7e5, 0.9 * b * 7e5 if flow.name != "theoretical" else 3.0e5, b, 1.0, 0.5)
    assert float(m1) == pytest.approx(float(m2), rel=1e-12)
    # Choked mass flow of Eq 4.13: A Cd psi_choked P_u sqrt(2/RT).
    expected = 2e-5 * 0.575 * PSI_CHOKED * 7e5 * np.sqrt(2.0 / (287.0 * 293.15))
    assert float(m1) == pytest.approx(expected, rel=1e-9)


@pytest.mark.parametrize("flow", FLOWS, ids=lambda f: f.name)
def test_flow_reverses_with_pressure_difference(flow):
    m_fwd = orifice_mass_flow(flow, CD, 2e-5, 5e5, 3e5, 0.4, 1.0, 0.5)
    m_rev = orifice_mass_flow(flow, CD, 2e-5, 3e5, 5e5, 0.4, 1.0, 0.5)
    assert float(m_fwd) > 0 and float(m_rev) == pytest.approx(-float(m_fwd), rel=1e-12)


def test_extended_equals_iso1989_when_a1_beta_half():
    r = jnp.linspace(0.0, 1.0, 2001)
    pu = 7e5
    for b in (0.1, 0.3, 0.528):
        e = ExtendedFlow().psi(pu, r * pu, b, 1.0, 0.5)
        i = ISO1989Flow().psi(pu, r * pu, b)
        np.testing.assert_allclose(e, i, rtol=0, atol=1e-13)


def test_iso2013_reduces_to_1989_without_cracking_pressure():
    r = jnp.linspace(0.0, 1.0, 501)
    e = ISO2013Flow(cracking_pressure=0.0).psi(7e5, r * 7e5, 0.3, None, 0.5)
    i = ISO1989Flow().psi(7e5, r * 7e5, 0.3)
    np.testing.assert_allclose(e, i, atol=1e-15)
    # A cracking pressure stops the flow dp_c below the upstream pressure.
    crack = ISO2013Flow(cracking_pressure=2e4)
    assert float(crack.psi(7e5, 6.85e5, 0.3, None, 0.5)) == 0.0
    assert float(crack.psi(7e5, 6.5e5, 0.3, None, 0.5)) > 0.0


def test_extended_matches_theoretical_with_b_0528():
    # Errata item 1: with the square restored, within 0.2 % of psi_choked over b <= r <= 1.
    r = jnp.linspace(P_CR, 1.0, 4001)
    pu = 7e5
    e = ExtendedFlow().psi(pu, r * pu, 0.528, 1.0, 0.5)
    t = TheoreticalFlow().psi(pu, r * pu)
    err = float(jnp.max(jnp.abs(e - t))) / PSI_CHOKED
    assert err < 2e-3
    # The unsquared ellipse printed in the thesis would be far off (about 17 %).
    s = (r - 0.528) / (1 - 0.528)
    printed = PSI_CHOKED * jnp.sqrt(jnp.clip(1 - s, 0, 1))
    assert float(jnp.max(jnp.abs(printed - t))) / PSI_CHOKED > 0.1


def test_theoretical_flow_function_eq_4_11():
    # Away from the regularised band near r = 1 the theoretical function is Eq 4.11 exactly.
    r = np.linspace(0.6, 0.99, 40)
    g = 1.4
    exact = np.sqrt(g / (g - 1) * (r ** (2 / g) - r ** ((g + 1) / g)))
    np.testing.assert_allclose(TheoreticalFlow().psi(1.0, r), exact, rtol=1e-12)


def test_cracking_ratio_stops_flow():
    f = ExtendedFlow()
    assert float(f.psi(7e5, 0.80 * 7e5, 0.2, 0.8, 0.5)) == 0.0
    assert float(f.psi(7e5, 0.95 * 7e5, 0.2, 0.8, 0.5)) == 0.0
    assert float(f.psi(7e5, 0.79 * 7e5, 0.2, 0.8, 0.5)) > 0.0


def test_pugi_cd_eq_4_14():
    cd = PugiCd()
    assert float(cd(0.0)) == pytest.approx(0.8414)
    r = 0.5
    expected = 0.8414 - 0.1001 * r + 0.8415 * r**2 - 3.9 * r**3 + 4.001 * r**4 - 1.6827 * r**5
    assert float(cd(r)) == pytest.approx(expected, rel=1e-12)


def test_sonic_conductance_round_trip_and_mass_flow_consistency():
    area, cd = 3.2e-5, 0.575
    c = sonic_conductance(area, cd)
    assert float(effective_area(c, cd)) == pytest.approx(area, rel=1e-12)
    # Eq 4.16 (q = C P_u psi_ISO, choked psi_ISO = 1) times rho_0 is Eq 4.13's choked mass flow.
    m_iso = 1.185 * float(c) * 7e5
    m_413 = float(orifice_mass_flow(ISO1989Flow(), ConstantCd(cd), area, 7e5, 1e5, 0.3))
    assert m_iso == pytest.approx(m_413, rel=1e-9)


# Gradients at the kinks: choked/subsonic boundary r = b, cracking ratio r = a, r near 1.
# (name, r, b, a, beta, finite-difference step). At the zero-flow cusps (r = a, r = 1) the
# flow is C1 but curves over the cut-off width (1e-4 in r), so central differences converge
# only as O(h / width) there and need a step far below it.
KINKS = [
    ("at b", 0.30, 0.30, 1.0, 0.5, 1e-8),
    ("just above b", 0.30 + 1e-7, 0.30, 1.0, 0.5, 1e-8),
    ("at a", 0.85, 0.30, 0.85, 0.6, 1e-11),
    ("inside band below a", 0.85 - 2e-4, 0.30, 0.85, 0.6, 1e-8),
    ("near 1", 1.0 - 1e-5, 0.30, 1.0, 0.5, 1e-10),
    ("at 1", 1.0, 0.30, 1.0, 0.5, 1e-11),
    ("subsonic", 0.6, 0.30, 1.0, 0.7, 1e-8),
]


@pytest.mark.parametrize("flow", FLOWS, ids=lambda f: f.name)
@pytest.mark.parametrize("name,r,b,a,beta,h", KINKS, ids=[k[0] for k in KINKS])
def test_flow_gradients_match_finite_differences(flow, name, r, b, a, beta, h):
    # Dimensionless: mass flow over the choked flow of the same orifice, against
    # (P_d/P_u, b, a, beta, A_eff / 1e-5 m^2). The gradient must be finite everywhere and agree
    # with central differences to 1e-3 of the gradient's scale (the largest magnitude over
    # the parameters at a generic subsonic point), or 1e-3 relative.
    pu = 7e5
    m_ref = float(orifice_mass_flow(flow, CD, 1e-5, pu, 1e5, 0.3, 1.0, 0.5))

    def m(theta):
        rr, bb, aa, be, area = theta
        return orifice_mass_flow(flow, CD, area * 1e-5, pu, rr * pu, bb, aa, be) / m_ref

    theta = jnp.array([r, b, a, beta, 2.0])
    g = np.asarray(jax.grad(m)(theta))
    assert np.all(np.isfinite(g))
    g_scale = np.max(np.abs(np.asarray(jax.grad(m)(jnp.array([0.6, 0.3, 1.0, 0.7, 2.0])))))
    for i in range(5):
        e = jnp.zeros(5).at[i].set(1.0)
        if i == 2 and a >= 1.0:
            # a = 1 is the parameter's upper bound: the gradient is the one-sided derivative
            # from inside (what a projected optimiser needs), so compare with a backward
            # difference.
            fd = float((m(theta) - m(theta - h * e)) / h)
        else:
            fd = float(central_difference(lambda s: m(theta + s * e), 0.0, h))
        assert abs(g[i] - fd) <= 1e-3 * max(abs(fd), g_scale), (name, i, g[i], fd)


@pytest.mark.parametrize("flow", FLOWS, ids=lambda f: f.name)
def test_knots_computed_once_give_the_same_flow_and_gradients(flow):
    """A simulation computes the flow function's table-only constants (knots) once per held
    command; the flow and its gradients in the table parameters and pressures must be those
    computed at each call, across the choked, subsonic, laminar-band and cut-off regions (a
    broken knot moves the laminar band, where r is within 1e-3 of a)."""
    b, a, beta = 0.31, 0.985, 0.42
    ratios = np.array([0.2, 0.31, 0.6, 0.9, 0.9842, 0.9845, 0.9849, 0.99, 0.9993, 0.99995, 1.0])
    p_u = 6e5

    def m(params, r, knots):
        area, bb, aa, bt = params
        if knots == "once":
            kn = flow.knots(bb, aa, bt)
            return orifice_mass_flow(flow, CD, area, p_u, r * p_u, bb, aa, bt, knots=kn)
        return orifice_mass_flow(flow, CD, area, p_u, r * p_u, bb, aa, bt)

    params = (jnp.asarray(2e-5), jnp.asarray(b), jnp.asarray(a), jnp.asarray(beta))
    for r in ratios:
        each, once = m(params, r, "each"), m(params, r, "once")
        np.testing.assert_allclose(float(once), float(each), rtol=1e-14, atol=1e-20)
        g_each = jax.grad(m, argnums=(0, 1))(params, jnp.asarray(r), "each")
        g_once = jax.grad(m, argnums=(0, 1))(params, jnp.asarray(r), "once")
        for ge, go in zip(jax.tree_util.tree_leaves(g_each), jax.tree_util.tree_leaves(g_once)):
            np.testing.assert_allclose(float(go), float(ge), rtol=1e-12, atol=1e-22)
    assert flow.knots(b, a, beta).shape == ((0,) if flow.name == "theoretical" else (4,))
