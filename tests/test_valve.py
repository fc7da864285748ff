"""Valve lookup tables (appendix I), interpolation and the geometric model (appendix G)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from kneeid import geometric_valve, thesis_valve
from kneeid.valve import THESIS_TABLES


@pytest.mark.parametrize("flow,cd", sorted(THESIS_TABLES) + [("iso2013", "constant")])
def test_every_thesis_variant_loads(flow, cd):
    v = thesis_valve(flow, cd)
    for name, table in v.tables().items():
        assert table.A_eff.shape == (51,), name
        assert np.all(np.asarray(table.A_eff) >= 0)


def test_extended_constant_tables_match_table_I_12_I_13():
    v = thesis_valve("extended", "constant")
    # Table I.12 (inlet): u = 8.0 V, channel A: A_eff 3.25e-5, b 0.528, a 1, beta 0.448.
    i = 40
    assert float(v.A_inlet.A_eff[i]) == 3.25e-5 and float(v.A_inlet.beta[i]) == 0.448
    # Table I.13 (exhaust): u = 0.0 V, channel A: 6.13e-5, b 0.356, a 0.988.
    assert float(v.A_exhaust.A_eff[0]) == 6.13e-5 and float(v.A_exhaust.a[0]) == 0.988
    assert float(v.cd.value) == 0.575


def test_interpolation_and_neutral_shift():
    v = thesis_valve()
    area = lambda valve, u: valve.A_inlet.at(u - (valve.u_neutral - 5.0), valve.u_grid)[0]
    mid = float(area(v, 8.1))
    assert mid == pytest.approx(0.5 * (3.25e-5 + 3.4e-5))
    shifted = jax.tree_util.tree_map(lambda x: x, v)
    shifted = eqx_set(shifted, "u_neutral", jnp.asarray(5.2))
    assert float(area(shifted, 8.3)) == pytest.approx(mid, rel=1e-12)


def eqx_set(module, name, value):
    import equinox as eqx

    return eqx.tree_at(lambda m: getattr(m, name), module, value)


def test_channel_orientation():
    # u > 5: A to supply, B to exhaust; u < 5: B to supply, A to exhaust (Table I.3).
    v = thesis_valve()
    a_in, a_ex = v.channel_flows(0, 8.0, 7e5, 3e5)
    b_in, b_ex = v.channel_flows(1, 8.0, 7e5, 3e5)
    assert float(a_in) > 0 and float(a_ex) == 0 and float(b_in) == 0 and float(b_ex) > 0
    a_in, a_ex = v.channel_flows(0, 2.0, 7e5, 3e5)
    assert float(a_in) == 0 and float(a_ex) > 0


def test_geometric_model_appendix_G():
    v = geometric_valve()
    a = np.asarray(v.A_inlet.A_eff)
    u = np.asarray(v.u_grid)
    # Closed until x_sp = w_sp - D_h/2 (u = 6.25 V), fully open (2 ports) from u = 8.75 V.
    assert np.all(a[u <= 6.2] == 0)
    assert a[u >= 8.8] == pytest.approx(2 * np.pi * 0.01**2 / 4)
    assert np.all(np.diff(a) >= 0)
    # Segments symmetric about half-open (x_sp = w_sp, u = 7.5 V) add up to the full ports.
    i, j = np.argmin(abs(u - 7.4)), np.argmin(abs(u - 7.6))
    assert a[i] + a[j] == pytest.approx(2 * np.pi * 0.01**2 / 4, rel=1e-9)
    np.testing.assert_allclose(np.asarray(v.B_inlet.A_eff), a[::-1], atol=1e-15)


def test_interp_c1_is_linear_off_nodes_exact_at_nodes_and_c2():
    from kneeid.valve import INTERP_CORNER, interp_c1

    grid = jnp.linspace(0.0, 10.0, 51)
    vals = jnp.asarray(np.random.default_rng(0).uniform(0, 1, 51))
    c = INTERP_CORNER
    u = jnp.asarray([0.1, 3.33, 7.77, 9.95, 5.0 + 1.01 * c, 5.0 - 1.01 * c])
    np.testing.assert_allclose(interp_c1(u, grid, vals), jnp.interp(u, grid, vals), rtol=1e-14)
    # The protocols' commands sit on the nodes: there the table value is read exactly.
    np.testing.assert_allclose(interp_c1(grid, grid, vals), vals, rtol=0.0, atol=1e-14)
    d = jax.vmap(jax.grad(lambda uu: interp_c1(uu, grid, vals)))
    d2 = jax.vmap(jax.grad(jax.grad(lambda uu: interp_c1(uu, grid, vals))))
    for node in (0.2, 5.0, 9.8):
        for edge in (node - c, node, node + c):  # C2: slope and curvature continuous
            lo, hi = d(jnp.asarray([edge - 1e-9, edge + 1e-9]))
            assert abs(float(lo) - float(hi)) < 1e-4
            lo, hi = d2(jnp.asarray([edge - 1e-9, edge + 1e-9]))
            assert abs(float(lo) - float(hi)) < 1e-2 * (1.0 + abs(float(lo)))
    # At a node the slope is the smaller segment slope when both have one sign, else zero.
    m = np.diff(np.asarray(vals)) / 0.2
    for k in (3, 17, 25, 40):
        want = min(m[k - 1], m[k], key=abs) if m[k - 1] * m[k] > 0 else 0.0
        assert float(d(jnp.asarray([float(grid[k])]))[0]) == pytest.approx(want, abs=1e-6)
    # A hair off a node (5.6 / 0.2 rounds to 27.999999999999996), the slope read is still m*:
    # the segment and the side bent are chosen from the same offset from the nearest node.
    for uu in (np.nextafter(5.6, 0.0), 5.6, np.nextafter(5.6, 10.0)):
        want = min(m[27], m[28], key=abs) if m[27] * m[28] > 0 else 0.0
        assert float(d(jnp.asarray([uu]))[0]) == pytest.approx(want, abs=1e-6)
    # Between a node and its corner's edge the value stays between the neighbours' values.
    fine = jnp.linspace(0.0, 10.0, 40001)
    y = np.asarray(jax.vmap(lambda uu: interp_c1(uu, grid, vals))(fine))
    lo_i = np.clip(np.floor(np.asarray(fine) / 0.2).astype(int), 0, 49)
    v = np.asarray(vals)
    assert np.all(y >= np.minimum(v[lo_i], v[lo_i + 1]) - 1e-14)
    assert np.all(y <= np.maximum(v[lo_i], v[lo_i + 1]) + 1e-14)


def test_interp_c1_rounded_is_linear_in_the_values_and_off_the_node_by_a_quarter_corner():
    """The position-dependent friction's basis: C1 hat functions, linear in the values (so its
    score at the null is that of a fixed basis), rounded about each node."""
    from kneeid.valve import interp_c1_rounded

    grid = jnp.linspace(0.0, 10.0, 51)
    vals = jnp.asarray(np.random.default_rng(0).uniform(0, 1, 51))
    c = 5e-3
    u = jnp.asarray([0.1, 3.33, 7.77, 9.95])
    np.testing.assert_allclose(interp_c1_rounded(u, grid, vals, c), jnp.interp(u, grid, vals), rtol=1e-14)
    d = jax.vmap(jax.grad(lambda uu: interp_c1_rounded(uu, grid, vals, c)))
    for node in (0.2, 5.0, 9.8):
        lo, hi = d(jnp.asarray([node - 1e-9, node + 1e-9]))
        assert abs(float(lo) - float(hi)) < 1e-5
    k = 25
    m_l = (vals[k] - vals[k - 1]) / 0.2
    m_r = (vals[k + 1] - vals[k]) / 0.2
    assert float(interp_c1_rounded(5.0, grid, vals, c)) == pytest.approx(float(vals[k] + (m_r - m_l) * c / 4), rel=1e-12)
    other = jnp.asarray(np.random.default_rng(1).uniform(0, 1, 51))
    for uu in (4.998, 5.0, 5.003):
        both = interp_c1_rounded(uu, grid, 2.0 * vals - 3.0 * other, c)
        assert float(both) == pytest.approx(float(2.0 * interp_c1_rounded(uu, grid, vals, c)
                                                  - 3.0 * interp_c1_rounded(uu, grid, other, c)), rel=1e-12)


def test_stacked_tables_and_channel_selection_match_the_single_paths():
    """``interp_c1`` reads stacked tables at one index computation; ``channel_flows`` with a
    traced channel selects that channel's tables before evaluating two flows. Both must give
    what reading each table and each path alone gives."""
    from kneeid.valve import interp_c1

    grid = jnp.linspace(0.0, 10.0, 51)
    vals = jnp.asarray(np.random.default_rng(1).uniform(0, 1, (3, 51)))
    u = jnp.asarray([0.0, 0.2 + 1e-3, 4.999, 7.77, 10.0, 11.0])
    stacked = jax.vmap(lambda uu: interp_c1(uu, grid, vals))(u)
    single = jnp.stack([jax.vmap(lambda uu, r=r: interp_c1(uu, grid, vals[r]))(u) for r in range(3)], axis=1)
    np.testing.assert_allclose(stacked, single, rtol=1e-14, atol=0.0)

    v = thesis_valve()
    p_s, p_c = 7.0e5, 3.2e5
    for uu in (2.0, 5.0, 6.4, 8.0):
        for ch, (inl, exh) in enumerate((("A_inlet", "A_exhaust"), ("B_inlet", "B_exhaust"))):
            want = (float(v.path_flow(inl, uu, p_s, p_c)), float(v.path_flow(exh, uu, p_c, 1.013e5)))
            for channel in (ch, jnp.asarray(ch)):
                got = v.channel_flows(channel, uu, p_s, p_c, 1.013e5)
                assert (float(got[0]), float(got[1])) == pytest.approx(want, rel=1e-14, abs=1e-18)
    # Nonzero somewhere, so the comparison above is not between zeros.
    assert abs(float(v.channel_flows(0, 8.0, p_s, p_c)[0])) > 1e-3
