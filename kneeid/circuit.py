"""The servo-pneumatic circuit as one ODE, solved with diffrax (thesis section 4.6).

Configurations (recording format): ``vessel`` (orifice tests, Eq 4.20), ``cylinder_fixed``
(rod held, Eq 4.4 with x fixed), ``cylinder_free`` (Eq 4.2-4.4 with friction Eq 4.8 and end
stops) and ``cylinder_driven`` (piston moved externally: friction and pressure force only).

The valve is driven by the recorded command held at the control rate (zero-order hold; each
hold step is a jump time of the step-size controller) and by the recorded supply pressure
(linear interpolation). The simulation returns the recording's signals at its sample times.
Every input is an array of :class:`TestInputs`, so tests of one configuration and equal length
batch with ``jax.vmap``.
"""

import functools
from typing import NamedTuple

import diffrax
import optimistix as optx
import equinox as eqx
import equinox.internal as eqxi
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array

from .cylinder import Cylinder, HeatTransfer, Vessel, chamber_pressure_rate, thesis_cylinder, thesis_heat_transfer
from .friction import AbstractFriction, thesis_friction
from .gas import P_ATM
from .valve import Valve, thesis_valve

CONFIGURATIONS = ("vessel", "cylinder_fixed", "cylinder_free", "cylinder_driven")

#: Signals each configuration predicts (recording-format dataset names).
SIGNALS = {
    "vessel": ("p_vessel",),
    "cylinder_fixed": ("p_A", "p_B", "F"),
    "cylinder_free": ("p_A", "p_B", "x"),
    "cylinder_driven": ("F",),
}

_P_SCALE = 1e5   # Pa: pressures are integrated in bar
_X_SCALE = 1e-2  # m
_V_SCALE = 1e-1  # m/s


class TestInputs(eqx.Module):
    """What one test feeds the simulation; every field an array (for ``vmap``).

    t: sample times (s), shape (N,); u_hold, t_hold: the held command (V) and the start time
    (s) of each control period, shape (K,); p_supply: supply pressure at the sample times (Pa);
    channel: 0 for A, 1 for B (vessel tests); volume: vessel volume (m^3); initial: measured
    initial [p_vessel or p_A, p_B, x, v]; x_fixed: rod position of fixed-rod tests (m); delay:
    tube transport delay (s); tube_volume: tube volume added to each load (m^3); x_drive,
    p_A_drive, p_B_drive: position and chamber pressures of driven tests at the sample times;
    piston_area, rod_area, driven_mass: geometry and moving mass of driven tests; t_step,
    hold_step: the sample interval and the control period (s), and ``uniform`` (static) whether
    both grids are uniform to within a quarter of their step (:func:`make_inputs` decides), so
    that the sample and hold index at a time come from one division instead of a binary search.
    """

    __test__ = False  # not a pytest test class
    t: Array
    u_hold: Array
    t_hold: Array
    p_supply: Array
    channel: Array
    volume: Array
    initial: Array
    x_fixed: Array
    delay: Array
    tube_volume: Array
    x_drive: Array
    p_A_drive: Array
    p_B_drive: Array
    piston_area: Array
    rod_area: Array
    driven_mass: Array
    t_step: Array
    hold_step: Array
    uniform: bool = eqx.field(static=True, default=False)

    def hold_index(self, t) -> Array:
        """Index of the control period that holds the command at time ``t`` (after the delay)."""
        k = _grid_index(self.t_hold, t - self.delay, self.hold_step if self.uniform else None)
        return jnp.clip(k, 0, self.u_hold.shape[0] - 1)

    def command(self, t) -> Array:
        """Held command u(t - delay) in V."""
        return self.u_hold[self.hold_index(t)]

    def sampled(self, t, values) -> Array:
        """``values`` (..., N) given at the sample times, linearly interpolated at time ``t`` (s)
        and held beyond the ends: ``jnp.interp``'s arithmetic, so the same numbers."""
        return _interp(t, self.t, values, self.t_step if self.uniform else None)

    def supply(self, t) -> Array:
        """Supply pressure (Pa) at time ``t``."""
        return self.sampled(t, self.p_supply)


#: Largest deviation of a grid from uniform, in steps, for which :func:`_grid_index`'s guess
#: is within one of the true index.
_UNIFORM_SLACK = 0.25


def _uniform_step(x) -> float | None:
    """The step h of a grid x_i = x_0 + i h + d_i with every |d_i| <= ``_UNIFORM_SLACK`` h
    (1.0 for a single point), or None (not uniform, or traced)."""
    if isinstance(x, jax.core.Tracer):
        return None
    x = np.asarray(x, dtype=float)
    if x.ndim != 1 or x.shape[0] < 2:
        return 1.0 if x.ndim == 1 and x.shape[0] == 1 else None
    h = (x[-1] - x[0]) / (x.shape[0] - 1)
    if not h > 0 or np.max(np.abs(x - (x[0] + h * np.arange(x.shape[0])))) > _UNIFORM_SLACK * h:
        return None
    return float(h)


