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
