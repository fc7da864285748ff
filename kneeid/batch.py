"""From recorded tests to simulation inputs, and batches of them for ``jax.vmap``.

:func:`inputs_from_test` turns one recorded :class:`~kneeid.recording.Test` into
:class:`~kneeid.circuit.TestInputs`: the command reconstructed as held at the control rate
(zero-order hold, the median of the samples in each period), the supply pressure with its
noise removed (:func:`supply_estimate`), the initial state from the first samples,
tube volume and delay from the test's tube attributes. :func:`stack` pads tests of one
configuration to a common length and stacks them; the returned mask marks real samples.
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from .circuit import SIGNALS, TestInputs, make_inputs
from .gas import P_ATM
from .recording import Test
from .signals import wavelet_denoise
from .tube import transport_delay, tube_volume


def held_command(t: np.ndarray, u: np.ndarray, control_rate_hz: float) -> tuple[np.ndarray, np.ndarray]:
    """(t_hold, u_hold): the command per control period, the median of its samples. Periods
    are aligned with the start of capture (t = 0), where the rig's clock starts."""
    t = np.asarray(t, dtype=float)
    period = 1.0 / control_rate_hz
    origin = np.floor(t[0] / period + 1e-9) * period if t[0] >= 0 else t[0]
    k = np.floor((t - origin) / period + 1e-9).astype(int)
    n = int(k[-1]) + 1
    order = np.argsort(k, kind="stable")
    bounds = np.searchsorted(k[order], np.arange(n + 1))
    u_hold = np.empty(n)
    last = float(u[0])
    for i in range(n):
        a, b = bounds[i], bounds[i + 1]
        last = float(np.median(u[order[a:b]])) if b > a else last
        u_hold[i] = last
    return origin + np.arange(n) * period, u_hold


#: The attribute of a test whose ``p_supply`` already is :func:`supply_estimate`'s (a window
#: cut from a whole test: estimated over the whole test, then cut).
SUPPLY_ESTIMATED = "p_supply_estimated"


def supply_estimate(test: Test) -> np.ndarray | None:
    """The supply pressure (Pa) the model is fed: the recorded ``p_supply`` denoised
    (:func:`kneeid.signals.wavelet_denoise`), or as it is where :data:`SUPPLY_ESTIMATED` says
    it already was; None without one.

    Not a moving average: the valve's inlet path closes at the cracking ratio, r = a (Eq 4.19),
    so a chamber held against the supply through a small opening fills to a p_s and follows
    every upward excursion of p_s but no downward one. Fed the supply with its noise, a
    model's resting chamber ratchets up on the noise peaks: on a rig with a constant 7 bar
    supply and 200 Pa of sensor noise, recorded at 200 Hz and averaged over one control
    period (3 samples) as before, the friction tests' resting chambers sat up to 247 Pa
    above the same model fed the constant (worst 0.5 s mean), and x was 4.4 um off (median
    MAE); denoised, 13 Pa and 0.1 um. Real changes of the supply (a regulator's ripple, a sag
    under the valve's draw) stand out of the noise and are kept where they do."""
    d = test.data
    if "p_supply" not in d:
        return None
    if test.attrs.get(SUPPLY_ESTIMATED):
        return np.asarray(d["p_supply"], dtype=float)
    return wavelet_denoise(d["p_supply"])


def with_supply_estimate(test: Test) -> Test:
    """``test`` with its ``p_supply`` replaced by :func:`supply_estimate`'s, marked so, for
    cutting into windows (a copy; ``test`` is not changed)."""
    if "p_supply" not in test.data or test.attrs.get(SUPPLY_ESTIMATED):
        return test
    return dataclasses.replace(test, attrs={**test.attrs, SUPPLY_ESTIMATED: True},
                               data={**test.data, "p_supply": supply_estimate(test)})


def inputs_from_test(test: Test) -> TestInputs:
    """Simulation inputs for one recorded test (any configuration)."""
    a, d = test.attrs, test.data
    t = d["t"]
    conf = a["configuration"]
    fs = 1.0 / float(np.median(np.diff(t)))
    fc = float(a.get("control_rate_hz", fs))
    if "u" in d:
        t_hold, u_hold = held_command(t, d["u"], fc)
    else:
        t_hold, u_hold = np.array([t[0]]), np.array([5.0])
    p_supply = supply_estimate(test)
    first = lambda name, default: float(d[name][0]) if name in d else default
    if conf == "vessel":
        initial = [first("p_vessel", P_ATM), P_ATM, 0.0]
    else:
        initial = [first("p_A", P_ATM), first("p_B", P_ATM), first("x", 0.0)]
    length = float(a.get("tube_length_m", 0.0) or 0.0)
    diameter = float(a.get("tube_inner_diameter_m", 0.0) or 0.0)
    kw = {}
    if conf == "cylinder_driven":
        kw = dict(x_drive=d["x"], p_A_drive=d["p_A"], p_B_drive=d.get("p_B"),
                  piston_area=float(a["piston_area_m2"]), rod_area=float(a.get("rod_area_m2", 0.0)),
                  driven_mass=float(a.get("moving_mass_kg", 0.0)))
    return make_inputs(t, u_hold, t_hold, p_supply, channel=0 if a.get("channel", "A") == "A" else 1,
                       volume=float(a.get("vessel_volume_m3", 0.0)), initial=initial,
                       x_fixed=float(a.get("x_fixed_m", 0.0)), delay=transport_delay(length),
                       tube_volume=tube_volume(length, diameter), **kw)