def _grid_index(xp, x, step=None) -> Array:
    """``searchsorted(xp, x, side="right") - 1`` for a scalar ``x``: the last knot at or before
    ``x`` (-1 before the first; 0 there where ``step`` is given). With the uniform ``step`` of
    ``xp`` (:func:`_uniform_step`) the index is guessed as floor((x - xp[0]) / step), within one
    of the truth, and corrected by one comparison each way: XLA's CPU backend runs a binary
    search as a loop, and at every evaluation of the rates the two searches (hold period,
    supply sample) cost a quarter of the free rod's solve (5 500 samples, 550 periods)."""
    if step is None:
        return jnp.searchsorted(xp, x, side="right") - 1
    n = xp.shape[0]
    k = jnp.clip(jnp.floor((x - xp[0]) / step).astype(int), 0, n - 1)
    up = (k < n - 1) & (xp[jnp.minimum(k + 1, n - 1)] <= x)
    down = (k > 0) & (xp[k] > x)
    return k + up.astype(k.dtype) - down.astype(k.dtype)


def _interp(x, xp, fp, step=None) -> Array:
    """``jnp.interp(x, xp, fp)`` for a scalar ``x`` (held beyond the ends, the same arithmetic;
    ``fp`` may carry leading axes read at the same ``x``), its knot found by
    :func:`_grid_index`."""
    i = jnp.clip(_grid_index(xp, x, step) + 1, 1, xp.shape[0] - 1)
    dx = xp[i] - xp[i - 1]
    dx0 = jnp.abs(dx) <= np.spacing(np.finfo(xp.dtype).eps)  # as jnp.interp: repeated knots
    f0 = fp[..., i - 1]
    f = jnp.where(dx0, f0, f0 + ((x - xp[i - 1]) / jnp.where(dx0, 1, dx)) * (fp[..., i] - f0))
    f = jnp.where(x < xp[0], fp[..., 0], f)
    return jnp.where(x > xp[-1], fp[..., -1], f)


def make_inputs(t, u_hold, t_hold, p_supply=None, *, channel=0, volume=0.0, initial=None,
                x_fixed=0.0, delay=0.0, tube_volume=0.0, x_drive=None, p_A_drive=None,
                p_B_drive=None, piston_area=0.0, rod_area=0.0, driven_mass=0.0) -> TestInputs:
    """Build :class:`TestInputs` with defaults for the fields a configuration does not use."""
    if not isinstance(t_hold, jax.core.Tracer) and np.ndim(t_hold) == 1 and not np.all(np.diff(np.asarray(t_hold)) > 0):
        # The hold steps are the solver's jump times, which _HoldJumps needs strictly increasing.
        raise ValueError("make_inputs: t_hold (the command's hold times) must be strictly increasing")
    t_step, hold_step = _uniform_step(t), _uniform_step(t_hold)
    t = jnp.asarray(t, dtype=float)
    n = t.shape[0]
    full = lambda v, default: jnp.full((n,), default) if v is None else jnp.asarray(v, dtype=float)
    init = list([P_ATM, P_ATM, 0.0] if initial is None else initial)
    init = jnp.asarray(init + [0.0] * (4 - len(init)), dtype=float)
    return TestInputs(t=t, u_hold=jnp.asarray(u_hold, dtype=float), t_hold=jnp.asarray(t_hold, dtype=float),
                      p_supply=full(p_supply, 7e5), channel=jnp.asarray(channel, dtype=jnp.int32),
                      volume=jnp.asarray(volume, dtype=float), initial=init,
                      x_fixed=jnp.asarray(x_fixed, dtype=float), delay=jnp.asarray(delay, dtype=float),
                      tube_volume=jnp.asarray(tube_volume, dtype=float), x_drive=full(x_drive, 0.0),
                      p_A_drive=full(p_A_drive, P_ATM), p_B_drive=full(p_B_drive, P_ATM),
                      piston_area=jnp.asarray(piston_area, dtype=float),
                      rod_area=jnp.asarray(rod_area, dtype=float),
                      driven_mass=jnp.asarray(driven_mass, dtype=float),
                      t_step=jnp.asarray(t_step or 0.0, dtype=float),
                      hold_step=jnp.asarray(hold_step or 0.0, dtype=float),
                      uniform=t_step is not None and hold_step is not None)


