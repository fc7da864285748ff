"""Batches of tests: sharding across devices (four CPU devices in a subprocess, since the
device count is fixed when JAX starts)."""

import os
import subprocess
import sys
import textwrap

SCRIPT = textwrap.dedent("""
    import jax
    jax.config.update("jax_enable_x64", True)
    import numpy as np
    from kneeid import thesis_circuit
    from kneeid.fit import simulate_tests
    from kneeid.protocols import orifice_protocols
    from kneeid.rig import VirtualRig
    assert jax.device_count() == 4, jax.devices()
    protos = [p for p in orifice_protocols() if p.test_id.startswith("orifice_A_charge")][:5]
    rec = VirtualRig(seed=2).record(protos, output_rate_hz=100.0)
    c = thesis_circuit()
    ids = list(rec.tests)
    sharded = simulate_tests(c, rec, ids)                       # 5 tests over 4 devices (padded to 8)
    single = simulate_tests(c, rec, ids, devices=jax.devices()[:1])
    err = max(float(np.max(np.abs(sharded[t]["p_vessel"] - single[t]["p_vessel"]))) for t in ids)
    from kneeid.batch import inputs_from_test, shard, stack
    b, n = shard(stack([inputs_from_test(rec.tests[t]) for t in ids])[0])
    print("max difference", err, "devices", len(b.t.sharding.device_set), "real", n, "padded", b.t.shape[0])
""")


def test_batch_shards_across_four_cpu_devices_and_matches_one_device():
    env = {**os.environ, "XLA_FLAGS": "--xla_force_host_platform_device_count=4", "JAX_PLATFORMS": "cpu"}
    p = subprocess.run([sys.executable, "-c", SCRIPT], capture_output=True, text=True, env=env, timeout=600)
    assert p.returncode == 0, p.stderr[-2000:]
    words = p.stdout.split()
    assert float(words[2]) < 1e-6  # Pa: sharded and single-device results agree
    assert words[4] == "4" and words[6] == "5" and words[8] == "8"


def test_over_devices_splits_an_odd_batch_and_matches_one_device():
    import jax
    import jax.numpy as jnp
    import numpy as np

    from kneeid.batch import over_devices

    assert jax.local_device_count() == 2  # tests/conftest.py
    seen = []

    def member(c, x, k):
        return {"y": c * jnp.sin(x) + k, "n": jnp.sum(x)}

    axes = (None, 0, 0)
    batched = jax.jit(jax.vmap(member, in_axes=axes))

    def fn(c, x, k):
        seen.append(x.shape)  # traced under shard_map: the per-device share of the batch
        return batched(c, x, k)

    wrapped = over_devices(fn, axes)
    x = jnp.arange(15.0).reshape(5, 3)
    k = jnp.arange(5.0)
    one = wrapped(2.0, x, k, devices=jax.local_devices()[:1])
    two = wrapped(2.0, x, k)
    assert two["y"].shape == (5, 3) and two["n"].shape == (5,)
    np.testing.assert_allclose(np.asarray(two["y"]), np.asarray(one["y"]), rtol=0, atol=1e-15)
    np.testing.assert_allclose(np.asarray(two["n"]), np.arange(5) * 9.0 + 3.0, rtol=1e-15)
    assert (3, 3) in seen  # 5 members padded to 6, three per device



def test_map_tests_solves_narrow_batches_one_by_one_and_wide_ones_vectorised():
    import jax
    import numpy as np

    from kneeid import make_inputs, thesis_circuit
    from kneeid.batch import map_tests, stack

    c = thesis_circuit()
    t = np.arange(0, 0.3, 5e-3)
    th = np.arange(0, 0.3, 1e-2)
    ins = [make_inputs(t, 5.0 + a * np.sin(4 * np.pi * th), th, np.full(t.shape, 7e5), initial=(p0, 1e5, 0.0),
                       channel=0, volume=4e-4) for a, p0 in ((1.0, 2e5), (2.5, 4e5), (1.5, 6e5))]
    batch, _ = stack(ins)
    single = np.stack([np.asarray(c.simulate("vessel", i).signals["p_vessel"]) for i in ins])
    member = lambda circ, i: circ.simulate("vessel", i).signals["p_vessel"]
    n_vmap = jax.jit(jax.vmap(member, in_axes=(None, 0))).lower(c, batch).as_text().count("stablehlo.while")
    for width, mapped in ((4, True), (3, False)):  # 3 members: lax.map below 4, vmap from 3
        f = jax.jit(map_tests(member, vectorise_from=width))
        # Float rounding, and a step whose error ratio sits at 1 accepted in one solve and
        # rejected in the other: the solution then moves within the solver's rtol (1e-6);
        # measured 1.3e-8 at one sample of 180. A mixed-up member would be 1e5 Pa.
        np.testing.assert_allclose(np.asarray(f(c, batch)), single, rtol=1e-7, atol=1e-3)
        # lax.map is a scan, one loop more around the solver's
        assert f.lower(c, batch).as_text().count("stablehlo.while") == n_vmap + mapped
    one = jax.tree_util.tree_map(lambda x: x[1:2], batch)  # one member: the member's own solve
    np.testing.assert_allclose(np.asarray(jax.jit(map_tests(member))(c, one)), single[1:2], rtol=1e-7, atol=1e-3)

