"""XLA internals jaxquad relies on: the compiler options change compile time only, the CPU loop
flag compiles a block's step loop into one kernel, and `import jaxquad` arranges that flag (or
warns once when it cannot). Most run in a fresh Python, since XLA reads its flags at start."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import child_json

import jaxquad as jq
from jaxquad.fast import DERIVATIVE_CHUNK, forward_chunk


@pytest.mark.slow
def test_compiler_options_change_compile_time_only():
    """A program compiled with jaxquad.COMPILER_OPTIONS (XLA's elemental CPU emitters, 512-bit
    vectors) gives the states and gradients of XLA's default options: the crazyflie (rotor
    drag, motor lag) under random commands, and the gradient of a loss of its final state
    (Euler steps) with respect to every parameter."""
    p = jq.preset("crazyflie")
    n = 6
    rng = np.random.default_rng(4)
    s0 = jax.vmap(lambda _: jq.hover_state(p))(jnp.arange(n))
    s0 = s0.replace(omega=jnp.asarray(rng.normal(0.0, 2.0, (n, 3))))
    commands = jnp.asarray(rng.normal(1790.0, 60.0, (n, 200, 4)))

    def final(params):
        return jq.batch_rollout(params, s0, commands, 1e-3, save="final")

    def loss(params):  # the gradient by Euler steps (a quarter of RK4's compile time)
        out = jq.batch_rollout(params, s0, commands, 1e-3, method="euler", save="final")
        return jnp.sum(out.pos**2) + jnp.sum(out.omega**2)

    def run(fn, options):
        return jax.jit(fn, compiler_options=options).lower(p).compile()(p)

    # XLA's own defaults, spelled out: this process runs with jaxquad.XLA_FLAGS, which set
    # COMPILER_OPTIONS' vector width.
    xla_defaults = {"xla_cpu_use_fusion_emitters": True, "xla_cpu_prefer_vector_width": 256}
    got, ref = run(final, jq.COMPILER_OPTIONS), run(final, xla_defaults)
    assert np.all(np.isfinite(got.pos)) and float(jnp.max(jnp.abs(got.pos))) > 1e-3
    jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-15), got, ref)
    got, ref = run(jax.grad(loss), jq.COMPILER_OPTIONS), run(jax.grad(loss), xla_defaults)
    jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-300), got, ref)


_FLAGS_CHILD = """
import json, sys
import jaxquad as jq  # arranges jaxquad.XLA_FLAGS unless JAXQUAD_XLA_FLAGS=0
import jax, jax.numpy as jnp, numpy as np
from jaxquad.fast import forward_chunk
from jaxquad.bench import bench_vehicle
p = bench_vehicle(dtype=jnp.float32)  # seed004 with motor lag
n, steps = 130, 300
rng = np.random.default_rng(7)
s0 = jax.vmap(lambda _: jq.hover_state(p))(jnp.arange(n))
s0 = s0.replace(omega=jnp.asarray(rng.normal(0.0, 1.0, (n, 3)), jnp.float32))
cmd = jnp.asarray(rng.normal(float(jq.hover_speed(p)), 40.0, (n, steps, 4)), jnp.float32)
fn = jax.jit(lambda c: jq.batch_rollout(p, s0, c, 1e-3, save="final"),
             compiler_options=jq.COMPILER_OPTIONS)
compiled = fn.lower(cmd).compile()
out = compiled(cmd)
np.savez(sys.argv[2], *[np.asarray(x) for x in jax.tree.leaves(out)])
text = compiled.as_text()
print(json.dumps({"small_calls": text.count('xla_cpu_small_call="true"'),
                  "chunk": forward_chunk("auto")}))
