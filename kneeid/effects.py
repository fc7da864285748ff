"""Candidate physics: one augmentation of the thesis model per effect of the diagnosis
vocabulary (``docs/spec/diagnosis-report.md``).

Each candidate is an :class:`AbstractEffect`, an equinox module whose array fields are its
trainable parameters (declared with kind and scale in ``parameters``, for
:class:`kneeid.fit.Parametrisation`). A circuit carries a tuple of them
(``Circuit.effects``) and calls their hooks at fixed points of its right-hand side:

0. :meth:`~AbstractEffect.prepare` -- once per simulation, from the test's inputs;
   :meth:`~AbstractEffect.supply_pressure` -- the supply pressure, from its measured signal;
1. :meth:`~AbstractEffect.command` -- the command the valve's tables are read at;
2. :meth:`~AbstractEffect.inlet_pressure` -- the valve's inlet pressure;
3. :meth:`~AbstractEffect.port_pressure` -- the pressure the valve sees at a load's port;
   :meth:`~AbstractEffect.extra_flows` -- mass flows added to each load;
4. :meth:`~AbstractEffect.flow_into_load` -- the valve's inflow and exhaust flow as they reach
   the load;
5. :meth:`~AbstractEffect.pressure_rate` -- dP/dt of each load;
6. :meth:`~AbstractEffect.friction` -- the friction force;
7. :meth:`~AbstractEffect.observe` -- the signals as the sensors report them;

and :meth:`~AbstractEffect.state_rate` for the effect's own states. Every candidate reduces to
the nominal model at its ``null`` parameters; its ``probe`` is a small, physically plausible
magnitude at which the diagnosis evaluates the Gauss-Newton score (several candidates have a
vanishing derivative exactly at the null, e.g. a lag of a held command). The candidates are
deliberately simple and generic (first- and second-order lags, linear conductances, a Dahl element, a
position table): they are not the virtual rig's truth models.

A lag written as a state needs a time constant; ``_TAU_FLOOR`` (0.2 ms, 1/50 of the 10 ms
control period) is added to every fitted time constant, so "no lag" is a 0.2 ms lag, below
what 200 Hz data resolve.
"""

import abc
from typing import ClassVar

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array

from .circuit import SIGNALS
from .friction import StribeckFriction, _smoothstep, _soft_saturate
from .gas import P_ATM, R_AIR, T_REF

_TAU_FLOOR = 2e-4
#: Time constant (s) a tube's lag state keeps at the null (:class:`TubeDynamics`).
_TUBE_FLOOR = 2e-3
_TINY = 1e-12

#: Which configurations have which loads (pressure nodes fed by the valve).
LOADS = {"vessel": ("v",), "cylinder_fixed": ("A", "B"), "cylinder_free": ("A", "B"), "cylinder_driven": ()}


class AbstractEffect(eqx.Module):
    """One candidate augmentation; identity hooks by default.

    ``name``: the vocabulary name; ``parameters``: field -> (kind, scale) for the
    parametrisation (kinds of :class:`kneeid.fit.Parametrisation`: ``nonneg`` for magnitudes
    >= 0 whose null is 0, ``affine0`` for signed values about 0, ``log``, ``clip01``);
    ``null``/``probe``: field -> value; ``starts``: further values (each field -> value) a
    diagnosis tries, with the probe, as starts of the candidate's fit from the nominal fit's
    own start (effects whose shape parameter changes the fit's basin, not only its scale);
    ``configurations``: where the effect acts; ``regimes``: the operating regimes where its
    residual signature is expected (used in the evidence sentences of a diagnosis)."""

    name: ClassVar[str]
    parameters: ClassVar[dict]
    null: ClassVar[dict]
    probe: ClassVar[dict]
    configurations: ClassVar[tuple]
    regimes: ClassVar[tuple] = ()
    starts: ClassVar[tuple] = ()

    def n_states(self, configuration: str) -> int:
        return 0

    def relevant_entries(self, field: str, configuration: str):
        """Which entries of parameter ``field`` can change what a test of ``configuration``
        reports: a boolean mask over the field's entries, or None for all of them. A fit
        carries a window's Jacobian column only for the entries that can; a column that is
        identically zero costs the forward sensitivities as much as one that is not."""
        return None

    #: Field holding the effect's time constant or delay(s) (s), if it has one.
    time_field: ClassVar[str | None] = None

    def resolved(self) -> bool:
        """Whether the fitted magnitude is one the data can resolve at all (a time constant or
        delay, :attr:`time_field`, of at least ``_TAU_FLOOR``); an effect below it is not
        reported as found however much it lowers the loss -- a 0.05 ms delay of 200 Hz data
        fits noise at impacts."""
        if self.time_field is None:
            return True
        return bool(float(jnp.max(getattr(self, self.time_field))) >= _TAU_FLOOR)

    def initial_state(self, configuration: str, ctx: dict) -> Array:
        return jnp.zeros((self.n_states(configuration),))

    def state_scale(self, configuration: str) -> Array:
        return jnp.ones((self.n_states(configuration),))

    def command(self, u, z, ctx):
        return u

    def prepare(self, inputs):
        """Anything computed once per simulation from the inputs (passed back as
        ``ctx["aux"][self.name]``)."""
        return None

    def supply_pressure(self, p_s):
        """The supply pressure (Pa) given the measured supply signal ``p_s``."""
        return p_s

    def inlet_pressure(self, p_in, z, ctx):
        return p_in

    def port_pressure(self, load, p, m_net, ctx):
        """Pressure (Pa) the valve sees at the port of ``load`` (P: the load's pressure; m_net:
        the valve's net flow into it at P)."""
        return p

    def extra_flows(self, ctx) -> dict:
        """Mass flows (kg/s, signed, into the load) added to each load, by load name: one flow
        or a tuple of them. Flows through different paths are given apart, so that each is
        weighted by the polytropic exponent of its own direction (Eq 4.4: alpha_in charging,
        alpha_ex discharging), as the valve's inflow and exhaust flow are."""
        return {}

    def flow_into_load(self, load, parts, z, ctx):
        """The valve's flows as they reach ``load``: ``parts`` is [inflow, -exhaust flow]
        (kg/s, each keeps its sign, so Eq 4.4's polytropic exponent of each direction
        applies)."""
        return parts

    def pressure_rate(self, load, dp, z, ctx):
        return dp

    def friction_scale(self, ctx):
        """Factor (dimensionless) on the whole friction force."""
        return 1.0

    def friction(self, f, z, ctx):
        """The friction force (N) given the nominal (scaled) one ``f``."""
        return f

    def state_rate(self, z, ctx) -> Array:
        return jnp.zeros_like(z)

    def observe(self, t, signals: dict) -> dict:
        return signals

    def unobserve(self, t, signals: dict) -> dict:
        """The inverse of :meth:`observe` on recorded series (as far as it has one): what
        the state was, from what the sensors report. A fit starts each window from the
        recorded signals passed back through every effect's sensor (last effect first,
        :meth:`kneeid.circuit.Circuit.sensed_initial`), so the window-state prior is centred
        on the state, not on a delayed sensor's stale reading."""
        return signals

    def values(self) -> dict:
        """Current parameter values (SI), by field name."""
        return {k: jnp.asarray(getattr(self, k)).tolist() for k in self.parameters}

    def derived(self) -> dict:
        """Physical quantities derived from the parameters, for reports (SI, by name); none by
        default."""
        return {}