def measured(test: Test) -> dict:
    """The recorded signals a simulation of this test predicts."""
    return {k: test.data[k] for k in SIGNALS[test.configuration] if k in test.data}


def _pad(x: np.ndarray, n: int, mode: str) -> np.ndarray:
    x = np.asarray(x)
    if x.shape[0] == n:
        return x
    if mode == "time":
        dt = x[-1] - x[-2]
        return np.concatenate([x, x[-1] + dt * np.arange(1, n - x.shape[0] + 1)])
    return np.concatenate([x, np.full(n - x.shape[0], x[-1])])


def stack(inputs: list[TestInputs], hold_time: bool = False) -> tuple[TestInputs, np.ndarray]:
    """Pad a list of inputs of one configuration to common lengths and stack them for ``vmap``.
    Returns (batched inputs, mask of shape (n_tests, N) with True on real samples).

    The sample times are padded on at the sampling interval (the solve runs on past the test
    end), or with ``hold_time`` by repeating the last time: each test's solve then ends at its
    own last sample and the padding costs only the saving of copies of its final state."""
    n = max(int(i.t.shape[0]) for i in inputs)
    k = max(int(i.u_hold.shape[0]) for i in inputs)
    padded, masks = [], []
    uniform = all(i.uniform for i in inputs)  # a static field: one value for the batch
    for i in inputs:
        m = int(i.t.shape[0])
        fields = {"uniform": uniform}
        for name in TestInputs.__dataclass_fields__:
            if name == "uniform":
                continue
            v = np.asarray(getattr(i, name))
            if v.ndim == 1 and name in ("t",):
                v = _pad(v, n, "edge" if hold_time else "time")
            elif v.ndim == 1 and name == "t_hold":
                v = _pad(v, k, "time")
            elif v.ndim == 1 and name == "u_hold":
                v = _pad(v, k, "edge")
            elif v.ndim == 1 and name != "initial":
                v = _pad(v, n, "edge")
            fields[name] = jnp.asarray(v)
        padded.append(TestInputs(**fields))
        masks.append(np.arange(n) < m)
    return jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *padded), np.stack(masks)


#: Narrowest batch that :func:`map_tests` vectorises. A vmapped adaptive solve steps every
#: member until the slowest is done and vectorises a few lanes poorly: per vessel test, over
#: single calls, vmap cost 1.28 / 0.97 / 0.87 / 0.56x at 2 / 4 / 8 / 16 tests, lax.map
#: 0.76 / 0.74 / 0.72 / 0.69x (benchmarks/results/report.md, section batching, 2026-12-17).
VECTORISE_FROM = 16


def map_tests(fn, vectorise_from: int = VECTORISE_FROM):
    """``fn(shared, member)`` over a stacked batch of members (leading axis): ``jax.vmap``
    from ``vectorise_from`` members on, below that ``jax.lax.map``, each member solved on its
    own (no lockstep) within one compiled call (one member: ``fn`` itself). The width is a
    static shape, so the choice is made when tracing; under :func:`over_devices` it is each
    device's share."""

    def call(shared, batch):
        n = int(jax.tree_util.tree_leaves(batch)[0].shape[0])
        if n >= vectorise_from:
            return jax.vmap(fn, in_axes=(None, 0))(shared, batch)
        if n == 1:
            out = fn(shared, jax.tree_util.tree_map(lambda x: x[0], batch))
            return jax.tree_util.tree_map(lambda x: x[None], out)
        return jax.lax.map(lambda member: fn(shared, member), batch)

    return call


