"""The proportional 5/3 flow-control valve (Festo MPYE, thesis sections 4.4 and 4.6).

Each of the four flow paths (channel A or B, inlet from the supply or exhaust to the
atmosphere) is an orifice whose parameters A_eff, b, a and beta are lookup tables over the
command u (0-10 V, 0.2 V grid), linearly interpolated in u as in the thesis's Simulink
lookup tables (section 4.4.2), bent within +-5 mV of each node for smoothness but read
exactly at the nodes (:func:`interp_c1`). The tables are trainable arrays.

Orientation (Table I.3): u < 5 V connects B to the supply and A to the exhaust; u > 5 V
connects A to the supply and B to the exhaust.
"""

import csv
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike

from .flow import (AbstractDischargeCoefficient, AbstractFlowFunction, ConstantCd,
                   ExtendedFlow, ISO1989Flow, PugiCd, TheoreticalFlow, orifice_mass_flow)
from .gas import P_ATM, P_CR
from .thesis import thesis_data_dir, thesis_scalars

PATHS = ("A_inlet", "A_exhaust", "B_inlet", "B_exhaust")
U_GRID = tuple(round(0.2 * i, 10) for i in range(51))

#: The 12 appendix I variants: (flow function, discharge coefficient) -> (inlet, exhaust) tables.
THESIS_TABLES = {
    ("theoretical", "constant"): ("table_I_4_theoretical_constcd_inlet.csv", "table_I_5_theoretical_constcd_exhaust.csv"),
    ("theoretical", "pugi"): ("table_I_6_theoretical_varcd_inlet.csv", "table_I_7_theoretical_varcd_exhaust.csv"),
    ("iso1989", "constant"): ("table_I_8_iso_constcd_inlet.csv", "table_I_9_iso_constcd_exhaust.csv"),
    ("iso1989", "pugi"): ("table_I_10_iso_varcd_inlet.csv", "table_I_11_iso_varcd_exhaust.csv"),
    ("extended", "constant"): ("table_I_12_extended_constcd_inlet.csv", "table_I_13_extended_constcd_exhaust.csv"),
    ("extended", "pugi"): ("table_I_14_extended_varcd_inlet.csv", "table_I_15_extended_varcd_exhaust.csv"),
}


#: Half-width (V) of the band either side of each node over which the linear interpolation's
#: corner is bent. The protocols' commands sit on the nodes (Table H.2's levels are the
#: 0.2 V grid), so the bend passes through the node values: rounding about the node moved
#: the value read there by (m_r - m_l) corner / 4, and a vessel settled 213 Pa from a rig that
#: reads its tables linearly (experiments/independent_rig.py; see README).
INTERP_CORNER = 5e-3


def _nearest_node(u, grid, values):
    """Offset s = u - u_k from the nearest node k of the uniform ``grid``, the value there and
    the slopes of the segments left and right of it (zero beyond the grid's ends), and the
    linear interpolation v_k + s m (m = m_l for s < 0, else m_r). Everything is taken from k
    and s, so that the segment read and the side of the node agree even where rounding puts
    u a hair off the node (5.6 / 0.2 = 27.999999999999996)."""
    u = jnp.asarray(u, dtype=float)
    values = jnp.asarray(values)
    n = grid.shape[0]
    du = grid[1] - grid[0]
    k = jnp.clip(jnp.round((u - grid[0]) / du).astype(int), 0, n - 1)
    v_k = values[..., k]
    m_l = jnp.where(k > 0, v_k - values[..., jnp.maximum(k - 1, 0)], 0.0) / du
    m_r = jnp.where(k < n - 1, values[..., jnp.minimum(k + 1, n - 1)] - v_k, 0.0) / du
    s = u - grid[k]
    return s, v_k, m_l, m_r, v_k + s * jnp.where(s < 0.0, m_l, m_r)