def _second_order_resolved(a, b) -> bool:
    """Whether a lag b y'' + a y' + y = u is one the data resolve: its equivalent delay a or
    its period scale sqrt(b) reaches ``_TAU_FLOOR``."""
    return bool(max(float(a), float(jnp.sqrt(jnp.maximum(b, 0.0)))) >= _TAU_FLOOR)


def _speed(v):
    return jnp.sqrt(v * v + _TINY**2)


def _direction_weight(ctx) -> Array:
    """Weight of the positive-velocity branch at ctx["v"]: the C1 blend across v = 0 of the
    circuit's Stribeck friction (Eq 4.8's epsilon x its blend), 1 mm/s wide for another model."""
    fr = ctx.get("friction_model")
    if isinstance(fr, StribeckFriction):
        width = fr.blend * 0.5 * (fr.positive.epsilon + fr.negative.epsilon)
    else:
        width = 1e-3
    return _smoothstep(0.5 + ctx["v"] / (2.0 * width))


def _branch_params(fr: StribeckFriction, v):
    """Direction-blended Stribeck parameters and saturation, as in StribeckFriction.force."""
    lam = _direction_weight({"v": v, "friction_model": fr})
    br = lambda n: lam * getattr(fr.positive, n) + (1 - lam) * getattr(fr.negative, n)
    eps = br("epsilon")
    sat = _soft_saturate(v / eps, fr.corner)
    return {n: br(n) for n in ("F_sf", "F_cf", "C_vf", "xdot_s", "delta")}, sat


class FrictionalLag(AbstractEffect):
    """Friction memory in gross sliding: the Stribeck (velocity-weakening) term of Eq 4.7 is
    evaluated at a lagged velocity q, the signed velocity through a second-order lag
    b q'' + a q' + q = v (``tau_s`` = a in s, the lag's equivalent delay; ``tau2_s2`` = b in
    s^2), the Coulomb and viscous parts and the sign at the present velocity. Armstrong-
    Helouvry's frictional memory evaluates the Stribeck term at v(t - tau_L) (Armstrong-
    Helouvry 1991, the seven-parameter model; Hess and Soom 1990 measured it as a lag); a
    delay's low-order forms are the first-order lag (b = 0) and the second-order ones (a
    critically damped pair of lags tau: a = 2 tau, b = tau^2). Lagging the signed velocity
    takes q through zero after a reversal, as the delayed velocity does (a lag of the speed
    |v| never returns to the static level there).

    Written with the floor F = ``_TAU_FLOOR`` (0.2 ms) as A = a + F, B = b + F A, so the
    state equations q' = r, r' = (v - q - A r) / B stay regular at b = 0 (a first-order lag
    of ~a behind a parasitic one of ~F) and at the null a = b = 0 (two lags of ~F)."""

    tau_s: Array = eqx.field(converter=jnp.asarray, default=0.0)
    tau2_s2: Array = eqx.field(converter=jnp.asarray, default=0.0)
    name: ClassVar[str] = "frictional_lag"
    parameters: ClassVar[dict] = {"tau_s": ("nonneg", 1e-2), "tau2_s2": ("nonneg", 1e-5)}
    null: ClassVar[dict] = {"tau_s": 0.0, "tau2_s2": 0.0}
    # a 10 ms delay, overdamped between a first-order lag and a critically damped pair (zeta
    # 1.6: lags of 8.9 and 1.1 ms)
    probe: ClassVar[dict] = {"tau_s": 0.01, "tau2_s2": 1e-5}
    configurations: ClassVar[tuple] = ("cylinder_free", "cylinder_driven")
    regimes: ClassVar[tuple] = ("acceleration", "deceleration", "velocity reversal")

    time_field: ClassVar[str] = "tau_s"

    def resolved(self) -> bool:
        """Resolved if the equivalent delay a or the period scale sqrt(b) reaches
        ``_TAU_FLOOR``."""
        return _second_order_resolved(self.tau_s, self.tau2_s2)

    def _coefficients(self):
        A = self.tau_s + _TAU_FLOOR
        return A, self.tau2_s2 + _TAU_FLOOR * A

    def derived(self) -> dict:
        """Natural frequency ``f_n_hz`` = 1 / (2 pi sqrt(B)) and damping ratio ``zeta`` =
        A / (2 sqrt(B)) of the lag as integrated (floor included), and where it is damped at
        least critically the time constants of its two real lags (``T1_s`` >= ``T2_s``)."""
        A, B = (float(c) for c in self._coefficients())
        out = {"f_n_hz": 1.0 / (2.0 * float(jnp.pi) * B**0.5), "zeta": A / (2.0 * B**0.5)}
        if A * A >= 4.0 * B:
            root = (A * A - 4.0 * B) ** 0.5
            out |= {"T1_s": (A + root) / 2.0, "T2_s": (A - root) / 2.0}
        return out

    def n_states(self, configuration):
        return 2 if configuration in self.configurations else 0

    def state_scale(self, configuration):
        # q in m/s; r = q' in m/s^2 (0.1 m/s over 10 ms)
        return jnp.asarray([0.1, 10.0])[: self.n_states(configuration)]

    def initial_state(self, configuration, ctx):
        return jnp.stack([jnp.asarray(ctx["v"], float), jnp.zeros(())])[: self.n_states(configuration)]

    def state_rate(self, z, ctx):
        A, B = self._coefficients()
        return jnp.stack([z[1], (ctx["v"] - z[0] - A * z[1]) / B])

    def friction(self, f, z, ctx):
        fr = ctx["friction_model"]
        if not isinstance(fr, StribeckFriction):
            raise TypeError("frictional_lag augments the Stribeck friction model")
        p, sat = _branch_params(fr, ctx["v"])
        strib = lambda s: (p["F_sf"] - p["F_cf"]) * jnp.exp(-((s / p["xdot_s"]) ** p["delta"]))
        return f + ctx["friction_scale"] * sat * (strib(_speed(z[0])) - strib(_speed(ctx["v"])))


