"""The fast layer of the rollout: how the plain one-vehicle physics of `jaxquad.multirotor` runs
fast for many vehicles. Everything here serves every term and policy alike, composing the
same stages:

- `dynamics`: the stages with optimization barriers around values several parts of a stage
  share, and the plain and packed Runge-Kutta steps;
- `trig`: float32 sine, cosine, tangent and atan2 as polynomials that vectorise across
  vehicles (XLA:CPU calls the C library's scalar functions per element), for the Euler-angle
  state and the policies on a batch;
- `scan`: the step loop (`lax.scan`) and the block sizes of the forward pass;
- `batch`: the component-first layout (each state component a contiguous row of vehicles, so
  the step vectorises across them), block after block so each block stays in cache;
- `policy`: policies evaluated for a block, with memory shared by all vehicles kept unbatched;
- `batch_last`: a policy's jaxpr evaluated with the vehicles on the last axis of every value
  (what `jax.vmap` does not keep), for forward code;
- `devices`: batches split over a mesh's devices;
- `derivative`: the derivative rule (each step recomputed in the reverse pass, its derivative
  code traced with block-wide parameters and the components taken apart, `components`).

Every path gives the values of ``jax.vmap`` of the plain code to rounding (tests/test_fast.py);
the measurements behind each choice are in benchmarks/RESULTS.md.
"""

from jaxquad._eager import outside_traces
from jaxquad.fast.batch import (
    DERIVATIVE_CHUNK,
    outermost_over_devices,
    outermost_run_batch,
    run_batch,
    run_over_devices,
    to_batch_last,
)
from jaxquad.fast.derivative import DERIVATIVES, ROTOR_SCALARS, derivative_rule
from jaxquad.fast.devices import batch_mesh, check_split, over_devices
from jaxquad.fast.dynamics import fast_dynamics, plain_step, stage_derivative
from jaxquad.fast.policy import BatchLastPolicy, holds_shared_memory
from jaxquad.fast.scan import (
    DEFAULT_CHUNK,
    SHARED_MEMORY_CHUNK,
    SMALL_LOOP_CHUNK,
    forward_chunk,
    params_axes,
    save_every,
    scan_rollout_jit,
)

__all__ = [
    "DEFAULT_CHUNK",
    "DERIVATIVES",
    "DERIVATIVE_CHUNK",
    "ROTOR_SCALARS",
    "SHARED_MEMORY_CHUNK",
    "SMALL_LOOP_CHUNK",
    "BatchLastPolicy",
    "holds_shared_memory",
    "batch_mesh",
    "check_split",
    "derivative_rule",
    "fast_dynamics",
    "forward_chunk",
    "outermost_over_devices",
    "outermost_run_batch",
    "outside_traces",
    "over_devices",
    "params_axes",
    "plain_step",
    "run_batch",
    "run_over_devices",
    "save_every",
    "scan_rollout_jit",
    "stage_derivative",
    "to_batch_last",
]