FREE_ROD = textwrap.dedent("""
    import sys
    import jax
    jax.config.update("jax_enable_x64", True)
    import numpy as np
    from kneeid import make_inputs, thesis_circuit
    t = np.arange(0, 1.5, 1e-3); th = np.arange(0, 1.5, 1e-2)
    inp = make_inputs(t, 5 + 1.5 * np.sin(4 * np.pi * th), th, np.full(t.shape, 7e5), initial=(3e5, 3e5, 0.08))
    c = thesis_circuit()
    run = jax.jit(lambda i: c.simulate("cylinder_free", i).signals).lower(inp).compile()
    sig = run(inp)
    np.save(sys.argv[1], np.stack([np.asarray(sig[k]) for k in ("p_A", "p_B", "x", "v")]))
    hlo = run.as_text()
    print("entry while loops", hlo[hlo.index("ENTRY"):].count(" while("))
""")


def test_whole_loops_are_compiled_whole_and_simulate_as_the_kernel_sequence(tmp_path):
    """use_cpu_cores (tests/conftest.py, the entry points) has XLA compile the solver's while
    loop as one function: no while instruction is left in the compiled entry computation. The
    free rod's 1.5 s sine then simulates as with the loop run kernel by kernel (a subprocess
    with the option off) to the solver's accuracy: the two compilations round differently, a
    step accepted in one can be rejected in the other, and the rod's break-away then shifts a
    little. Measured: 9.4 Pa and 0.7 um apart, the whole loop 0.58 Pa and the kernel sequence
    9.3 Pa from a solve at rtol 1e-10 (identical to the last bit with the tables' corners
    rounded about the nodes, before session 50). A loop miscompiled would be kPa and mm."""
    import re

    import jax
    import numpy as np

    from kneeid import make_inputs, thesis_circuit

    c = thesis_circuit()
    t = np.arange(0, 0.2, 1e-3)
    inp = make_inputs(t, np.full(20, 6.0), t[::10], np.full(t.shape, 7e5), initial=(2e5, 1e5, 0.0), volume=4e-4)
    hlo = jax.jit(lambda i: c.simulate("vessel", i).signals["p_vessel"]).lower(inp).compile().as_text()
    entry = hlo[hlo.index("ENTRY"):]
    assert not re.search(r" while\(", entry) and 'xla_cpu_small_call="true"' in entry

    whole, kernels = tmp_path / "whole.npy", tmp_path / "kernels.npy"
    loops = []
    for path, flags in ((whole, None), (kernels, "--xla_backend_extra_options=xla_cpu_small_while_loop_byte_threshold=0")):
        env = {**os.environ, "JAX_PLATFORMS": "cpu"}
        env.pop("XLA_FLAGS", None)
        script = FREE_ROD if flags else "from kneeid.batch import use_cpu_cores; use_cpu_cores(1)\n" + FREE_ROD
        if flags:
            env["XLA_FLAGS"] = flags
        p = subprocess.run([sys.executable, "-c", script, str(path)], capture_output=True, text=True, env=env, timeout=600)
        assert p.returncode == 0, p.stderr[-2000:]
        loops.append(int(p.stdout.split()[-1]))
    assert loops[0] == 0 and loops[1] >= 1
    a, b = np.load(whole), np.load(kernels)
    assert np.ptp(a[2]) > 0.02  # the rod moved
    assert np.max(np.abs(a[:2] - b[:2])) < 30.0 and np.max(np.abs(a[2] - b[2])) < 5e-6


def test_the_supply_is_fed_denoised_and_windows_cut_from_the_whole_test_estimate(rng):
    # The model's chambers rectify the supply's noise (a path closed above r = a fills on the
    # peaks only), so the model is fed the supply denoised over the whole test, and a window
    # is cut from that estimate rather than estimated on its own second of samples.
    import jax
    import numpy as np

    from kneeid.batch import SUPPLY_ESTIMATED, inputs_from_test, supply_estimate
    from kneeid.fit import _window_tests
    from kneeid.recording import Test
    from kneeid.signals import wavelet_denoise

    jax.config.update("jax_enable_x64", True)
    fs, n, sigma = 200.0, 1600, 200.0
    t = np.arange(n) / fs
    u = np.where(t < 4.0, 7.0, 3.0)
    ps = 7e5 + sigma * rng.standard_normal(n)
    test = Test("f", {"kind": "friction", "configuration": "cylinder_free", "sample_rate_hz": fs,
                      "control_rate_hz": 100.0},
                {"t": t, "u": u, "p_supply": ps, "p_A": np.full(n, 4e5), "p_B": np.full(n, 4e5),
                 "x": np.where(t < 4.0, 0.08, -0.08)})
    fed = np.asarray(inputs_from_test(test).p_supply)
    assert np.ptp(fed) < 0.3 * sigma                       # measured: 0.07 sigma
    assert abs(np.mean(fed) - 7e5) < 3 * sigma / np.sqrt(n)
    np.testing.assert_array_equal(fed, wavelet_denoise(ps))
    windows = _window_tests(test, 1.0, 1e-3)
    assert len(windows) >= 2 and all(w.attrs[SUPPLY_ESTIMATED] for w in windows)
    for w in windows:
        k = np.searchsorted(t, w.data["t"][0])
        np.testing.assert_array_equal(np.asarray(inputs_from_test(w).p_supply), fed[k:k + len(w)])
    assert np.array_equal(test.data["p_supply"], ps) and SUPPLY_ESTIMATED not in test.attrs  # input kept
    assert supply_estimate(Test("v", {"configuration": "vessel"}, {"t": t})) is None