class Presliding(AbstractEffect):
    """Pre-sliding compliance: a fraction ``phi`` (0-1) of the Coulomb force is carried by a
    Dahl element (Dahl 1968, in its force form) in place of Eq 4.8's linear regularisation, so
    the seal deflects elastically at reversal and rest instead of creeping.

    The element's force F_d = phi F_ref s (F_ref the mean of the two directions' F_c) follows
    dF_d/dt = phi k (v - |v| F_d / (phi F_c(v))): initial stiffness phi k (``k_N_m`` in N/m),
    saturating at phi F_c of the direction of motion. Written so, F_d is continuous through a
    reversal and only its saturation level switches with the direction. (The normalised form
    F_d = phi F_c(v) w jumped by phi (F_c+ - F_c-) at every reversal: measured against a rig
    whose seal is three such elements, whole-test x MAE of the 2 Hz free-rod sine 78 um
    with the rig's own elements mapped in, 11 um in the force form.)"""

    phi: Array = eqx.field(converter=jnp.asarray, default=0.0)
    k_N_m: Array = eqx.field(converter=jnp.asarray, default=2e5)
    name: ClassVar[str] = "presliding"
    parameters: ClassVar[dict] = {"phi": ("clip01", 1.0), "k_N_m": ("log", 1e5)}
    null: ClassVar[dict] = {"phi": 0.0, "k_N_m": 2e5}
    probe: ClassVar[dict] = {"phi": 0.3, "k_N_m": 2e5}
    # The whole Coulomb force in one element (Dahl's own model) at the probe's stiffness times
    # 1/2, 1, 2 and 4: the presliding distance F_c / k sets where the element's hysteresis
    # falls, and the fit does not travel between basins from a start at the wrong one
    # (measured on a rig with three elements, from the thesis values: phi 1 started at k 1e6
    # fitted 8 118 at k 1.04e6, started at 4e5 fitted 4 441 at 4.1e5; at the rig's nominal
    # parameters, k 2e5 left the windowed loss at 19 414, 4e5 at 5 997, the probe at 35 229).
    starts: ClassVar[tuple] = tuple({"phi": 1.0, "k_N_m": 2e5 * f} for f in (0.5, 1.0, 2.0, 4.0))
    configurations: ClassVar[tuple] = ("cylinder_free", "cylinder_driven")
    regimes: ClassVar[tuple] = ("velocity reversal", "rest")

    def n_states(self, configuration):
        return 1 if configuration in self.configurations else 0

    def initial_state(self, configuration, ctx):
        # On a sliding rod the element starts saturated, where the regularised Coulomb term is
        # (s = sat(v / epsilon) F_c(v) / F_ref), as a multiple-shooting window often starts:
        # from s = 0 such a window would start with phi of its Coulomb force missing. On a
        # free rod at rest it starts carrying the pressure load F_p (Eq 4.3) up to its
        # capacity, s_rest = F_p / ((phi F_ref)^4 + F_p^4)^(1/4) (a smooth clip): a seal
        # holding a stuck rod is loaded, and on a rod pressed into an end stop it is saturated
        # in the direction of the load, as the motion that brought it there left it. From
        # s = 0 a window starting at rest would let the rod spring by F_p / (phi k) at t0.
        # s = s_slide + (1 - sat^2) s_rest blends the two; the effect's force still vanishes
        # at phi = 0.
        fr = ctx["friction_model"]
        p, sat = _branch_params(fr, ctx["v"])
        f_ref = _coulomb_reference(fr)
        s = sat * p["F_cf"] / f_ref
        if configuration == "cylinder_free" and "piston_force" in ctx:
            f_p = ctx["piston_force"]
            cap = self.phi * f_ref
            s = s + (1.0 - sat**2) * f_p / (cap**4 + f_p**4 + 1e-24) ** 0.25
        return jnp.reshape(s, (1,))[: self.n_states(configuration)]

    def state_rate(self, z, ctx):
        fr = ctx["friction_model"]
        p, _ = _branch_params(fr, ctx["v"])
        v = ctx["v"]
        return (self.k_N_m * (v / _coulomb_reference(fr) - _speed(v) * z[0] / p["F_cf"]))[None]

    def friction(self, f, z, ctx):
        fr = ctx["friction_model"]
        p, sat = _branch_params(fr, ctx["v"])
        return f + self.phi * ctx["friction_scale"] * (_coulomb_reference(fr) * z[0] - p["F_cf"] * sat)


def _coulomb_reference(fr) -> Array:
    """F_ref (N): the mean of the two directions' Coulomb levels, the presliding element's
    force unit."""
    return 0.5 * (fr.positive.F_cf + fr.negative.F_cf)