def shard(batch, devices=None):
    """Place a stacked batch (leading axis = tests) across ``devices`` (default: all of
    ``jax.devices()``) with :mod:`jax.sharding`, padding the batch by repeating its last test
    up to a multiple of the device count. A jitted ``vmap`` over the result then runs each
    device's share of the tests on that device. Returns (sharded batch, number of real tests).

    On one host with several accelerators this needs nothing more; across hosts, start every
    process with :func:`jax.distributed.initialize` and pass ``jax.devices()`` (all hosts'
    devices): each process then feeds and receives its addressable shards."""
    from jax.sharding import Mesh, NamedSharding, PartitionSpec

    devices = list(jax.devices() if devices is None else devices)
    n = int(jax.tree_util.tree_leaves(batch)[0].shape[0])
    m = -(-n // len(devices)) * len(devices)
    if m != n:
        batch = jax.tree_util.tree_map(lambda x: jnp.concatenate([x, jnp.repeat(x[-1:], m - n, axis=0)]), batch)
    sharding = NamedSharding(Mesh(np.asarray(devices), ("tests",)), PartitionSpec("tests"))
    return jax.device_put(batch, sharding), n


#: XLA's CPU backend runs a while loop whose body its cost analysis finds small as one
#: compiled function, and any other as a sequence of separately dispatched kernels (its
#: "thunks"), at a fixed cost per kernel per iteration. diffrax's solve is one such loop, and
#: its body is over the threshold: the vessel's 2 Hz sine took 13.6 ms for its 806 steps, a
#: trivial ODE 2.6 ms. With every loop compiled whole, 10.6 ms against 50.0 ms in one run on
#: a loaded machine, the normal equations of a fit 1.5-3.2x faster, their compilation between
#: 0.87x and 1.5x the time (benchmarks/run.py, sections rtf and loops, 2026-12-17).
_WHOLE_LOOPS = "xla_cpu_small_while_loop_byte_threshold=1000000000000"


def use_cpu_cores(n: int | None = None, whole_loops: bool = True) -> None:
    """Set up JAX's CPU backend for kneeid's work, to be called at an entry point before JAX
    starts its backend (as float64 is):

    * ``n`` host CPU devices (default: one per core this process may run on): XLA runs one
      CPU device's computation on one thread, and :func:`over_devices` splits the batches
      across the devices. A host device count already in ``XLA_FLAGS`` wins.
    * ``whole_loops``: every while loop compiled as one function (see ``_WHOLE_LOOPS``),
      unless ``XLA_FLAGS`` sets ``xla_backend_extra_options`` already.

    Once the backend has started neither changes."""
    import os

    from jax._src import xla_bridge

    if xla_bridge.backends_are_initialized():
        return
    flags = os.environ.get("XLA_FLAGS", "")
    if whole_loops and "xla_backend_extra_options" not in flags:
        os.environ["XLA_FLAGS"] = f"{flags} --xla_backend_extra_options={_WHOLE_LOOPS}".strip()
    if "xla_force_host_platform_device_count" in flags:
        return
    try:
        jax.config.update("jax_num_cpu_devices", max(1, n or len(os.sched_getaffinity(0))))
    except RuntimeError:  # the backend has started already
        pass


def over_devices(fn, in_axes, split: bool = True):
    """Wrap a ``vmap``ped function so that its batch is split across devices, each device
    running its share as its own ``vmap`` (:func:`jax.shard_map` over a one-axis mesh).

    ``in_axes`` are the ``vmap``'s (0: batched, ``None``: the same for every member); every
    output has the batch as leading axis. The wrapper takes ``devices=`` (default: this
    process's local devices): with one device it calls ``fn`` itself; otherwise it pads the
    batch by repeating its last member up to a multiple of the device count and slices the
    padding off the outputs. Unlike a sharded input to a plain ``jit`` (:func:`shard`), whose
    partitioned while loop steps all devices' members in lockstep and synchronises them every
    step, each device here solves its own members until they are done: on two host-CPU
    devices of this 2-core machine the Jacobian of the bundled data's 112 free-rod windows
    took 3.1 s, 6.3 s on one device and 8.5 s as a sharded ``jit``. On CPU, ask for one
    device per core with :func:`use_cpu_cores` before JAX starts (the CLI does this).
    ``split=False``: the same call signature, always on one device (for what shard_map does
    not trace)."""
    from jax.sharding import Mesh, PartitionSpec

    compiled = {}

    def call(*args, devices=None):
        devices = tuple(jax.local_devices() if devices is None else devices)
        if len(devices) == 1 or not split:
            return fn(*args)
        n_dev = len(devices)
        n = next(int(jax.tree_util.tree_leaves(a)[0].shape[0]) for a, ax in zip(args, in_axes) if ax == 0)
        m = -(-n // n_dev) * n_dev
        if m != n:
            grow = lambda x: jnp.concatenate([x, jnp.repeat(x[-1:], m - n, axis=0)])
            args = tuple(jax.tree_util.tree_map(grow, a) if ax == 0 else a for a, ax in zip(args, in_axes))
        if devices not in compiled:
            specs = tuple(PartitionSpec("tests") if ax == 0 else PartitionSpec() for ax in in_axes)
            compiled[devices] = jax.jit(jax.shard_map(fn, mesh=Mesh(np.asarray(devices), ("tests",)),
                                                      in_specs=specs, out_specs=PartitionSpec("tests"),
                                                      check_vma=False))
        out = compiled[devices](*args)
        return out if m == n else jax.tree_util.tree_map(lambda x: x[:n], out)

    return call