class SolverSettings(eqx.Module):
    """Integration settings: ``solver`` (explicit "tsit5" or "dopri5"; L-stable SDIRK
    "kvaerno3" or "kvaerno5", diffrax's Kvaerno methods with their VeryChord root finder,
    whose steps are not held at an explicit method's stability limit by the stiff
    friction zone |v| < epsilon of the free rod; a step whose Newton iteration diverges is
    rejected and retried smaller; up to 11x faster than Tsit5 on a single slow free-rod test,
    5x slower on the 2 Hz sine, and far slower under ``vmap``), tolerances on the
    scaled state (pressures in bar, x in cm, v in dm/s), first step, step budget, how
    derivatives through :meth:`Circuit.simulate` are taken (``adjoint``) and the tolerance of
    the forward sensitivities of :func:`simulate_sensitivities` relative to the state's."""

    solver: str = eqx.field(static=True, default="tsit5")
    rtol: float = eqx.field(static=True, default=1e-6)
    atol: float = eqx.field(static=True, default=1e-6)
    dt0: float = eqx.field(static=True, default=1e-5)
    max_steps: int = eqx.field(static=True, default=100_000)
    adjoint: str = eqx.field(static=True, default="recursive")
    #: Checkpoints of the reverse-mode ("recursive") adjoint: the forward pass stores this
    #: many solver states and recomputes the steps between them in the backward pass. None:
    #: diffrax's default, about sqrt(2 max_steps) (447). More is not faster here: value and
    #: gradient of 8 vessel tests cost 9.0x the loss at the default, 11.6x at 4 000 and 17.5x
    #: at 20 000 (storing the states costs more than recomputing the steps).
    checkpoints: int | None = eqx.field(static=True, default=None)
    #: Tolerances of the forward sensitivities (:func:`simulate_sensitivities`) as a multiple
    #: of the state's.
    sensitivity_tolerance: float = eqx.field(static=True, default=1e3)

    def make_adjoint(self):
        """"recursive" (reverse mode, checkpointed) or "forward" (forward-mode Jacobians)."""
        if self.adjoint == "forward":
            return diffrax.ForwardMode()
        return diffrax.RecursiveCheckpointAdjoint(checkpoints=self.checkpoints)

    def make_solver(self):
        solvers = {"tsit5": diffrax.Tsit5, "dopri5": diffrax.Dopri5, "kvaerno3": diffrax.Kvaerno3,
                   "kvaerno5": diffrax.Kvaerno5}
        if self.solver not in solvers:
            raise ValueError(f"unknown solver {self.solver!r}; choose from {sorted(solvers)}")
        return solvers[self.solver]()


class Simulation(NamedTuple):
    """Simulated signals (dict of arrays at the sample times), the solver's result code
    (``diffrax.RESULTS``) and the number of accepted steps."""

    signals: dict
    result: Array
    num_steps: Array