class PressureDependentFriction(AbstractEffect):
    """Seal friction growing with chamber pressure: F_f x (1 + kappa(v) p_g / 5 bar), p_g the
    mean gauge pressure of the chambers, kappa = (kappa_+, kappa_-) per direction of motion
    (dimensionless, signed), blended across v = 0 as the Stribeck branches are. A lip seal is
    pressed against its counterface by the pressure behind it, so the two directions need not
    grow alike (measured on the Zillen seal recordings: 1 to 7 bar raised the fitted Coulomb
    level from 5.0 to 12.2 N in one direction and left the other at 2.9-3.1 N)."""

    kappa: Array = eqx.field(converter=jnp.asarray, default_factory=lambda: jnp.zeros(2))
    name: ClassVar[str] = "pressure_dependent_friction"
    parameters: ClassVar[dict] = {"kappa": ("affine0", 0.1)}
    null: ClassVar[dict] = {"kappa": [0.0, 0.0]}
    probe: ClassVar[dict] = {"kappa": [0.1, 0.1]}
    configurations: ClassVar[tuple] = ("cylinder_free", "cylinder_driven")
    regimes: ClassVar[tuple] = ("high pressure", "low pressure")

    def __check_init__(self):
        if jnp.shape(self.kappa) != (2,):
            raise ValueError(f"pressure_dependent_friction: kappa must be (kappa_+, kappa_-), got shape "
                             f"{jnp.shape(self.kappa)}")

    def friction_scale(self, ctx):
        p_g = 0.5 * (ctx["p_A"] + ctx["p_B"]) - P_ATM
        lam = _direction_weight(ctx)
        return 1.0 + (lam * self.kappa[0] + (1.0 - lam) * self.kappa[1]) * p_g / 5e5


class PositionDependentFriction(AbstractEffect):
    """Friction varying along the stroke: F_f x (1 + sum_k c_k h_k(x)), h_k the C1 hat
    functions of a 7-node table over the stroke (``c`` dimensionless)."""

    c: Array = eqx.field(converter=jnp.asarray, default_factory=lambda: jnp.zeros(7))
    name: ClassVar[str] = "position_dependent_friction"
    parameters: ClassVar[dict] = {"c": ("affine0", 0.1)}
    null: ClassVar[dict] = {"c": [0.0] * 7}
    probe: ClassVar[dict] = {"c": [0.05] * 7}
    configurations: ClassVar[tuple] = ("cylinder_free", "cylinder_driven")
    regimes: ClassVar[tuple] = ("mid-stroke", "near a stroke end")

    def friction_scale(self, ctx):
        from .valve import interp_c1_rounded

        half = 0.5 * ctx["stroke"]
        grid = jnp.linspace(-half, half, self.c.shape[0])
        return 1.0 + interp_c1_rounded(ctx["x"], grid, self.c, corner=0.1 * (grid[1] - grid[0]))


def _second_order_response(a, b, t):
    """State-transition matrix exp(A t) = [[phi11, phi12], [phi21, phi22]] of the spool's
    error dynamics b e'' + a e' + e = 0 (state (e, e'), A = [[0, 1], [-1/b, -a/b]]),
    elementwise in t >= 0.

    Three branches, each evaluated on safe inputs so that the unselected ones give finite
    values and gradients: overdamped (a^2 > 4 b) from the two real poles p1 (slow) and p2,
    both exponents <= 0 (no overflow of cosh) and written in the ratio p1 / p2 = 4 b / (a +
    sqrt(a^2 - 4 b))^2, so that b -> 0 (a first-order lag, p2 -> -inf) is smooth; underdamped
    from e^{-mu t} (cos, sin), mu = a / (2 b); and, where the half-difference of the poles
    times t is below 1e-2 (about critical damping), the series of cosh(d t) and sinh(d t) / d
    in q = d^2 t^2 to q^2 (truncation ~ q^3 / 720 < 1e-15)."""
    r = a * a - 4.0 * b
    q = r * t * t / (4.0 * b * b)
    series = jnp.abs(q) < 1e-4
    over = (r > 0) & ~series
    under = (r < 0) & ~series
    # Overdamped: p1 = -2 / (a + sqrt r) without cancellation, p2 = -(a + sqrt r) / (2 b).
    sr = jnp.sqrt(jnp.where(r > 0, r, a * a))
    rho = 4.0 * b / (a + sr) ** 2
    t_o = jnp.where(over, t, 0.0)
    e1, e2 = jnp.exp(-2.0 * t_o / (a + sr)), jnp.exp(-(a + sr) * t_o / (2.0 * b))
    half = (a + sr) / (2.0 * sr)  # 1 / (1 - rho)
    over_phi = ((e1 - rho * e2) * half, b * (e1 - e2) / sr, -(e1 - e2) / sr, (e2 - rho * e1) * half)
    # Underdamped (damped frequency g = sqrt(-r) / (2 b)) and near-critical: exp(A t) =
    # e^{-mu t} [C I + S (A + mu I)], C = cos(g t) or the series of cosh, S = sin(g t) / g or sinh's.
    mu = a / (2.0 * b)
    decay = jnp.exp(-mu * t)
    g = jnp.sqrt(jnp.where(r < 0, -r, 4.0 * b)) / (2.0 * b)
    t_u = jnp.where(under, t, 0.0)
    q_s = jnp.where(series, q, 0.0)
    cc = jnp.where(under, jnp.cos(g * t_u), 1.0 + q_s / 2.0 + q_s * q_s / 24.0)
    ss = jnp.where(under, jnp.sin(g * t_u) / g, t * (1.0 + q_s / 6.0 + q_s * q_s / 120.0))
    osc_phi = (decay * (cc + mu * ss), decay * ss, -decay * ss / b, decay * (cc - mu * ss))
    return tuple(jnp.where(over, o, s) for o, s in zip(over_phi, osc_phi))