def interp_c1(u: ArrayLike, grid: Array, values: Array, corner: float = INTERP_CORNER) -> Array:
    """Linear interpolation of ``values`` (..., n) on the uniform ``grid`` (n,) (clamped at its
    ends), made C2 in ``u`` by bending it within +-``corner`` of each node so that it passes
    through the node's value with the slope m* = minmod(m_l, m_r) (the smaller of the two
    segment slopes, zero at an extremum, as in monotone Hermite interpolation, Fritsch &
    Carlson 1980) and no curvature: the side whose slope is m* stays linear, the other is bent
    by (m* - m) corner q(|s| / corner) sign(s), q(z) = z (1 - z)^3 (1 + 3 z) (q'(0) = 1,
    q''(0) = 0, q = q' = q'' = 0 at z = 1). So the table values are read exactly at the
    nodes (where the protocols' commands sit), the result is linear more than ``corner`` from
    any node, stays within its neighbours' values (monotone where the table is: a closed
    orifice's zero area is not undershot) and its slope within 1.52x the steeper segment's.
    A constant added to every value is added to the result. Leading axes of ``values`` are
    tables read at the same ``u`` (one index computation)."""
    s, _, m_l, m_r, lin = _nearest_node(u, grid, values)
    m_star = jnp.where(m_l * m_r > 0.0, jnp.where(jnp.abs(m_l) < jnp.abs(m_r), m_l, m_r), 0.0)
    left = s < 0.0
    z = jnp.minimum(jnp.where(left, -s, s) / corner, 1.0)  # |s| / corner, slope 1 at s = 0
    q = z * (1.0 - z) ** 3 * (1.0 + 3.0 * z)
    return lin + jnp.where(left, m_l - m_star, m_star - m_r) * corner * q


def interp_c1_rounded(u: ArrayLike, grid: Array, values: Array, corner: float) -> Array:
    """Linear interpolation of ``values`` (..., n) on the uniform ``grid`` (n,) (clamped at its
    ends) with each corner rounded by a quadratic over +-``corner`` about the node: C1 in ``u``
    and linear in ``values`` (a weighted sum of C1 hat functions), but off the node's value by
    (m_r - m_l) corner / 4 at the node. For a table that is a basis expansion (the
    position-dependent friction's); a table read at its nodes wants :func:`interp_c1`."""
    s, v_k, m_l, m_r, lin = _nearest_node(u, grid, values)
    rounded = v_k + 0.5 * (m_l + m_r) * s + (m_r - m_l) / (4.0 * corner) * (s * s + corner**2)
    return jnp.where(jnp.abs(s) < corner, rounded, lin)


class OrificeTable(eqx.Module):
    """Lookup tables of one flow path over the command grid: effective area A_eff (m^2),
    critical pressure ratio b, cracking pressure ratio a and subsonic index beta."""

    A_eff: Array
    b: Array
    a: Array
    beta: Array

    def at(self, u: ArrayLike, u_grid: Array) -> tuple[Array, Array, Array, Array]:
        """Parameters at command ``u`` (V): linear interpolation, exact at the nodes and bent
        beside them to C2 (:func:`interp_c1`), clamped at the grid ends."""
        out = interp_c1(u, u_grid, jnp.stack([self.A_eff, self.b, self.a, self.beta]))
        return out[0], out[1], out[2], out[3]

    @classmethod
    def closed(cls, n: int = len(U_GRID)) -> "OrificeTable":
        return cls(jnp.zeros(n), jnp.full(n, P_CR), jnp.ones(n), jnp.full(n, 0.5))


