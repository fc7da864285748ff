"""Compressible flow through an orifice (thesis section 4.4, Eq 4.10-4.19).

The mass flow of Eq 4.13 is

    m_dot = A_eff * Cd(r) * psi(P_u, P_d) * P_u * sqrt(2 / (R T_u)),   r = P_d / P_u,

with a flow function ``psi`` (theoretical Eq 4.12, ISO 6358:1989 Eq 4.17, extended Eq 4.19,
ISO 6358-1:2013) and a discharge coefficient ``Cd`` (constant, or Pugi's Eq 4.14). Every flow
function returns ``psi`` normalised so that the same Eq 4.13 applies: its choked value is the
theoretical ``psi_choked`` = 0.4842, so that A_eff keeps the meaning of an area.

Smoothing (deliberate, so that gradients are finite everywhere):

* near the zero-flow ratio ``r0`` (``a`` for the extended function, 1 otherwise) the
  ``sqrt``-like subsonic branch has an infinite slope; over the last ``laminar_band`` of
  pressure ratio it is replaced by the C1 quadratic in ``r0 - r`` that matches value and slope
  at ``r0 - laminar_band`` and is zero at ``r0`` (a laminar-like, linear approach to
  equilibrium instead of a finite-time one);
* the cut-off at ``r0`` itself is rounded over ``cutoff_width`` with a C1 cubic, so the flow
  is exactly zero beyond ``r0`` and C1 across it;
* at the choked/subsonic boundary ``r = b`` all the functions here are already C1.
"""

import abc
from typing import ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike

from .gas import GAMMA, PSI_CHOKED, P_CR, R_AIR, RHO_REF, T_REF

_DEFAULT_LAMINAR_BAND = 1e-3
_DEFAULT_CUTOFF_WIDTH = 1e-4


def _soft_positive(d: Array, width: float) -> Array:
    """C1 ramp: 0 for d <= 0, d for d >= width, cubic 2 d^2/w - d^3/w^2 in between."""
    dc = jnp.clip(d, 0.0, width)
    cubic = 2.0 * dc**2 / width - dc**3 / width**2
    return jnp.where(d >= width, d, cubic)


def _knot(f, r0: Array, band: Array) -> tuple[Array, Array]:
    """(c1, c2) of :func:`_regularised`'s quadratic c1 d + c2 d^2 in d = r0 - r, matching value
    and slope of ``f`` at ``r0 - band``: constants of an orifice's table parameters."""
    rb = r0 - band
    f0, df = jax.jvp(f, (rb,), (jnp.ones_like(rb),))
    s0 = -df  # slope in d = r0 - r, positive
    c2 = (s0 * band - f0) / band**2
    c1 = (2.0 * f0 - s0 * band) / band
    return c1, c2


def _regularised(f, r: Array, r0: Array, band: Array, width: float, knot=None) -> Array:
    """``f(r)`` for ``r <= r0 - band``; C1 quadratic to zero at ``r0``; zero beyond ``r0``.

    ``f`` must be finite with a finite derivative at ``r0 - band`` and decrease to zero at
    ``r0`` like a square root (the subsonic branch of every flow function here). ``knot``:
    :func:`_knot`'s (c1, c2), if already computed.
    """
    rb = r0 - band
    c1, c2 = _knot(f, r0, band) if knot is None else knot
    d = _soft_positive(r0 - r, width)
    quad = c1 * d + c2 * d**2
    return jnp.where(r <= rb, f(jnp.minimum(r, rb)), quad)


class AbstractDischargeCoefficient(eqx.Module):
    """Discharge coefficient Cd of Eq 4.13 as a function of the pressure ratio r = P_d/P_u."""

    name: ClassVar[str]

    @abc.abstractmethod
    def __call__(self, r: ArrayLike) -> Array:
        """Cd at pressure ratio ``r`` (dimensionless)."""


class ConstantCd(AbstractDischargeCoefficient):
    """Constant discharge coefficient; trainable. Default: Festo's 0.575 (Table I.3)."""

    value: Array = eqx.field(converter=jnp.asarray, default=0.575)
    name: ClassVar[str] = "constant"

    def __call__(self, r: ArrayLike) -> Array:
        return self.value * jnp.ones_like(jnp.asarray(r, dtype=float))