class Circuit(eqx.Module):
    """The A/P circuit: valve, cylinder, friction, heat transfer and vessel.

    Trainable leaves: the valve's tables, Cd and neutral command; the cylinder's dead volumes;
    the friction parameters; the vessel's dead volume; the parameters of any ``effects``
    (candidate physics of :mod:`kneeid.effects`, empty for the thesis model; see
    ``kneeid.fit`` for selection).
    """

    valve: Valve
    cylinder: Cylinder
    friction: AbstractFriction
    heat: HeatTransfer
    vessel: Vessel
    effects: tuple = ()

    def _n_base(self, configuration: str) -> int:
        return {"vessel": 1, "cylinder_fixed": 2}.get(configuration, 4 + self.friction.n_states)

    def _effect_sizes(self, configuration: str) -> list[int]:
        return [e.n_states(configuration) for e in self.effects]

    def _split_effects(self, configuration: str, state: Array) -> list[Array]:
        out, i = [], self._n_base(configuration)
        for n in self._effect_sizes(configuration):
            out.append(state[i:i + n])
            i += n
        return out

    def _scale(self, configuration: str) -> Array:
        nz = self.friction.n_states
        if configuration == "vessel":
            base = jnp.array([_P_SCALE])
        elif configuration == "cylinder_fixed":
            base = jnp.array([_P_SCALE, _P_SCALE])
        else:
            base = jnp.concatenate([jnp.array([_P_SCALE, _P_SCALE, _X_SCALE, _V_SCALE]), jnp.ones(nz)])
        return jnp.concatenate([base] + [e.state_scale(configuration) for e in self.effects])

    def initial_state(self, configuration: str, inputs: TestInputs) -> Array:
        if configuration == "vessel":
            base = inputs.initial[:1]
        elif configuration == "cylinder_fixed":
            base = inputs.initial[:2]
        else:
            base = jnp.concatenate([inputs.initial[:4], self.friction.initial_state()])
        ctx = {"u": inputs.command(inputs.t[0]), "v": inputs.initial[3], "friction_model": self.friction}
        if configuration != "vessel":
            ctx["piston_force"] = self.cylinder.piston_force(inputs.initial[0], inputs.initial[1])
        return jnp.concatenate([base] + [e.initial_state(configuration, ctx) for e in self.effects])

    def sensed_initial(self, configuration: str, inputs: TestInputs, recorded: dict) -> Array:
        """``inputs.initial`` with its measured states (pressures, position) read from the
        ``recorded`` series (signal -> samples at ``inputs.t``) passed back through the
        effects' sensors (:meth:`AbstractEffect.unobserve`, last effect first): a delayed
        sensor's first sample is the state of d before ``inputs.t[0]``, the state at it is
        the recording d later. The velocity (not measured) is kept."""
        states = {"vessel": ("p_vessel",), "cylinder_fixed": ("p_A", "p_B"),
                  "cylinder_free": ("p_A", "p_B", "x")}.get(configuration, ())
        series = {k: recorded[k] for k in states if k in recorded}
        for e in reversed(self.effects):
            series = e.unobserve(inputs.t, series)
        init = inputs.initial
        for i, k in enumerate(states):
            if k in series:
                init = init.at[i].set(series[k][0])
        return init

    def prepare(self, inputs: TestInputs) -> dict:
        """What is computed once per simulation: the effects' ``AbstractEffect.prepare`` and,
        where no effect changes the command the valve sees, the valve's table parameters at
        every held command with the flow function's knots of them (``"_valve"``,
        :meth:`Valve.path_parameters`): the command is constant over a control period, so the
        tables need not be read, nor the flow's regularisation near zero flow set up, at every
        evaluation of the rates (together a third of a free rod's rates)."""
        from .effects import AbstractEffect

        aux = {e.name: e.prepare(inputs) for e in self.effects}
        if all(type(e).command is AbstractEffect.command for e in self.effects):
            aux["_valve"] = self.valve.path_parameters(inputs.u_hold, knots=True)
        return aux

    @staticmethod
    def _valve_parameters(aux, inputs: TestInputs, t):
        """The valve's table parameters at time ``t`` from :meth:`prepare`, or None."""
        return aux["_valve"][inputs.hold_index(t)] if aux is not None and "_valve" in aux else None

    def friction_force(self, v, z, x, p_a, p_b, z_effects=(), effects=None) -> Array:
        """Friction force (N) of Eq 4.8 with the friction hooks of ``effects`` (default: those
        of this circuit that act on a free or driven rod) applied; ``z_effects`` their states."""
        if effects is None:
            effects = [e for e in self.effects if "cylinder_free" in e.configurations or "cylinder_driven" in e.configurations]
        if not effects:
            return self.friction.force(v, z, x, p_a, p_b)
        ctx = {"v": v, "x": x, "p_A": p_a, "p_B": p_b, "stroke": self.cylinder.stroke,
               "friction_model": self.friction}
        scale = 1.0
        for e in effects:
            scale = scale * e.friction_scale(ctx)
        ctx["friction_scale"] = scale
        f = scale * self.friction.force(v, z, x, p_a, p_b)
        for e, ze in zip(effects, z_effects):
            f = e.friction(f, ze, ctx)
        return f

    def rates(self, configuration: str, t, state: Array, inputs: TestInputs, aux: dict | None = None) -> Array:
        """Time derivative of the (unscaled) state: [p] for the vessel, [p_A, p_B] with the rod
        fixed, [p_A, p_B, x, v, z...] for the free rod (Pa/s, m/s, m/s^2), followed by the
        states of the effects (``kneeid.effects``), if any."""
        if self.effects:
            return self._rates_with_effects(configuration, t, state, inputs, aux)
        u = inputs.command(t)
        p_s = inputs.supply(t)
        vp = self._valve_parameters(aux, inputs, t)
        if configuration == "vessel":
            p = state[0]
            m_in, m_ex = self.valve.channel_flows(inputs.channel, u, p_s, p, params=vp)
            vol = inputs.volume + self.vessel.dead_volume + inputs.tube_volume
            return chamber_pressure_rate(self.heat, p, vol, 0.0, jnp.stack([m_in, -m_ex]))[None]
        p_a, p_b = state[0], state[1]
        if configuration == "cylinder_fixed":
            x, v = inputs.x_fixed, jnp.zeros(())
        else:
            x, v = state[2], state[3]
        v_a, v_b, dv_a, dv_b = self.cylinder.volumes(x, v)
        v_a = v_a + inputs.tube_volume
        v_b = v_b + inputs.tube_volume
        ma_in, ma_ex = self.valve.channel_flows(0, u, p_s, p_a, params=vp)
        mb_in, mb_ex = self.valve.channel_flows(1, u, p_s, p_b, params=vp)
        dp_a = chamber_pressure_rate(self.heat, p_a, v_a, dv_a, jnp.stack([ma_in, -ma_ex]))
        dp_b = chamber_pressure_rate(self.heat, p_b, v_b, dv_b, jnp.stack([mb_in, -mb_ex]))
        if configuration == "cylinder_fixed":
            return jnp.stack([dp_a, dp_b])
        z = state[4:]
        f_f = self.friction.force(v, z, x, p_a, p_b)
        force = self.cylinder.piston_force(p_a, p_b) - f_f + self.cylinder.stop_force(x, v)
        acc = force / self.cylinder.mass  # Eq 4.2 with F_L = 0
        dz = self.friction.state_rate(v, z, x, p_a, p_b)
        return jnp.concatenate([jnp.stack([dp_a, dp_b, v, acc]), dz])

    def _rates_with_effects(self, configuration: str, t, state: Array, inputs: TestInputs, aux=None) -> Array:
        """:meth:`rates` with the effects' hooks, in the order documented in ``kneeid.effects``."""
        from .effects import LOADS, AbstractEffect

        # Effects that do not act in this configuration (no states there) are left out.
        pairs = [(e, z) for e, z in zip(self.effects, self._split_effects(configuration, state))
                 if configuration in e.configurations]
        effects = [e for e, _ in pairs]
        u_raw = inputs.command(t)
        p_s = inputs.supply(t)
        for e in effects:
            p_s = e.supply_pressure(p_s)
        loads = LOADS[configuration]
        if aux is None:
            aux = self.prepare(inputs)
        ctx = {"u_raw": u_raw, "loads": loads, "stroke": self.cylinder.stroke, "friction_model": self.friction,
               "t": t, "inputs": inputs, "aux": aux}
        if configuration == "vessel":
            ctx["p_v"] = state[0]
            ctx["V_v"] = inputs.volume + self.vessel.dead_volume + inputs.tube_volume
            dvol = {"v": 0.0}
            channels = {"v": inputs.channel}
            x, v = jnp.zeros(()), jnp.zeros(())
        else:
            ctx["p_A"], ctx["p_B"] = state[0], state[1]
            if configuration == "cylinder_fixed":
                x, v = inputs.x_fixed, jnp.zeros(())
            else:
                x, v = state[2], state[3]
            v_a, v_b, dv_a, dv_b = self.cylinder.volumes(x, v)
            ctx["V_A"], ctx["V_B"] = v_a + inputs.tube_volume, v_b + inputs.tube_volume
            dvol = {"A": dv_a, "B": dv_b}
            channels = {"A": 0, "B": 1}
        ctx["x"], ctx["v"] = x, v
        u = u_raw
        for e, z in pairs:
            u = e.command(u, z, ctx)
        ctx["u"] = u
        vp = self._valve_parameters(aux, inputs, t)  # present only if no effect changed u
        p_in = p_s
        for e, z in pairs:
            p_in = e.inlet_pressure(p_in, z, ctx)
        ctx["p_in"] = p_in
        flows = {ld: self.valve.channel_flows(channels[ld], u, p_in, ctx[f"p_{ld}"], params=vp) for ld in loads}
        if any(type(e).port_pressure is not AbstractEffect.port_pressure for e in effects):
            for ld in loads:
                p_port = ctx[f"p_{ld}"]
                m_net = flows[ld][0] - flows[ld][1]
                for e in effects:
                    p_port = e.port_pressure(ld, p_port, m_net, ctx)
                flows[ld] = self.valve.channel_flows(channels[ld], u, p_in, p_port, params=vp)
        extra = {ld: [] for ld in loads}
        for e in effects:
            for ld, m in e.extra_flows(ctx).items():
                if ld in extra:
                    extra[ld].extend(m if isinstance(m, tuple) else (m,))
        dps = []
        for ld in loads:
            m_in, m_ex = flows[ld]
            ctx[f"m_valve_{ld}"] = m_in - m_ex
            ctx[f"m_in_{ld}"], ctx[f"m_ex_{ld}"] = m_in, m_ex
            parts = [m_in, -m_ex]
            for e, z in pairs:
                if type(e).flow_into_load is not AbstractEffect.flow_into_load:
                    parts = e.flow_into_load(ld, parts, z, ctx)
            parts = parts + extra[ld]
            ctx[f"m_net_{ld}"] = sum(parts)
            dp = chamber_pressure_rate(self.heat, ctx[f"p_{ld}"], ctx[f"V_{ld}"], dvol[ld], jnp.stack(parts))
            for e, z in pairs:
                dp = e.pressure_rate(ld, dp, z, ctx)
            dps.append(dp)
        if configuration == "cylinder_free":
            zf = state[4:4 + self.friction.n_states]
            f_f = self.friction_force(v, zf, x, ctx["p_A"], ctx["p_B"], [z for _, z in pairs], effects)
            force = self.cylinder.piston_force(ctx["p_A"], ctx["p_B"]) - f_f + self.cylinder.stop_force(x, v)
            acc = force / self.cylinder.mass  # Eq 4.2 with F_L = 0
            dz = self.friction.state_rate(v, zf, x, ctx["p_A"], ctx["p_B"])
            base = jnp.concatenate([jnp.stack(dps + [v, acc]), dz])
        else:
            base = jnp.stack(dps)
        rates = {id(e): e.state_rate(z, ctx) for e, z in pairs}
        return jnp.concatenate([base] + [rates[id(e)] if id(e) in rates else jnp.zeros((0,)) for e in self.effects])

    def simulate(self, configuration: str, inputs: TestInputs,
                 settings: SolverSettings = SolverSettings()) -> Simulation:
        """Simulate one test; returns the configuration's :data:`SIGNALS` at ``inputs.t``."""
        if configuration not in CONFIGURATIONS:
            raise ValueError(f"unknown configuration {configuration!r}; expected one of {CONFIGURATIONS}")
        if configuration == "cylinder_driven":
            return self._driven(inputs, settings)
        scale = self._scale(configuration)
        aux = self.prepare(inputs)

        def field(t, y, args):
            return self.rates(configuration, t, y * scale, inputs, aux) / scale

        y0 = self.initial_state(configuration, inputs) / scale
        sol = diffrax.diffeqsolve(
            diffrax.ODETerm(field), settings.make_solver(), t0=inputs.t[0], t1=inputs.t[-1],
            dt0=settings.dt0, y0=y0, saveat=diffrax.SaveAt(ts=inputs.t),
            stepsize_controller=_controller(settings, inputs), max_steps=settings.max_steps, throw=False,
            adjoint=settings.make_adjoint())
        return Simulation(self.signals(configuration, inputs, sol.ys * scale), sol.result._value,
                          sol.stats["num_accepted_steps"])

    def signals(self, configuration: str, inputs: TestInputs, ys: Array) -> dict:
        """The recorded signals of a state trajectory ``ys`` (SI, one row per sample), as the
        effects' sensors report them."""
        if configuration == "vessel":
            signals = {"p_vessel": ys[:, 0]}
        elif configuration == "cylinder_fixed":
            signals = {"p_A": ys[:, 0], "p_B": ys[:, 1],
                       "F": self.cylinder.piston_force(ys[:, 0], ys[:, 1])}
        else:
            signals = {"p_A": ys[:, 0], "p_B": ys[:, 1], "x": ys[:, 2], "v": ys[:, 3]}
        for e in self.effects:
            signals = e.observe(inputs.t, signals)
        return signals

    def _driven(self, inputs: TestInputs, settings: SolverSettings = SolverSettings()) -> Simulation:
        """Externally driven piston: rod force F = F_p - F_f(v) - m a (Eq 4.2-4.3), with v and a
        from the measured position. Friction states (and the effects' states), if any, are
        integrated along v(t), one Kvaerno5 step per sample interval, differentiated as
        ``settings.adjoint`` says."""
        t, x = inputs.t, inputs.x_drive
        v = jnp.gradient(x, t)
        acc = jnp.gradient(v, t)
        a_p = inputs.piston_area
        f_p = inputs.p_A_drive * a_p - inputs.p_B_drive * (a_p - inputs.rod_area) - P_ATM * inputs.rod_area
        nz = self.friction.n_states
        effects = [e for e in self.effects if "cylinder_driven" in e.configurations]
        sizes = [e.n_states("cylinder_driven") for e in effects]
        n_all = nz + sum(sizes)

        def split(zz):
            out, i = [], nz
            for n in sizes:
                out.append(zz[i:i + n])
                i += n
            return zz[:nz], out

        def force(vv, zz, xx, pa, pb):
            zf, ze = split(zz)
            return self.friction_force(vv, zf, xx, pa, pb, ze, effects)

        if n_all == 0:
            z = jnp.zeros((t.shape[0], 0))
            result, steps = jnp.asarray(0), jnp.asarray(0)
        else:
            def field(tt, zz, args):
                vv, xx, pa, pb = inputs.sampled(tt, jnp.stack([v, x, inputs.p_A_drive, inputs.p_B_drive]))
                zf, ze = split(zz)
                ctx = {"v": vv, "x": xx, "p_A": pa, "p_B": pb, "stroke": self.cylinder.stroke,
                       "friction_model": self.friction}
                ctx["friction_scale"] = 1.0
                return jnp.concatenate([self.friction.state_rate(vv, zf, xx, pa, pb)]
                                       + [e.state_rate(zi, ctx) for e, zi in zip(effects, ze)])

            ctx0 = {"v": v[0], "u": jnp.zeros(()), "friction_model": self.friction}
            z0 = jnp.concatenate([self.friction.initial_state()]
                                 + [e.initial_state("cylinder_driven", ctx0) for e in effects])
            # One L-stable step (Kvaerno5) per sample interval: the drive is known only at the
            # samples (v is linear between them), and adaptive steps spent their budget at
            # those kinks and at the 0.2 ms lag floor (73 s Zillen recording, 7 124 samples:
            # the lag state alone took 80 680 accepted and 88 141 rejected steps; with every
            # driven candidate at its null the solve ran out at 100 000; here 7 123 steps).
            root = optx.Newton(rtol=1e-8, atol=1e-10)

            def solve(solver):
                sol = diffrax.diffeqsolve(diffrax.ODETerm(field), solver, t[0], t[-1], None, z0,
                                          saveat=diffrax.SaveAt(ts=t), stepsize_controller=diffrax.StepTo(ts=t),
                                          max_steps=t.shape[0], throw=False, adjoint=settings.make_adjoint())
                return sol.ys, sol.result._value, sol.stats["num_accepted_steps"]

            # Where Kvaerno5's stage equations have no Newton solution at a step (a Dahl element
            # with k / F_c ~ 1e6 1/m: h |lambda| ~ 300 at 10 ms samples, measured on the Zillen PK
            # fit), the same grid is solved by implicit Euler (first order, L-stable; converged
            # there). Under vmap both branches run: the driven solve is cheap.
            primary = solve(diffrax.Kvaerno5(root_finder=root))
            z, result, steps = jax.lax.cond(primary[1] == 0, lambda: primary,
                                            lambda: solve(diffrax.ImplicitEuler(root_finder=root)))
        f_f = jax.vmap(force)(v, z, x, inputs.p_A_drive, inputs.p_B_drive)
        signals = {"F": f_p - f_f - inputs.driven_mass * acc}
        for e in self.effects:
            signals = e.observe(inputs.t, signals)
        return Simulation(signals, result, steps)


class _HoldJumps(diffrax.ClipStepSizeController):
    """diffrax's jump-time clipping for strictly increasing jump times (the hold steps of the
    command), at a constant cost per step: each step compares against the next jump only.

    ``ClipStepSizeController`` compares the proposed step with every jump time and searches
    for the next one in nested while loops at each step, for safety against other step-size
    control. Here the PID controller is the only one, every step ends before the next jump
    (or just after it, when bumped past it), and so the next jump's index advances by at most
    one per step. The steps taken are the same as diffrax's; the solves of the 5.5 s vessel,
    fixed-rod and free-rod sines (550 jumps) ran 1.2x faster than with diffrax's clipping, both
    timed in turn (``python benchmarks/run.py --only rtf``)."""

    def adapt_step_size(self, t0, t1, y0, y1_candidate, args, y_error, error_order, controller_state):
        keep_step, next_t0, next_t1, made_jump, inner_state, result = self.controller.adapt_step_size(
            t0, t1, y0, y1_candidate, args, y_error, error_order, controller_state.inner_state)
        index, ts = controller_state.jump_info
        t_jump = _next_jump(index, ts)
        # As diffrax's _bump_next_t0: a step that ended just before the jump resumes just
        # after it (two ulps, so the jump is skipped whether it is left- or right-continuous).
        after = eqxi.nextafter(next_t0)
        just_before, at = after == t_jump, next_t0 == t_jump
        next_t0 = jnp.where(just_before, eqxi.nextafter(after), next_t0)
        next_t0 = jnp.where(at, after, next_t0)
        next_t1 = jnp.maximum(eqxi.nextafter(next_t0), next_t1)  # diffrax issue 713
        index = index + jnp.where(next_t0 >= t_jump, 1, 0)
        next_t1 = jnp.minimum(eqxi.prevbefore(_next_jump(index, ts)), next_t1)
        state = eqx.tree_at(lambda s: (s.jump_info, s.inner_state), controller_state,
                            ((index, ts), inner_state))
        return keep_step, next_t0, next_t1, made_jump | just_before | at, state, result


