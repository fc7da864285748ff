"""Gradient sanity: jax.grad of a loss through diffeqsolve against central finite differences.

Float64, tight solver tolerances (so that the adaptive step sequence changes the loss by far
less than the difference step does). For every group of trainable leaves a random direction
is drawn and the directional derivative <grad L, d> is compared with
(L(theta + h d) - L(theta - h d)) / 2h. The tests are built to cross the kinks: choked to
subsonic (r = b), pressure ratio near 1, the dead band and cut-off of the cracking ratio
(r = a), closed orifices, zero velocity and |v| = epsilon, and end-stop contact.
"""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from kneeid import SolverSettings, make_inputs

TIGHT = SolverSettings(rtol=1e-12, atol=1e-12, dt0=1e-6, max_steps=400_000)
#: Relative agreement required between the gradient and the central difference (step 1e-5
#: in relative parameter units; the adaptive solver's own noise on the loss is ~1e-11).
REL_TOL = 1e-3
FD_STEP = 1e-5


def schedule(segments, fs=1000.0, control=100.0):
    """Command held at 100 Hz: segments of (u in V or callable of t, duration s)."""
    t_end = sum(d for _, d in segments)
    t = np.arange(0.0, t_end, 1.0 / fs)
    th = np.arange(0.0, t_end, 1.0 / control)
    uh = np.zeros_like(th)
    start = 0.0
    for u, d in segments:
        sel = (th >= start - 1e-12) & (th < start + d - 1e-12)
        uh[sel] = u(th[sel]) if callable(u) else u
        start += d
    return t, th, uh


def check_group(circuit, loss, select, rng, abs_scale, at_upper_bound=None):
    """Directional derivative of ``loss`` along a random relative direction in the leaves
    picked by ``select`` (entries that are 0 are perturbed on ``abs_scale``; entries at
    ``at_upper_bound``, the edge of their domain such as a = 1, are held)."""
    leaves = select(circuit)
    dirs = []
    for leaf in leaves:
        leaf = np.asarray(leaf)
        scale = np.where(leaf != 0, np.abs(leaf), abs_scale)
        if at_upper_bound is not None:
            scale = np.where(leaf >= at_upper_bound, 0.0, scale)
        dirs.append(jnp.asarray(rng.standard_normal(leaf.shape) * scale))

    def along(s):
        new = [leaf + s * d for leaf, d in zip(leaves, dirs)]
        return loss(eqx.tree_at(select, circuit, new))

    d_grad = jax.jit(jax.grad(along))(0.0)
    f = jax.jit(along)
    h = FD_STEP
    d_fd = (f(h) - f(-h)) / (2 * h)
    assert np.isfinite(float(d_grad))
    assert abs(float(d_grad) - float(d_fd)) <= REL_TOL * abs(float(d_fd)) + 1e-12, (float(d_grad), float(d_fd))
    return float(d_grad), float(d_fd)


@pytest.fixture(scope="module")
def vessel_loss():
    # Channel A: charge at 8 V (choked, r = b crossing, r -> 1), hold at 5.6 V (vessel above
    # a * P_s: dead band; exhaust closed), exhaust at 0 V (choked, subsonic, stops at a).
    t, th, uh = schedule([(8.0, 0.25), (5.6, 0.1), (0.0, 0.35)])
    inp = make_inputs(t, uh, th, 7e5 + 1e4 * np.sin(2 * np.pi * 3 * t), channel=0, volume=4e-4,
                      initial=[1.0e5, 1e5, 0.0])
    w = jnp.asarray(np.random.default_rng(7).uniform(0.5, 1.5, t.shape))

    def loss(c):
        p = c.simulate("vessel", inp, TIGHT).signals["p_vessel"]
        return jnp.mean(w * (p / 1e5 - 3.0) ** 2)

    return loss