class PugiCd(AbstractDischargeCoefficient):
    """Pugi et al. (2004) pressure-ratio discharge coefficient, Eq 4.14 (errata item 2):

    Cd(r) = 0.8414 - 0.1001 r + 0.8415 r^2 - 3.9 r^3 + 4.001 r^4 - 1.6827 r^5.

    The coefficients are a trainable array (ascending powers of r).
    """

    coefficients: Array = eqx.field(
        converter=jnp.asarray,
        default=(0.8414, -0.1001, 0.8415, -3.9, 4.001, -1.6827),
    )
    name: ClassVar[str] = "pugi"

    def __call__(self, r: ArrayLike) -> Array:
        r = jnp.asarray(r, dtype=float)
        return jnp.polyval(self.coefficients[::-1], r)


class AbstractFlowFunction(eqx.Module):
    """A flow function psi: the dimensionless factor of Eq 4.13.

    Subclasses implement :meth:`psi` for upstream pressure ``p_u`` >= downstream ``p_d``
    (Pa, absolute) and the orifice's table parameters ``b`` (critical pressure ratio),
    ``a`` (cracking pressure ratio) and ``beta`` (subsonic index); a model ignores the
    parameters it does not have.
    """

    name: ClassVar[str]
    #: Which orifice-table columns the model uses, i.e. which are identified (Table 4.2);
    #: the others are held at their table values.
    table_parameters: ClassVar[tuple[str, ...]] = ("A_eff", "b", "a", "beta")
    laminar_band: float = eqx.field(static=True, default=_DEFAULT_LAMINAR_BAND, kw_only=True)
    cutoff_width: float = eqx.field(static=True, default=_DEFAULT_CUTOFF_WIDTH, kw_only=True)

    @abc.abstractmethod
    def psi(self, p_u: ArrayLike, p_d: ArrayLike, b: ArrayLike, a: ArrayLike,
            beta: ArrayLike) -> Array:
        """Flow function (dimensionless, >= 0) for p_u >= p_d. A model with :meth:`knots`
        takes them as ``psi(..., knots=...)``."""

    def knots(self, b: ArrayLike, a: ArrayLike, beta: ArrayLike) -> Array:
        """What :meth:`psi` computes from an orifice's table parameters alone (shape (..., n);
        here n = 0, none), so that a simulation computes it once per held command instead of
        at every evaluation of the rates (:meth:`kneeid.Valve.path_parameters`)."""
        return jnp.zeros(jnp.shape(b) + (0,))


def _ellipse_raw(b, a, beta):
    """psi_choked * (1 - ((r - b)/(a - b))^2)^beta for r > b, psi_choked below: Eq 4.19 with the
    square restored (errata item 1), before the regularisation near ``a``."""
    def raw(rr):
        s = jnp.maximum(rr - b, 0.0) / (a - b)
        return PSI_CHOKED * (1.0 - s**2) ** beta

    return raw


def _ellipse_knots(b, a, beta, band) -> Array:
    """What :func:`_ellipse_psi` computes from the table parameters alone, (..., 4): the
    zero-flow ratio a (clipped), the laminar band and the band's quadratic (c1, c2)."""
    b = jnp.asarray(b, dtype=float)
    # a lies in (b, 1]: a > 1 would give flow at equal pressures. Clipped in value with the
    # gradient passed straight through, so that at a = 1 (most tables' large openings) the
    # derivative is the one-sided one from inside, not the half that a plain clip gives.
    a = jnp.asarray(a, dtype=float)
    a = a + jax.lax.stop_gradient(jnp.clip(a, b + 1e-4, 1.0) - a)
    band = jnp.minimum(band, 0.25 * (a - b))
    c1, c2 = _knot(_ellipse_raw(b, a, beta), a, band)
    return jnp.stack(jnp.broadcast_arrays(a, band, c1, c2), axis=-1)


def _ellipse_psi(r, b, a, beta, band, width, knots=None):
    """psi_choked * (1 - ((r - b)/(a - b))^2)^beta for b < r <= a, psi_choked for r <= b and
    0 for r > a: Eq 4.19 with the square restored (errata item 1), regularised near ``a``.
    ``knots``: :func:`_ellipse_knots` of the same parameters, if already computed."""
    b = jnp.asarray(b, dtype=float)
    knots = _ellipse_knots(b, a, beta, band) if knots is None else knots
    a, band = knots[..., 0], knots[..., 1]
    return _regularised(_ellipse_raw(b, a, beta), jnp.asarray(r, dtype=float), a, band, width,
                        (knots[..., 2], knots[..., 3]))


class TheoreticalFlow(AbstractFlowFunction):
    """Saint-Venant--Wantzel flow function with a choked plateau, Eq 4.11-4.12.

    psi = psi_choked for r <= P_cr = 0.528, else sqrt(gamma/(gamma-1) (r^(2/gamma) -
    r^((gamma+1)/gamma))). ``b``, ``a`` and ``beta`` are ignored.
    """

    name: ClassVar[str] = "theoretical"
    table_parameters: ClassVar[tuple[str, ...]] = ("A_eff",)

    def psi(self, p_u, p_d, b=None, a=None, beta=None):
        r = jnp.asarray(p_d, dtype=float) / jnp.asarray(p_u, dtype=float)
        k = GAMMA / (GAMMA - 1.0)

        def raw(rr):
            rr = jnp.maximum(rr, P_CR)
            return jnp.sqrt(k * (rr ** (2.0 / GAMMA) - rr ** ((GAMMA + 1.0) / GAMMA)))

        return _regularised(raw, r, jnp.ones_like(r), jnp.asarray(self.laminar_band),
                            self.cutoff_width)


class ISO1989Flow(AbstractFlowFunction):
    """ISO 6358:1989 flow function (Eq 4.16-4.17, square restored per errata item 1), in the
    mass-flow form of Eq 4.13: psi = psi_choked * sqrt(1 - ((r - b)/(1 - b))^2) for r > b.

    Uses ``b``; ``a`` = 1 and ``beta`` = 1/2 are fixed (Table 4.2)."""

    name: ClassVar[str] = "iso1989"
    table_parameters: ClassVar[tuple[str, ...]] = ("A_eff", "b")

    def knots(self, b, a=None, beta=None):
        b = jnp.asarray(b, dtype=float)
        return _ellipse_knots(b, jnp.ones_like(b), 0.5, self.laminar_band)

    def psi(self, p_u, p_d, b, a=None, beta=None, knots=None):
        r = jnp.asarray(p_d, dtype=float) / jnp.asarray(p_u, dtype=float)
        return _ellipse_psi(r, b, jnp.ones_like(r), 0.5, self.laminar_band, self.cutoff_width, knots)


class ExtendedFlow(AbstractFlowFunction):
    """Extended flow function of Harris et al. (2011), Eq 4.19 with the square restored
    (errata item 1): psi_choked * (1 - ((r - b)/(a - b))^2)^beta for b < r <= a, zero for
    r > a. Uses ``b``, ``a`` and ``beta``."""

    name: ClassVar[str] = "extended"

    def knots(self, b, a, beta):
        return _ellipse_knots(b, a, beta, self.laminar_band)

    def psi(self, p_u, p_d, b, a, beta, knots=None):
        r = jnp.asarray(p_d, dtype=float) / jnp.asarray(p_u, dtype=float)
        return _ellipse_psi(r, b, a, beta, self.laminar_band, self.cutoff_width, knots)