class ValveSpoolDynamics(AbstractEffect):
    """Spool dynamics: the tables are read at a command u_s that follows the held command u
    through the second-order lag of a mass-spring-damper spool, b u_s'' + a u_s' + u_s = u
    (a = 2 zeta / omega_n: ``tau_s`` in s, the lag's equivalent delay; b = 1 / omega_n^2:
    ``tau2_s2`` in s^2), the usual model of a proportional valve's spool (e.g. Richer and
    Hurmuzlu 2000, part I). b = 0 is a first-order lag of tau_s, a = b = 0 the nominal model.

    For a zero-order-hold command the lag has a closed form in each hold period k: the error
    e = u_s - u_k and its rate evolve by the 2x2 matrix exponential
    (:func:`_second_order_response`), with the state at the start of every period from a scan
    over the periods (:meth:`prepare`): no state, no stiffness. The coefficients are read as
    a + 1e-20 s and b + 1e-60 s^2, overdamped and far faster than the solver's 1e-16 s step
    past each jump at the null, and smooth in b through 0 (the derivative there is the
    first-order term the score reads)."""

    tau_s: Array = eqx.field(converter=jnp.asarray, default=0.0)
    tau2_s2: Array = eqx.field(converter=jnp.asarray, default=0.0)
    name: ClassVar[str] = "valve_spool_dynamics"
    parameters: ClassVar[dict] = {"tau_s": ("nonneg", 1e-2), "tau2_s2": ("nonneg", 1e-5)}
    null: ClassVar[dict] = {"tau_s": 0.0, "tau2_s2": 0.0}
    # zeta 0.71 at omega_n = 1 / 3.5 ms (45 Hz)
    probe: ClassVar[dict] = {"tau_s": 0.005, "tau2_s2": 1.225e-5}
    configurations: ClassVar[tuple] = ("vessel", "cylinder_fixed", "cylinder_free")
    regimes: ClassVar[tuple] = ("command step",)

    time_field: ClassVar[str] = "tau_s"

    def resolved(self) -> bool:
        """Resolved if the equivalent delay or the period scale 1/omega_n = sqrt(b) reaches
        ``_TAU_FLOOR`` (an undamped spool has a = 0)."""
        return _second_order_resolved(self.tau_s, self.tau2_s2)

    def _coefficients(self):
        return self.tau_s + 1e-20, self.tau2_s2 + 1e-60

    def derived(self) -> dict:
        """Natural frequency ``f_n_hz`` = 1 / (2 pi sqrt(b)) and damping ratio ``zeta`` =
        a / (2 sqrt(b)) (absent for a first-order lag, b = 0)."""
        b = float(self.tau2_s2)
        if b <= 0.0:
            return {}
        return {"f_n_hz": 1.0 / (2.0 * float(jnp.pi) * b**0.5), "zeta": float(self.tau_s) / (2.0 * b**0.5)}

    def prepare(self, inputs):
        """(e, e') at the start of every hold period, e = u_s - u_k."""
        import jax

        a, b = self._coefficients()
        th, uh = inputs.t_hold, inputs.u_hold
        phi = _second_order_response(a, b, jnp.diff(th))

        def step(s, k):
            e = phi[0][k] * s[0] + phi[1][k] * s[1]
            v = phi[2][k] * s[0] + phi[3][k] * s[1]
            nxt = jnp.stack([e + uh[k] - uh[k + 1], v])
            return nxt, nxt

        _, rest = jax.lax.scan(step, jnp.zeros(2, dtype=uh.dtype), jnp.arange(th.shape[0] - 1))
        return jnp.concatenate([jnp.zeros((1, 2), dtype=uh.dtype), rest])

    def command(self, u, z, ctx):
        inputs, s = ctx["inputs"], ctx["aux"][self.name]
        a, b = self._coefficients()
        k = inputs.hold_index(ctx["t"])
        dt = jnp.maximum(ctx["t"] - inputs.delay - inputs.t_hold[k], 0.0)
        phi = _second_order_response(a, b, dt)
        return u + phi[0] * s[k, 0] + phi[1] * s[k, 1]


class ValveNullOffset(AbstractEffect):
    """The valve is closed at u_neutral + ``offset_V`` rather than at its tables' neutral."""

    offset_V: Array = eqx.field(converter=jnp.asarray, default=0.0)
    name: ClassVar[str] = "valve_null_offset"
    parameters: ClassVar[dict] = {"offset_V": ("affine0", 0.1)}
    null: ClassVar[dict] = {"offset_V": 0.0}
    probe: ClassVar[dict] = {"offset_V": 0.02}
    # Offsets of either sign over a decade, beside the probe: the tables' entries near the
    # neutral command absorb part of an offset, and a fit released from one magnitude stays
    # in its basin (measured on a rig with a 0.01 V offset, from the probe's 0.02 V: stopped
    # at 0.0188 V, loss 15 036 against the nominal 26 654 and a noise floor near 2 400).
    starts: ClassVar[tuple] = tuple({"offset_V": s * m} for m in (0.005, 0.01, 0.04) for s in (1.0, -1.0)) + (
        {"offset_V": -0.02},)
    configurations: ClassVar[tuple] = ("vessel", "cylinder_fixed", "cylinder_free")
    regimes: ClassVar[tuple] = ("small opening",)

    def command(self, u, z, ctx):
        return u - self.offset_V


class ValveLeakage(AbstractEffect):
    """Laminar leakage across the spool lands at every command: G (kg/(s Pa)) times the
    pressure difference, inlet -> load across the inlet land and load -> atmosphere across the
    exhaust land. Two flows, in opposite directions: the load charges through one (alpha_in
    of Eq 4.4) and discharges through the other (alpha_ex), as through the valve's own paths;
    their net as one flow would take one exponent for both and move the pressure at which
    they balance: (alpha_in p_in + alpha_ex P_a) / (alpha_in + alpha_ex), 4.51 bar for Table
    I.1's 1.4 and 1.0 and a 7 bar inlet, against (p_in + P_a) / 2 = 4.01 bar."""

    G_kg_s_Pa: Array = eqx.field(converter=jnp.asarray, default=0.0)
    name: ClassVar[str] = "valve_leakage"
    parameters: ClassVar[dict] = {"G_kg_s_Pa": ("nonneg", 1e-11)}
    null: ClassVar[dict] = {"G_kg_s_Pa": 0.0}
    probe: ClassVar[dict] = {"G_kg_s_Pa": 5e-12}
    configurations: ClassVar[tuple] = ("vessel", "cylinder_fixed", "cylinder_free")
    regimes: ClassVar[tuple] = ("small opening", "rest")

    def extra_flows(self, ctx):
        return {ld: (self.G_kg_s_Pa * (ctx["p_in"] - ctx[f"p_{ld}"]), -self.G_kg_s_Pa * (ctx[f"p_{ld}"] - P_ATM))
                for ld in ctx["loads"]}