"""


@pytest.mark.multiprocess
def test_xla_flags_compile_each_blocks_step_loop_into_one_kernel(tmp_path):
    """With jaxquad.XLA_FLAGS (set by `import jaxquad` before JAX starts, in a fresh process),
    XLA compiles the step loop of each block, and the loop over the blocks, into one kernel
    each (loops tagged xla_cpu_small_call, which it does not do without them), batch_rollout
    runs blocks of 64 vehicles, and the final states agree with those computed without the
    flags."""

    def child(mode):
        path = tmp_path / f"{mode}.npz"
        env = {"JAXQUAD_XLA_FLAGS": "0"} if mode == "none" else {}
        out = child_json(_FLAGS_CHILD, mode, str(path), env=env)
        with np.load(path) as data:
            leaves = [data[k] for k in sorted(data.files, key=lambda k: int(k.split("_")[1]))]
        return out, leaves

    on, got = child("flags")
    off, ref = child("none")
    assert (on["chunk"], off["chunk"]) == (64, 256)
    assert on["small_calls"] >= off["small_calls"] + 2  # 130 vehicles: 3 blocks
    assert float(np.max(np.abs(got[2][:, :3]))) > 1e-2  # the vehicles turned (quat x, y, z)
    for a, b in zip(got, ref, strict=True):
        np.testing.assert_allclose(a, b, rtol=2e-5, atol=2e-5)


@pytest.mark.slow
def test_gradient_of_a_wide_batch_keeps_each_reverse_step_loop_one_kernel():
    """Derivatives run in blocks of DERIVATIVE_CHUNK vehicles, so the reverse step loop of a
    1024-vehicle gradient of the crazyflie (rotor drag, motor lag, saturation; RK4) is one
    kernel as that of a single block is: every loop tagged xla_cpu_small_call for one block
    is tagged for many (plus the loop over the blocks). Blocks of 1024 crossed XLA's
    small-loop threshold and ran kernel by kernel, 3-5x slower."""
    p = jq.preset("crazyflie", dtype=jnp.float32)

    def small_calls(n):
        s0 = jax.tree.map(lambda v: jnp.broadcast_to(v, (n,) + v.shape), jq.hover_state(p))
        w = jnp.full((n, 10, 4), float(jq.hover_speed(p)), jnp.float32)

        def loss(q):
            return jnp.sum(jq.batch_rollout(q, s0, w, 2e-3, save="final").pos ** 2)

        text = jax.jit(jax.grad(loss)).lower(p).compile().as_text()
        return text.count('xla_cpu_small_call="true"')

    one = small_calls(DERIVATIVE_CHUNK)
    assert one >= 2  # the forward and the reverse step loops
    assert small_calls(1024) >= one + 1


_THRESHOLD_2M = "--xla_backend_extra_options=xla_cpu_small_while_loop_byte_threshold=2097152"
_USER_CODEGEN = "--xla_cpu_prefer_vector_width=256"
_IMPORT_CHILD = """
import json, os, sys, warnings
if sys.argv[1] == "jax-first":
    import jax.numpy as jnp
    jnp.ones(1).block_until_ready()  # JAX starts before jaxquad is imported
import jax, jax.numpy as jnp
import jaxquad as jq
flags = os.environ.get("XLA_FLAGS", "")
p = jq.preset("seed004")
s0 = jax.tree.map(lambda x: jnp.stack([x, x]), jq.hover_state(p))
w = jnp.full((2, 5, 4), float(jq.hover_speed(p)))
with warnings.catch_warnings(record=True) as caught:
    warnings.simplefilter("always")
    for _ in range(3):
        jq.batch_rollout(p, s0, w, 1e-3, save="final")
print(json.dumps({"flags": flags, "warnings": [str(w.message) for w in caught]}))
"""


@pytest.mark.multiprocess
@pytest.mark.parametrize(
    ("mode", "env", "flags", "warns"),
    [
        ("plain", {}, jq.XLA_FLAGS.split(), False),
        # the user's other flags are kept, their threshold wins
        (
            "plain",
            {"XLA_FLAGS": "--xla_force_host_platform_device_count=2"},
            ["--xla_force_host_platform_device_count=2", *jq.XLA_FLAGS.split()],
            False,
        ),
        (
            "plain",
            {"XLA_FLAGS": _THRESHOLD_2M},
            [_THRESHOLD_2M, *jq.XLA_FLAGS.split()[1:]],
            False,
        ),
        # a vector width of the user's own is kept too
        (
            "plain",
            {"XLA_FLAGS": _USER_CODEGEN},
            [*_USER_CODEGEN.split(), jq.XLA_FLAGS.split()[0]],
            False,
        ),
        ("plain", {"JAXQUAD_XLA_FLAGS": "0"}, [], False),
        ("jax-first", {}, [], True),
        ("jax-first", {"JAXQUAD_XLA_FLAGS": "off"}, [], False),
    ],
)
def test_import_arranges_xla_flags_or_warns_once(mode, env, flags, warns):
    """`import jaxquad` before JAX starts adds jaxquad.XLA_FLAGS (keeping the user's flags and
    threshold) unless JAXQUAD_XLA_FLAGS=0; after JAX started, the first rollout warns once
    with the line that fixes it."""
    out = child_json(_IMPORT_CHILD, mode, env=env)
    assert out["flags"].split() == flags
    if warns:
        assert len(out["warnings"]) == 1
        assert "import jaxquad" in out["warnings"][0] and jq.XLA_FLAGS in out["warnings"][0]
    else:
        assert out["warnings"] == []


def test_use_xla_flags_keeps_a_threshold_and_refuses_once_jax_started(monkeypatch):

    jnp.ones(1).block_until_ready()  # JAX has started in this process
    mine = f"--xla_force_host_platform_device_count=1 {_THRESHOLD_2M} {_USER_CODEGEN}"
    monkeypatch.setenv("XLA_FLAGS", mine)
    assert jq.use_xla_flags() == mine  # every flag of jaxquad's is set: nothing to add
    assert forward_chunk("auto") == 64
    monkeypatch.setenv("XLA_FLAGS", _THRESHOLD_2M)  # the vector width missing
    with pytest.raises(RuntimeError, match="already started"):
        jq.use_xla_flags()
    assert forward_chunk("auto") == 64
    monkeypatch.setenv("XLA_FLAGS", "--xla_force_host_platform_device_count=1")
    with pytest.raises(RuntimeError, match="already started"):
        jq.use_xla_flags()
    assert forward_chunk("auto") == 256
    assert (forward_chunk(None), forward_chunk(100)) == (None, 100)
    for bad in (0, -3, 2.5, True, "all"):
        with pytest.raises(ValueError, match="chunk"):
            forward_chunk(bad)