def _next_jump(index, ts):
    """ts[index], or +inf past the last."""
    return jnp.where(index >= ts.shape[0], jnp.inf, ts[jnp.minimum(index, ts.shape[0] - 1)])


def _controller(settings: SolverSettings, inputs: TestInputs, norm=None) -> diffrax.AbstractStepSizeController:
    """Step-size control (PID on the scaled state) with the hold steps of the command as jump
    times."""
    kw = {} if norm is None else {"norm": norm}
    return _HoldJumps(diffrax.PIDController(rtol=settings.rtol, atol=settings.atol, **kw),
                      jump_ts=inputs.t_hold[1:] + inputs.delay)


#: Settings of :func:`simulate_float32`: rtol = atol = 1e-5 on the scaled state. At the fits'
#: 1e-6 float32's rounding (2^-24 relative per operation) fails steps that float64 accepts:
#: 3 991 steps against 2 967 for the 5.5 s free-rod sine.
FLOAT32_SETTINGS = SolverSettings(rtol=1e-5, atol=1e-5)


@jax.jit
def _float32_leaves(tree):
    # One compiled call for all leaves: cast leaf by leaf, the dispatches cost more than the
    # solve of a short test.
    return jax.tree_util.tree_map(lambda a: a.astype(jnp.float32) if eqx.is_inexact_array(a) else a, tree)