class PistonLeakage(AbstractEffect):
    """Laminar leakage past the piston seal, G_AB (p_A - p_B) from A to B, and past the rod
    seal, G_rod (p_B - P_a) out of B (kg/(s Pa))."""

    G_AB_kg_s_Pa: Array = eqx.field(converter=jnp.asarray, default=0.0)
    G_rod_kg_s_Pa: Array = eqx.field(converter=jnp.asarray, default=0.0)
    name: ClassVar[str] = "piston_leakage"
    parameters: ClassVar[dict] = {"G_AB_kg_s_Pa": ("nonneg", 1e-11), "G_rod_kg_s_Pa": ("nonneg", 1e-11)}
    null: ClassVar[dict] = {"G_AB_kg_s_Pa": 0.0, "G_rod_kg_s_Pa": 0.0}
    probe: ClassVar[dict] = {"G_AB_kg_s_Pa": 5e-12, "G_rod_kg_s_Pa": 2e-12}
    configurations: ClassVar[tuple] = ("cylinder_fixed", "cylinder_free")
    regimes: ClassVar[tuple] = ("rest", "small opening")

    def extra_flows(self, ctx):
        m_ab = self.G_AB_kg_s_Pa * (ctx["p_A"] - ctx["p_B"])
        return {"A": -m_ab, "B": (m_ab, -self.G_rod_kg_s_Pa * (ctx["p_B"] - P_ATM))}


def _lag_time_constant(tau):
    """The time constant (s) a lag state follows at: T = sqrt(tau^2 + floor^2), floor
    ``_TUBE_FLOOR``, so a lag of tau -> 0 keeps the explicit solver's steps above ~2 ms."""
    return jnp.sqrt(tau**2 + _TUBE_FLOOR**2)


class TubeDynamics(AbstractEffect):
    """A tube between valve port and load, lumped as its first mode (the lumped
    resistance-capacitance form of Richer and Hurmuzlu's line model): a resistance and a
    capacitive lag.

    - Resistance: the valve sees the port pressure P_t = P + R m, m the valve's net flow into
      the load evaluated at P (one explicit correction), so charging and exhausting flows both
      fall short of the nominal ones at high flow (``R_Pa_s_kg`` in Pa s/kg).
    - Lag: the gas the valve delivers fills the tube's volume before it reaches the load, so
      the flow into the load follows the valve's through a first-order lag of the line's time
      constant tau = R_t C_t (``tau_s`` in s; C_t = V_t / (R T) the tube's capacitance).

    The lag acts on the inflow and on the exhaust flow apart (a state q each per load), so
    each keeps its sign and Eq 4.4's exponent of its direction. A lag's state with a time
    constant tau -> 0 is stiff for the explicit solver; here q follows its flow m at
    T = sqrt(tau^2 + floor^2) (floor ``_TUBE_FLOOR``, 2 ms) and the load receives
    m + (q - m) tau / T. That is m exactly at tau = 0 (the nominal model, the states only ride
    along), m - tau dm/dt to first order in tau (the lag's own first-order term, so the score
    at the null is the lag's), the same mass deficit tau Dm after a flow step as a lag of tau,
    and a lag of tau for tau >> floor; steps of the solver stay above ~the floor. The tube's
    volume itself is in the load's dead volume, a nominal parameter."""

    R_Pa_s_kg: Array = eqx.field(converter=jnp.asarray, default=0.0)
    tau_s: Array = eqx.field(converter=jnp.asarray, default=0.0)
    name: ClassVar[str] = "tube_dynamics"
    parameters: ClassVar[dict] = {"R_Pa_s_kg": ("nonneg", 1e6), "tau_s": ("nonneg", 1e-2)}
    null: ClassVar[dict] = {"R_Pa_s_kg": 0.0, "tau_s": 0.0}
    probe: ClassVar[dict] = {"R_Pa_s_kg": 1e6, "tau_s": 0.002}
    configurations: ClassVar[tuple] = ("vessel", "cylinder_fixed", "cylinder_free")
    regimes: ClassVar[tuple] = ("large opening", "command step")

    def n_states(self, configuration):
        return 2 * len(LOADS[configuration]) if configuration in self.configurations else 0

    def state_scale(self, configuration):
        return jnp.full((self.n_states(configuration),), 0.1)  # kg/s

    def port_pressure(self, load, p, m_net, ctx):
        return p + self.R_Pa_s_kg * m_net

    def flow_into_load(self, load, parts, z, ctx):
        k = 2 * ctx["loads"].index(load)
        w = self.tau_s / _lag_time_constant(self.tau_s)
        m_in, m_ex = parts[0], -parts[1]
        return [m_in + (z[k] - m_in) * w, -(m_ex + (z[k + 1] - m_ex) * w)] + list(parts[2:])

    def state_rate(self, z, ctx):
        m = jnp.stack([f for ld in ctx["loads"] for f in (ctx[f"m_in_{ld}"], ctx[f"m_ex_{ld}"])])
        return (m - z) / _lag_time_constant(self.tau_s)


