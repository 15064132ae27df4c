"""Monte-Carlo sweeps: many vehicles drawn around a nominal one, each recovering to hover.

A study (`Study`, a TOML file) names a nominal vehicle, the spread of its parameters, a
disturbed start and a controller. Vehicle i gets its own mass, inertia, thrust and torque
coefficients, arm length and rotor lag, starts at the hover point with a tilted attitude,
body rates and a velocity, and is flown by a controller built for the *nominal* vehicle (a
robustness study: the controller does not know the vehicle's true parameters). For each
vehicle the sweep records whether it recovered, its settle time, the altitude it lost, its
peak tilt, the time its rotors spent at a speed bound, and whether it diverged.

The batch runs in chunks of vehicles; each finished chunk is written atomically to
``DIR/chunks/``, so a killed sweep loses at most the chunk in flight and `run_sweep` with
``resume=True`` finishes it. Each chunk runs on every local device at once (``jax.shard_map``
over a one-axis mesh), in blocks of a fixed number of vehicles per device; since the block
size depends only on the study, a vehicle's results are the same to the last bit whatever the
chunk size and the number of devices, and so is the summary. Several processes (hosts) split
the chunks between them (chunk k goes to process k mod P, see `run_sweep`), and process 0
merges the results.

Random draws come from NumPy's PCG64, seeded per block of 1024 vehicles from (seed, block), so
vehicle i's draws depend only on the seed and i.

The modules follow the pipeline: `study` (the TOML study), `sampling` (the vehicles),
`recorder` (one vehicle's flight and its metrics), `engine` (blocks over devices), `summary`
and `run` (`run_sweep`, chunked and resumable); the plots are in `jaxquad.plots.sweep`.
"""

from jaxquad.plots.sweep import plot_sweep
from jaxquad.sweep.engine import simulate_vehicles, trace_times
from jaxquad.sweep.recorder import Recorder, RecorderMemory, reference_trajectory
from jaxquad.sweep.run import DEFAULT_CHUNK, run_sweep
from jaxquad.sweep.sampling import sample_vehicles
from jaxquad.sweep.study import (
    METRICS,
    SENSOR_KEYS,
    SWEPT,
    TRAJECTORIES,
    Study,
    default_study,
    load_study,
    nominal_vehicle,
    study_from_dict,
    study_to_toml,
)
from jaxquad.sweep.summary import spearman, summarize, summary_table

__all__ = [
    "Study",
    "SWEPT",
    "SENSOR_KEYS",
    "METRICS",
    "default_study",
    "load_study",
    "study_from_dict",
    "study_to_toml",
    "nominal_vehicle",
    "sample_vehicles",
    "simulate_vehicles",
    "run_sweep",
    "summarize",
    "summary_table",
    "plot_sweep",
    "spearman",
    "trace_times",
    "reference_trajectory",
    "TRAJECTORIES",
    "Recorder",
    "RecorderMemory",
    "DEFAULT_CHUNK",
]