@functools.partial(jax.jit, static_argnums=(1, 3))
def _simulate_jit(circuit, configuration, inputs, settings):
    if inputs.t.ndim == 2:
        return jax.vmap(lambda i: circuit.simulate(configuration, i, settings))(inputs)
    return circuit.simulate(configuration, inputs, settings)


def simulate_float32(circuit: Circuit, configuration: str, inputs: TestInputs,
                     settings: SolverSettings = FLOAT32_SETTINGS) -> Simulation:
    """:meth:`Circuit.simulate` in float32, for simulation where identification's float64 is
    not needed: the circuit's and the inputs' floating leaves are cast to float32 and the solve
    runs with JAX's 64-bit types off (``jax.enable_x64(False)``), whatever the caller's setting.
    ``inputs`` may be one test or a stack of equal-length tests (leading axis, ``jax.vmap``).

    Call it outside ``jit``: it compiles itself, once per configuration and input shape.
    float32 resolves times to 2^-24 t (0.6 us at 10 s), so keep to tests of minutes, not hours.
    On the 5.5 s free-rod sine, one core, it ran 1.17x faster than float64 at the same
    tolerance and 1.38x faster than at the fits' (1.65x for 64 tests in one call),
    deviating from a float64 solve at rtol = atol = 1e-10 by under 0.4 um in x and 1.5 Pa in
    the pressures, far below the sensors' noise (``benchmarks/run.py --only rtf``). A single
    short vessel or fixed-rod test gains nothing: the cast and the call cost what the
    precision saves.
    """
    if configuration not in CONFIGURATIONS:
        raise ValueError(f"unknown configuration {configuration!r}; expected one of {CONFIGURATIONS}")
    circuit, inputs = _float32_leaves((circuit, inputs))
    with jax.enable_x64(False):
        return _simulate_jit(circuit, configuration, inputs, settings)