class SupplyPressureDroop(AbstractEffect):
    """The valve's inlet pressure sags below the measured supply under the flow the valve
    draws, through a supply line lumped as a restriction ahead of a small volume V_s at the
    valve's inlet (a resistance-capacitance line, the form of :class:`TubeDynamics`).

    The restriction's pressure drop at the valve's inflow m (at the inlet pressure) follows
    the two-term law of a line's losses, s = R m + K m^2 (Forchheimer): ``R`` (Pa s/kg) the
    laminar part and a pressure regulator's droop, ``K`` (Pa s^2/kg^2) the turbulent part of
    an orifice, fitting or hose, K = 1 / (2 rho A^2) for an orifice of area A (any orifice's
    flow goes as the square root of a small pressure drop). The volume ``V_s_m3`` (m^3)
    buffers it: the sag q is a state, p_in = p_s - q, from the inlet volume's mass balance
    C dp_in/dt = m_line - m (Eq 4.4 at the isothermal capacitance C = V_s / (R_air T)), which
    linearised in the line's flow reads q' = (s(m) - q) / (C R_d), R_d = ds/dm at the line's
    own flow = sqrt(R^2 + 4 K q) (the slope of s at the flow that drops q). The lag is
    therefore not a constant: a turbulent line answers a small flow fast and a large one
    slowly (1.6 ms at 2 g/s and 16 ms at 20 g/s for 1.2e-5 m^2 and 80 cm^3; a constant lag
    fitted to such a line doubled the vessel tests' misfit and read K at 0.6x). It is taken at
    T = sqrt((C R_d)^2 + floor^2) (floor ``_TUBE_FLOOR``, 2 ms: a lag of 2 ms is below what
    200 Hz data resolve, and keeps the state off the explicit solver's stiffness).
    Because s is read at the flow the valve draws at p_in, the sag limits itself: it vanishes
    as a load fills to supply, and can never exceed the available pressure drop (a sag
    computed from the flow drawn at the measured supply, an explicit form of session 31,
    held a vessel charged at full opening 1.4 bar below supply for good)."""

    R_Pa_s_kg: Array = eqx.field(converter=jnp.asarray, default=0.0)
    K_Pa_s2_kg2: Array = eqx.field(converter=jnp.asarray, default=0.0)
    V_s_m3: Array = eqx.field(converter=jnp.asarray, default=0.0)
    name: ClassVar[str] = "supply_pressure_droop"
    parameters: ClassVar[dict] = {"R_Pa_s_kg": ("nonneg", 1e6), "K_Pa_s2_kg2": ("nonneg", 1e8),
                                  "V_s_m3": ("nonneg", 1e-4)}
    null: ClassVar[dict] = {"R_Pa_s_kg": 0.0, "K_Pa_s2_kg2": 0.0, "V_s_m3": 0.0}
    probe: ClassVar[dict] = {"R_Pa_s_kg": 1e6, "K_Pa_s2_kg2": 1e8, "V_s_m3": 5e-5}
    configurations: ClassVar[tuple] = ("vessel", "cylinder_fixed", "cylinder_free")
    regimes: ClassVar[tuple] = ("large opening", "choked", "command step")

    def n_states(self, configuration):
        return 1 if configuration in self.configurations else 0

    def state_scale(self, configuration):
        return jnp.full((self.n_states(configuration),), 1e4)  # Pa

    def inlet_pressure(self, p_in, z, ctx):
        return p_in - z[0]

    def lag_time_constant(self, q):
        """The line's lag T (s) at a sag ``q`` (Pa): sqrt((C R_d(q))^2 + floor^2)."""
        # The 1e6 (R_d >= 1e3 Pa s/kg, far below any line's) keeps the root's slope finite at
        # the null R = K = q = 0.
        r_d = jnp.sqrt(self.R_Pa_s_kg**2 + 4.0 * self.K_Pa_s2_kg2 * jnp.maximum(q, 0.0) + 1e6)
        return _lag_time_constant(self.V_s_m3 / (R_AIR * T_REF) * r_d)

    def state_rate(self, z, ctx):
        m = jnp.maximum(sum(ctx[f"m_in_{ld}"] for ld in ctx["loads"]), 0.0)
        return ((self.R_Pa_s_kg + self.K_Pa_s2_kg2 * m) * m - z) / self.lag_time_constant(z[0])

    def derived(self) -> dict:
        """The orifice area of the turbulent part, A = 1 / sqrt(2 rho K) at the supply's
        density for 6 bar gauge (``A_s_m2``, m^2), the sag at 10 g/s (``sag_10g_s_Pa``) and
        the line's lag there (``tau_10g_s_s``, s: C R_d with R_d = R + 2 K m)."""
        k, r = float(self.K_Pa_s2_kg2), float(self.R_Pa_s_kg)
        out = {"sag_10g_s_Pa": r * 0.01 + k * 1e-4,
               "tau_10g_s_s": float(self.V_s_m3) / (R_AIR * T_REF) * (r + 2.0 * k * 0.01)}
        if k > 0:
            out["A_s_m2"] = (2.0 * 7e5 / (R_AIR * T_REF) * k) ** -0.5
        return out


class WallHeatTransfer(AbstractEffect):
    """Wall heat exchange: the gas temperature excess theta = T/T_0 - 1 of each load follows
    dtheta/dt = (gamma - 1) m_net R T_0 / (P V) - h theta (adiabatic heating by inflow,
    relaxation at rate ``h_1_s`` in 1/s), and the pressure relaxes with it, dP/dt gets
    -P h theta. h = 0 is the nominal polytropic model of Eq 4.4."""

    h_1_s: Array = eqx.field(converter=jnp.asarray, default=0.0)
    name: ClassVar[str] = "heat_transfer"
    parameters: ClassVar[dict] = {"h_1_s": ("nonneg", 1.0)}
    null: ClassVar[dict] = {"h_1_s": 0.0}
    probe: ClassVar[dict] = {"h_1_s": 0.5}
    configurations: ClassVar[tuple] = ("vessel", "cylinder_fixed", "cylinder_free")
    regimes: ClassVar[tuple] = ("rest after a command step", "large opening")

    def n_states(self, configuration):
        return len(LOADS[configuration]) if configuration in self.configurations else 0

    def state_scale(self, configuration):
        return jnp.full((self.n_states(configuration),), 0.1)

    def pressure_rate(self, load, dp, z, ctx):
        theta = z[ctx["loads"].index(load)]
        return dp - ctx[f"p_{load}"] * self.h_1_s * theta

    def state_rate(self, z, ctx):
        gamma = 1.4
        rate = jnp.stack([(gamma - 1.0) * ctx[f"m_net_{ld}"] * R_AIR * T_REF / (ctx[f"p_{ld}"] * ctx[f"V_{ld}"])
                          for ld in ctx["loads"]])
        return rate - self.h_1_s * z


#: Signals a sensor-delay candidate may shift, in the order of its ``delay_s`` field.
DELAY_SIGNALS = ("p_vessel", "p_A", "p_B", "x", "F")


class SensorDelay(AbstractEffect):
    """Each sensor channel may lag: the reported signal is y(t - d_k), linearly interpolated on
    the sample grid (``delay_s`` in s, one per signal of :data:`DELAY_SIGNALS`)."""

    delay_s: Array = eqx.field(converter=jnp.asarray, default_factory=lambda: jnp.zeros(len(DELAY_SIGNALS)))
    name: ClassVar[str] = "sensor_delay"
    parameters: ClassVar[dict] = {"delay_s": ("nonneg", 1e-2)}
    null: ClassVar[dict] = {"delay_s": [0.0] * len(DELAY_SIGNALS)}
    probe: ClassVar[dict] = {"delay_s": [0.002] * len(DELAY_SIGNALS)}
    configurations: ClassVar[tuple] = ("vessel", "cylinder_fixed", "cylinder_free", "cylinder_driven")
    regimes: ClassVar[tuple] = ("command step", "fast change")

    time_field: ClassVar[str] = "delay_s"

    def relevant_entries(self, field, configuration):
        # A driven rod's pressures are inputs read through the sensors: every channel counts.
        if configuration == "cylinder_driven":
            return None
        return np.array([name in SIGNALS[configuration] for name in DELAY_SIGNALS])

    def observe(self, t, signals):
        return self._shift(t, signals, -1.0)

    def unobserve(self, t, signals):
        # The state at t is reported at t + d. Before the first sample a delayed sensor
        # reports history no window simulates: the state at a window's start is the
        # recording d later, not its first sample.
        return self._shift(t, signals, 1.0)

    def _shift(self, t, signals, sign):
        out = dict(signals)
        # Batches pad shorter tests by repeating their last time: those knots (only) are
        # nudged apart so the interpolation never sees repeated knots; nudging every knot moved
        # a charging vessel's pressure by 0.75 Pa at the null.
        repeated = jnp.concatenate([jnp.zeros(1), (t[1:] <= t[:-1]).astype(t.dtype)])
        t_safe = t + 1e-9 * jnp.cumsum(repeated)
        for k, name in enumerate(DELAY_SIGNALS):
            if name in out:
                out[name] = jnp.interp(t + sign * self.delay_s[k], t_safe, out[name])
        return out


class SensorOffsets(AbstractEffect):
    """Constant offsets of the sensors (a nuisance of every model, not a vocabulary effect):
    the reported signal is y + o (Pa for pressures, m for x, N for F). Gauge transducers,
    LVDTs and load cells are zeroed by hand, so a recording carries a bias per channel that no
    physics explains; without these a candidate that mimics a bias would be 'discovered'.
    The supply transducer is an input: the valve is fed from p_s,measured - o_p_supply (a
    vessel charged to supply settles there, one discharged to atmosphere does not, which tells
    the two offsets apart)."""

    o_p_vessel: Array = eqx.field(converter=jnp.asarray, default=0.0)
    o_p_A: Array = eqx.field(converter=jnp.asarray, default=0.0)
    o_p_B: Array = eqx.field(converter=jnp.asarray, default=0.0)
    o_x: Array = eqx.field(converter=jnp.asarray, default=0.0)
    o_F: Array = eqx.field(converter=jnp.asarray, default=0.0)
    o_p_supply: Array = eqx.field(converter=jnp.asarray, default=0.0)
    name: ClassVar[str] = "sensor_offsets"
    parameters: ClassVar[dict] = {"o_p_vessel": ("affine0", 1e3), "o_p_A": ("affine0", 1e3),
                                  "o_p_B": ("affine0", 1e3), "o_x": ("affine0", 1e-4), "o_F": ("affine0", 1.0),
                                  "o_p_supply": ("affine0", 1e3)}
    null: ClassVar[dict] = {k: 0.0 for k in ("o_p_vessel", "o_p_A", "o_p_B", "o_x", "o_F", "o_p_supply")}
    probe: ClassVar[dict] = null
    configurations: ClassVar[tuple] = ("vessel", "cylinder_fixed", "cylinder_free", "cylinder_driven")

    def relevant_entries(self, field, configuration):
        if configuration == "cylinder_driven" or field == "o_p_supply":
            return None
        return np.array(field[2:] in SIGNALS[configuration])

    def supply_pressure(self, p_s):
        return p_s - self.o_p_supply

    def observe(self, t, signals):
        out = dict(signals)
        for name in ("p_vessel", "p_A", "p_B", "x", "F"):
            if name in out:
                out[name] = out[name] + getattr(self, f"o_{name}")
        return out

    # No unobserve: a window still starts from the offset reading, so the window-state prior
    # (a few noise levels per window) holds the offsets near zero. Subtracting them there too
    # left them to the dynamics alone, where the p_A and p_B offsets trade against a valve
    # null offset on the fixed rod's balances: on a rig with a +12 mV null offset and a 5 ms
    # p_B delay the null offset then read 4.4 mV and was rejected (12.0 mV and accepted with
    # them kept, at 56246ca). Offsets beyond a few noise levels want an explicit prior.


#: The candidate library, one class per vocabulary effect.
LIBRARY = {cls.name: cls for cls in (FrictionalLag, Presliding, PressureDependentFriction,
                                     PositionDependentFriction, ValveSpoolDynamics, ValveNullOffset,
                                     ValveLeakage, PistonLeakage, TubeDynamics, SupplyPressureDroop,
                                     WallHeatTransfer, SensorDelay)}


def make_effect(name: str, values: dict | None = None) -> AbstractEffect:
    """A candidate at its null (``values`` overrides fields, SI)."""
    if name not in LIBRARY:
        raise ValueError(f"unknown effect {name!r}; known: {sorted(LIBRARY)}")
    cls = LIBRARY[name]
    kw = {**cls.null, **(values or {})}
    return cls(**{k: jnp.asarray(v, dtype=float) for k, v in kw.items()})