VESSEL_GROUPS = {
    "A_inlet table": (lambda c: [c.valve.A_inlet.A_eff, c.valve.A_inlet.b, c.valve.A_inlet.beta], 1e-7),
    "A_inlet cracking a": (lambda c: [c.valve.A_inlet.a], 1e-3),
    "A_exhaust table": (lambda c: [c.valve.A_exhaust.A_eff, c.valve.A_exhaust.b, c.valve.A_exhaust.a,
                                   c.valve.A_exhaust.beta], 1e-7),
    "closed A_exhaust areas at u > 5": (lambda c: [c.valve.A_exhaust.A_eff], 1e-8),
    "Cd": (lambda c: [c.valve.cd.value], 1e-2),
    "neutral command": (lambda c: [c.valve.u_neutral], 1e-2),
    "vessel dead volume": (lambda c: [c.vessel.dead_volume], 1e-5),
}


@pytest.mark.parametrize("group", sorted(VESSEL_GROUPS))
def test_vessel_gradients(circuit, vessel_loss, rng, group):
    select, scale = VESSEL_GROUPS[group]
    if group == "closed A_exhaust areas at u > 5":
        # Only the closed entries (u > 5): perturb from exactly zero area.
        mask = np.asarray(circuit.valve.u_grid) > 5.0
        base = select
        select = lambda c: [base(c)[0]]
        c0 = eqx.tree_at(lambda c: c.valve.A_exhaust.A_eff, circuit,
                         jnp.where(mask, 0.0, circuit.valve.A_exhaust.A_eff))
        check_group(c0, vessel_loss, select, rng, scale)
    elif group == "A_inlet cracking a":
        check_group(circuit, vessel_loss, select, rng, scale, at_upper_bound=1.0)
    else:
        check_group(circuit, vessel_loss, select, rng, scale)


@pytest.fixture(scope="module")
def free_rod_loss():
    # 2 Hz sine about the neutral: velocity reversals (v = 0, |v| = epsilon) mid-stroke,
    # then a step that drives the piston onto the +L/2 end stop.
    t, th, uh = schedule([(lambda tt: 5.1 + 0.8 * np.sin(2 * np.pi * 2.0 * tt), 0.5), (7.5, 0.15)])
    inp = make_inputs(t, uh, th, np.full(t.shape, 7e5), initial=[4.0e5, 4.6e5, 0.055])

    def loss(c):
        s = c.simulate("cylinder_free", inp, TIGHT).signals
        return jnp.mean((s["x"] / 0.01) ** 2) + jnp.mean((s["p_A"] / 1e5 - 4.0) ** 2) + jnp.mean((s["p_B"] / 1e5 - 4.0) ** 2)

    return inp, loss


def test_free_rod_test_crosses_the_kinks(circuit, free_rod_loss):
    inp, _ = free_rod_loss
    sim = circuit.simulate("cylinder_free", inp, TIGHT)
    v = np.asarray(sim.signals["v"])
    x = np.asarray(sim.signals["x"])
    assert int(sim.result) == 0
    assert np.sum(np.diff(np.sign(v[:500])) != 0) >= 2       # velocity reversals
    assert np.any(np.abs(np.abs(v[:500]) - 0.01) < 2e-3)    # passes |v| = epsilon
    assert x.max() > 0.08                                    # end-stop contact


FREE_GROUPS = {
    "friction positive": (lambda c: list(c.friction.positive.__dict__.values()), 1e-2),
    "friction negative": (lambda c: list(c.friction.negative.__dict__.values()), 1e-2),
    "dead volumes": (lambda c: [c.cylinder.V_0A, c.cylinder.V_0B], 1e-5),
    "stroke (end-stop positions)": (lambda c: [c.cylinder.stroke], 1e-2),
    "valve tables": (lambda c: [c.valve.A_inlet.A_eff, c.valve.A_exhaust.A_eff, c.valve.B_inlet.A_eff,
                                c.valve.B_exhaust.A_eff, c.valve.A_inlet.beta, c.valve.B_exhaust.b], 1e-8),
    "neutral command": (lambda c: [c.valve.u_neutral], 1e-2),
}


@pytest.mark.parametrize("group", sorted(FREE_GROUPS))
def test_free_rod_gradients(circuit, free_rod_loss, rng, group):
    _, loss = free_rod_loss
    select, scale = FREE_GROUPS[group]
    check_group(circuit, loss, select, rng, scale)