def simulate_sensitivities(build, s: Array, configuration: str,
                           settings: SolverSettings = SolverSettings()) -> tuple[Simulation, dict]:
    """Simulate the circuit and inputs ``build(s)`` returns, with the Jacobian of its signals
    with respect to the parameter vector ``s``: (simulation, dict signal -> (samples, len(s))).

    The Jacobian comes from the forward sensitivity equations dS/dt = f_y S + f_s (S = dy/ds),
    integrated with the state under one error control ("full error control", as in CVODES;
    Hindmarsh et al., ACM TOMS 31 (2005) 363). Differentiating through the explicit solver
    instead gives the exact derivative of the discrete solution, whose step sizes were chosen
    for the state alone: where a stiff mode (a presliding bristle, an end stop, a fast lag)
    holds the step at the solver's stability limit, the state's error stays bounded but its
    tangent grows by a factor per step -- 1e148 over one second of a free-rod test. Here the
    sensitivities' tolerances are ``settings.sensitivity_tolerance`` times the state's (they
    are only needed to a few digits), and a step is accepted only if both meet theirs.

    The configurations without an ODE of their own (``cylinder_driven``) are differentiated
    through :meth:`Circuit.simulate` by ``jax.jacfwd``."""
    if configuration == "cylinder_driven":
        def sim_of(ss):
            c, i = build(ss)
            return c.simulate(configuration, i, settings)

        sim = sim_of(s)
        jac = jax.jacfwd(lambda ss: sim_of(ss).signals)(s)
        return sim, jac
    circuit, inputs = build(s)
    scale = jax.lax.stop_gradient(circuit._scale(configuration))
    basis = jnp.eye(s.shape[0], dtype=s.dtype)

    def prep(ss):
        c, i = build(ss)
        return c.prepare(i)

    def rates(t, y, ss, aux):
        c, i = build(ss)
        return c.rates(configuration, t, y * scale, i, aux) / scale

    def initial(ss):
        c, i = build(ss)
        return c.initial_state(configuration, i) / scale

    aux, lin_aux = jax.linearize(prep, s)
    d_aux = jax.vmap(lin_aux)(basis)
    y0, lin_y0 = jax.linearize(initial, s)
    S0 = jax.vmap(lin_y0)(basis)  # (len(s), n_states): row k is dy0/ds_k

    def field(t, Y, args):
        y, S = Y
        f, lin = jax.linearize(lambda yy, ss, aa: rates(t, yy, ss, aa), y, s, aux)
        return f, jax.vmap(lin)(S, basis, d_aux)

    k = 1.0 / settings.sensitivity_tolerance

    def norm(err):
        e_y, e_S = err
        return jnp.maximum(jnp.sqrt(jnp.mean(e_y**2)), k * jnp.max(jnp.sqrt(jnp.mean(e_S**2, axis=1))))

    sol = diffrax.diffeqsolve(
        diffrax.ODETerm(field), settings.make_solver(), t0=inputs.t[0], t1=inputs.t[-1],
        dt0=settings.dt0, y0=(y0, S0), saveat=diffrax.SaveAt(ts=inputs.t),
        stepsize_controller=_controller(settings, inputs, norm), max_steps=settings.max_steps, throw=False)
    ys, Ss = sol.ys  # (T, n), (T, len(s), n)

    def post(yy, ss):
        c, i = build(ss)
        return c.signals(configuration, i, yy * scale)

    signals, lin_post = jax.linearize(post, ys, s)
    jac = jax.vmap(lin_post, in_axes=(1, 0), out_axes=-1)(Ss, basis)
    return Simulation(signals, sol.result._value, sol.stats["num_accepted_steps"]), jac


def thesis_circuit(flow_function: str = "extended", discharge: str = "constant") -> Circuit:
    """The circuit with the thesis's identified parameters (Tables I.1-I.3, I.4-I.15)."""
    return Circuit(valve=thesis_valve(flow_function, discharge), cylinder=thesis_cylinder(),
                   friction=thesis_friction(), heat=thesis_heat_transfer(), vessel=Vessel())
