"""Controller tuning by gradient descent through Monte-Carlo batches (`jaxquad tune`).

A study's controller flies a batch of vehicles drawn as `jaxquad sweep` draws them; the cost of
each flight (position error, tilt and rotor effort, integrated over the flight in the policy's
memory, `Cost`) is averaged over the batch, and its gradient with respect to the log-gains
comes from one reverse pass through `jaxquad.batch_rollout`. The gains before and after are
compared on held-out vehicles (the study's own draw) with the sweep's metrics, and a
gradient-free baseline (random search, CMA-ES) can run on the same vehicle-steps.

Modules: `config` (the [tune] table), `objective` (the cost and its coordinates), `run`
(`tune`).
"""

from jaxquad.tuning.config import TuneConfig, read_tune_table, tune_config
from jaxquad.tuning.objective import Cost, CostMemory, make_objective
from jaxquad.tuning.run import TuneResult, gains_toml, tune

__all__ = [
    "TuneConfig",
    "TuneResult",
    "Cost",
    "CostMemory",
    "make_objective",
    "tune",
    "tune_config",
    "read_tune_table",
    "gains_toml",
]