class ISO2013Flow(AbstractFlowFunction):
    """ISO 6358-1:2013 flow-rate characteristic with subsonic index m and cracking pressure.

    Form chosen (errata item 6): the cracking pressure ``dp_c`` lowers the effective upstream
    pressure to p_1' = p_u - dp_c, and with r' = p_d / p_1'

        q_m = C rho_0 p_1' sqrt(T_0/T_1) [1 - ((r' - b)/(1 - b))^2]^m   (b < r' <= 1),
        q_m = C rho_0 p_1' sqrt(T_0/T_1)                               (r' <= b),

    zero for p_d >= p_1'. Converted to Eq 4.13 through Eq 4.15 this is
    psi = (p_1'/p_u) * psi_choked * [...]^m. The subsonic index m is the table's ``beta``;
    ``a`` is ignored; ``cracking_pressure`` (Pa) is a trainable scalar. With dp_c = 0 and
    m = 1/2 it is the 1989 form.
    """

    cracking_pressure: Array = eqx.field(converter=jnp.asarray, default=0.0)
    name: ClassVar[str] = "iso2013"
    table_parameters: ClassVar[tuple[str, ...]] = ("A_eff", "b", "beta")

    def knots(self, b, a=None, beta=0.5):
        b = jnp.asarray(b, dtype=float)
        return _ellipse_knots(b, jnp.ones_like(b), beta, self.laminar_band)

    def psi(self, p_u, p_d, b, a=None, beta=0.5, knots=None):
        p_u = jnp.asarray(p_u, dtype=float)
        p_1 = jnp.maximum(p_u - self.cracking_pressure, 1.0)
        r = jnp.asarray(p_d, dtype=float) / p_1
        core = _ellipse_psi(r, b, jnp.ones_like(r), beta, self.laminar_band, self.cutoff_width, knots)
        return (p_1 / p_u) * core


def orifice_mass_flow(flow: AbstractFlowFunction, cd: AbstractDischargeCoefficient,
                      area: ArrayLike, p_1: ArrayLike, p_2: ArrayLike, b: ArrayLike = P_CR,
                      a: ArrayLike = 1.0, beta: ArrayLike = 0.5,
                      temperature: ArrayLike = T_REF, knots: Array | None = None) -> Array:
    """Signed mass flow (kg/s) from node 1 to node 2 through an orifice, Eq 4.13.

    ``area`` is the effective area A_eff (m^2), pressures absolute (Pa), ``temperature`` the
    upstream gas temperature (K). Positive when air flows from 1 to 2. ``knots``:
    ``flow.knots(b, a, beta)``, if already computed (None or empty: computed here).
    """
    p_1 = jnp.asarray(p_1, dtype=float)
    p_2 = jnp.asarray(p_2, dtype=float)
    forward = p_1 >= p_2
    p_u = jnp.where(forward, p_1, p_2)
    p_d = jnp.where(forward, p_2, p_1)
    r = p_d / p_u
    if knots is None or knots.shape[-1] == 0:
        psi = flow.psi(p_u, p_d, b, a, beta)
    else:
        psi = flow.psi(p_u, p_d, b, a, beta, knots=knots)
    m = area * cd(r) * psi * p_u * jnp.sqrt(2.0 / (R_AIR * temperature))
    return jnp.where(forward, m, -m)


_CONDUCTANCE_FACTOR = (GAMMA / (R_AIR * T_REF) * (2.0 / (GAMMA + 1.0)) ** ((GAMMA + 1.0) / (GAMMA - 1.0))) ** 0.5


def sonic_conductance(area: ArrayLike, cd: ArrayLike) -> Array:
    """ISO 6358 sonic conductance C (m^3/(s Pa)) of an orifice of area A and Cd, Eq 4.15."""
    return jnp.asarray(cd) * jnp.asarray(area) / RHO_REF * _CONDUCTANCE_FACTOR


def effective_area(conductance: ArrayLike, cd: ArrayLike) -> Array:
    """Inverse of Eq 4.15: the area A (m^2) with sonic conductance C and discharge Cd."""
    return jnp.asarray(conductance) * RHO_REF / (_CONDUCTANCE_FACTOR * jnp.asarray(cd))


FLOW_FUNCTIONS = {cls.name: cls for cls in (TheoreticalFlow, ISO1989Flow, ExtendedFlow, ISO2013Flow)}
DISCHARGE_COEFFICIENTS = {cls.name: cls for cls in (ConstantCd, PugiCd)}