class Valve(eqx.Module):
    """Proportional valve: four orifice tables, a flow function and a discharge coefficient.

    ``u_neutral`` (V, trainable) is the command at which the valve is closed; the tables are
    given for the nominal neutral ``u_nominal`` = 5 V and are shifted by
    ``u_neutral - u_nominal`` (the thesis observed 5.1 V, section 4.4.1; its identified tables
    already contain that offset, so the default is 5 V).
    """

    A_inlet: OrificeTable
    A_exhaust: OrificeTable
    B_inlet: OrificeTable
    B_exhaust: OrificeTable
    u_grid: Array
    u_neutral: Array
    flow: AbstractFlowFunction
    cd: AbstractDischargeCoefficient
    u_nominal: float = eqx.field(static=True, default=5.0)

    def tables(self) -> dict[str, OrificeTable]:
        return {name: getattr(self, name) for name in PATHS}

    def path_flow(self, path: str, u: ArrayLike, p_up: ArrayLike, p_down: ArrayLike) -> Array:
        """Signed mass flow (kg/s) from ``p_up``'s node to ``p_down``'s through one path."""
        return self._flow(getattr(self, path), u, p_up, p_down)

    def _table_command(self, u):
        """The command the tables are read at: u shifted by the neutral's offset (V)."""
        return u - (self.u_neutral - self.u_nominal)

    def _flow(self, table: OrificeTable, u, p_up, p_down) -> Array:
        return self._orifice(table.at(self._table_command(u), self.u_grid), p_up, p_down)

    def _orifice(self, params, p_up, p_down) -> Array:
        """Flow of one path from its parameters: (A_eff, b, a, beta), or a row of
        :meth:`path_parameters` (with the flow function's knots after them)."""
        area, b, a, beta = params[0], params[1], params[2], params[3]
        knots = params[4:] if not isinstance(params, tuple) and params.shape[0] > 4 else None
        return orifice_mass_flow(self.flow, self.cd, area, p_up, p_down, b, a, beta, knots=knots)

    def path_parameters(self, u: ArrayLike, knots: bool = False) -> Array:
        """Table parameters (A_eff, b, a, beta) of the four paths (A inlet, A exhaust, B inlet,
        B exhaust) at command ``u`` (V): shape (..., 4, 4) for ``u`` of shape (...). With
        ``knots``, each path's row goes on with the flow function's constants of those
        parameters (:meth:`AbstractFlowFunction.knots`): (..., 4, 4 + n)."""
        u = jnp.asarray(u, dtype=float)
        if u.ndim:
            return jax.vmap(lambda uu: self.path_parameters(uu, knots))(u)
        tabs = jnp.stack([jnp.stack([t.A_eff, t.b, t.a, t.beta]) for t in
                          (self.A_inlet, self.A_exhaust, self.B_inlet, self.B_exhaust)])
        out = interp_c1(self._table_command(u), self.u_grid, tabs)  # (path, column)
        if knots:
            out = jnp.concatenate([out, self.flow.knots(out[:, 1], out[:, 2], out[:, 3])], axis=-1)
        return out

    def channel_flows(self, channel: ArrayLike, u: ArrayLike, p_supply: ArrayLike,
                      p_chamber: ArrayLike, p_atm: ArrayLike = P_ATM, params: Array | None = None
                      ) -> tuple[Array, Array]:
        """(inlet flow supply -> chamber, exhaust flow chamber -> atmosphere), kg/s, signed, for
        channel 0 (A) or 1 (B). ``channel`` may be traced, so A and B tests batch together:
        then the four paths' tables are read at once and the channel's values selected before
        the two flows are evaluated (the tables themselves stay unbatched under ``vmap``).
        ``params``: :meth:`path_parameters` at ``u``, if already read (then ``u`` is unused)."""
        if params is None and isinstance(channel, (int, np.integer)):
            inlet, exhaust = (self.A_inlet, self.A_exhaust) if channel == 0 else (self.B_inlet, self.B_exhaust)
            return self._flow(inlet, u, p_supply, p_chamber), self._flow(exhaust, u, p_chamber, p_atm)
        vals = self.path_parameters(u) if params is None else params
        if isinstance(channel, (int, np.integer)):
            return (self._orifice(vals[2 * channel], p_supply, p_chamber),
                    self._orifice(vals[2 * channel + 1], p_chamber, p_atm))
        is_a = jnp.asarray(channel) == 0
        inlet = jnp.where(is_a, vals[0], vals[2])
        exhaust = jnp.where(is_a, vals[1], vals[3])
        return self._orifice(inlet, p_supply, p_chamber), self._orifice(exhaust, p_chamber, p_atm)


def _read_table_csv(path: Path) -> dict[str, dict[str, np.ndarray]]:
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    u = np.array([float(r["u_V"]) for r in rows])
    if not np.allclose(u, U_GRID):
        raise ValueError(f"{path}: command grid u_V is not 0..10 V in 0.2 V steps")
    out = {}
    for ch in "AB":
        out[ch] = {key: np.array([float(r[f"{ch}_{col}"]) for r in rows])
                   for key, col in (("A_eff", "Aeff_m2"), ("b", "b"), ("a", "a"), ("beta", "beta"))}
    return out


def thesis_valve(flow_function: str = "extended", discharge: str = "constant",
                 cd_value: float | None = None, **flow_kwargs) -> Valve:
    """The valve with one of the appendix I table variants (Tables I.4-I.15).

    ``flow_function``: theoretical | iso1989 | extended | iso2013 (iso2013 starts from the
    1989 tables, subsonic index = beta, zero cracking pressure); ``discharge``: constant | pugi.
    """
    from .flow import ISO2013Flow

    key = ("iso1989" if flow_function == "iso2013" else flow_function, discharge)
    if key not in THESIS_TABLES:
        raise ValueError(f"no thesis tables for flow function {flow_function!r} with discharge "
                         f"coefficient {discharge!r}; choose from {sorted(THESIS_TABLES)}")
    inlet_file, exhaust_file = THESIS_TABLES[key]
    inlet = _read_table_csv(thesis_data_dir() / inlet_file)
    exhaust = _read_table_csv(thesis_data_dir() / exhaust_file)
    flows = {"theoretical": TheoreticalFlow, "iso1989": ISO1989Flow, "extended": ExtendedFlow,
             "iso2013": ISO2013Flow}
    flow = flows[flow_function](**flow_kwargs)
    if discharge == "constant":
        cd = ConstantCd(thesis_scalars()["valve_table_I_3"]["Cd_festo"] if cd_value is None else cd_value)
    else:
        cd = PugiCd()

    def table(d):
        return OrificeTable(*(jnp.asarray(d[k]) for k in ("A_eff", "b", "a", "beta")))

    return Valve(A_inlet=table(inlet["A"]), A_exhaust=table(exhaust["A"]),
                 B_inlet=table(inlet["B"]), B_exhaust=table(exhaust["B"]),
                 u_grid=jnp.asarray(U_GRID), u_neutral=jnp.asarray(5.0), flow=flow, cd=cd)


def _segment_area(d: np.ndarray, radius: float) -> np.ndarray:
    """Area of the part of a circle of ``radius`` beyond a chord at distance ``d`` from its
    centre (d = R: closed, d = -R: fully open)."""
    d = np.clip(d, -radius, radius)
    return radius**2 * np.arccos(d / radius) - d * np.sqrt(radius**2 - d**2)


def geometric_valve(D_h: float = 0.01, w_sp: float = 0.01, n_h: int = 2, u_b: float = 5.0,
                    flow_function: str = "extended", cd_value: float = 0.575) -> Valve:
    """Valve tables from the geometric orifice model of appendix G (Eq G.1, G.2).

    Spool position x_sp = 2 w_sp (u - u_b)/u_b (Eq G.2); the exposed area of each of the n_h
    circular ports of diameter D_h is the circular segment beyond the spool land at distance
    w_sp - x_sp (inlet A / exhaust B) or w_sp + x_sp (exhaust A / inlet B) from the port's
    centre. (The extracted Eq G.1 prints D_h^2 atan(...) where the segment area needs
    (D_h^2/2) atan(...) = R^2 acos(d/R); this implements the segment area, which reaches
    n_h pi D_h^2/4 when fully open.) b = 0.528, a = 1, beta = 0.5 everywhere.
    """
    u = np.asarray(U_GRID)
    x_sp = 2.0 * w_sp * (u - u_b) / u_b
    radius = D_h / 2.0
    open_pos = n_h * _segment_area(w_sp - x_sp, radius)   # A inlet, B exhaust
    open_neg = n_h * _segment_area(w_sp + x_sp, radius)   # A exhaust, B inlet
    n = len(u)

    def table(area):
        return OrificeTable(jnp.asarray(area), jnp.full(n, P_CR), jnp.ones(n), jnp.full(n, 0.5))

    flows = {"theoretical": TheoreticalFlow, "iso1989": ISO1989Flow, "extended": ExtendedFlow}
    return Valve(A_inlet=table(open_pos), A_exhaust=table(open_neg), B_inlet=table(open_neg),
                 B_exhaust=table(open_pos), u_grid=jnp.asarray(U_GRID), u_neutral=jnp.asarray(float(u_b)),
                 flow=flows[flow_function](), cd=ConstantCd(cd_value))


__all__ = ["OrificeTable", "Valve", "thesis_valve", "geometric_valve", "PATHS", "U_GRID"]
