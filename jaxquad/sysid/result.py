"""The result of a fit: values, standard errors, correlations and the identified combinations,
and the fit JSON."""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path
from typing import Any

import jax
import numpy as np

from jaxquad.errors import UserError
from jaxquad.io import _atomic_write
from jaxquad.multirotor.params import Params, params_to_dict

Array = jax.Array


@dataclasses.dataclass
class FitResult:
    """What `identify` found.

    Attributes:
      params: the fitted vehicle (a `Params`, ready for `rollout` or `write_params_toml`).
      fitted: scalar names the fit was asked for (``Ixx``.. for the inertia entries).
      held: those held at their prior because the data fix only a combination of them.
      values: fitted value of each name in `fitted`.
      stderr: standard error of each (None where the data carry no information).
      correlation: correlation matrix of the free parameters, ``{a: {b: r_ab}}``.
      identifiable: identifiable combinations (e.g. ``"k_torque/Izz"``) and their values;
        `identifiable_stderr` their standard errors.
      notes: plain-language remarks (what was held, what was assumed, warnings).
      loss: mean squared normalised residual at the optimum (about 1 when the model and the
        estimated noise levels fit).
      iterations, seconds: optimiser iterations (Adam and Gauss-Newton) and wall time.
      history: (stage, loss) per iteration. equation_error: the starting values.
      noise: per log, the noise level estimated for each measured channel.
      rotor_timing: how rotor speed rows were aligned ("zoh" or "state").
      imu_bias: with ``imu_bias=True``, per log ``{"accel": [bx, by, bz] (m/s^2), "gyro":
        [..] (rad/s), "accel_stderr": .., "gyro_stderr": ..}`` (None for a channel not logged;
        reading = truth + bias, body axes); else None.
    """

    params: Params
    fitted: tuple[str, ...]
    held: tuple[str, ...]
    values: dict[str, float]
    stderr: dict[str, float | None]
    correlation: dict[str, dict[str, float]]
    identifiable: dict[str, float]
    identifiable_stderr: dict[str, float | None]
    notes: list[str]
    loss: float
    iterations: int
    seconds: float
    history: list[tuple[str, float]]
    equation_error: dict[str, float]
    noise: list[dict[str, float]]
    rotor_timing: str
    sources: list[str]
    imu_bias: list[dict[str, Any]] | None = None
    predictions: list[dict[str, np.ndarray]] = dataclasses.field(repr=False, default_factory=list)

    def to_dict(self) -> dict[str, Any]:
        """The fit JSON of docs/identification.md (fitted keys under parameter-file names)."""
        p = params_to_dict(self.params)
        out: dict[str, Any] = {
            "k_thrust": p["k_thrust"],
            "k_torque": p["k_torque"],
            "inertia": p["inertia"],
        }
        if "mass" in self.fitted:
            out["mass"] = p["mass"]
        if any(n.startswith("drag_") for n in self.fitted):
            out["drag"] = p["drag"]
        if any(n.startswith("rotor_drag_") for n in self.fitted):
            out["rotor_drag"] = p["rotor_drag"]
        if "motor_tau" in self.fitted:
            out["motor_tau"] = p["motor_tau"]
        relative = {
            n: (None if s is None or self.values[n] == 0 else s / abs(self.values[n]))
            for n, s in self.stderr.items()
        }
        out.update(
            {
                "stderr": self.stderr,
                "relative_stderr": relative,
                "correlation": self.correlation,
                "identifiable": self.identifiable,
                "identifiable_stderr": self.identifiable_stderr,
                "held_at_prior": list(self.held),
                "fitted": list(self.fitted),
                "notes": self.notes,
                "loss": self.loss,
                "iterations": self.iterations,
                "seconds": self.seconds,
                "equation_error": self.equation_error,
                "noise": self.noise,
                "rotor_timing": self.rotor_timing,
                "logs": self.sources,
            }
        )
        if self.imu_bias is not None:
            out["imu_bias"] = self.imu_bias
        return out


def write_fit_json(result: FitResult, path: str | Path) -> None:
    """Write the fit JSON (atomically)."""
    path = Path(path)
    text = json.dumps(_finite(result.to_dict()), indent=2) + "\n"
    try:
        _atomic_write(path, lambda tmp: tmp.write_text(text, encoding="utf-8"))
    except OSError as exc:
        raise UserError(f"--out {path}: cannot write ({exc.strerror or exc})") from None


def _finite(obj):
    """JSON-safe copy: non-finite floats become null."""
    if isinstance(obj, dict):
        return {k: _finite(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_finite(v) for v in obj]
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj
