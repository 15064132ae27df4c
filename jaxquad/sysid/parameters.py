"""The parameters a fit can free, by their names in the fit JSON and the parameter files, and
the coordinates the fit moves them in (log space for positive ones)."""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import jax
import numpy as np

from jaxquad.errors import UserError
from jaxquad.multirotor.params import Params
from jaxquad.multirotor.rotors import hover_speed

Array = jax.Array


# Scalar parameters that can be fitted, by their names in the fit JSON.
SCALARS = (
    "k_thrust",
    "k_torque",
    "mass",
    "Ixx",
    "Iyy",
    "Izz",
    "Ixy",
    "Ixz",
    "Iyz",
    "drag_x",
    "drag_y",
    "drag_z",
    "rotor_drag_x",
    "rotor_drag_y",
    "rotor_drag_z",
    "motor_tau",
)
# --fit names and the scalars each stands for.
FIT_GROUPS: dict[str, tuple[str, ...]] = {
    "k_thrust": ("k_thrust",),
    "k_torque": ("k_torque",),
    "inertia": ("Ixx", "Iyy", "Izz"),
    "inertia_full": ("Ixx", "Iyy", "Izz", "Ixy", "Ixz", "Iyz"),
    "Ixx": ("Ixx",),
    "Iyy": ("Iyy",),
    "Izz": ("Izz",),
    "drag": ("drag_x", "drag_y", "drag_z"),
    "rotor_drag": ("rotor_drag_x", "rotor_drag_y", "rotor_drag_z"),
    "motor_tau": ("motor_tau",),
    "mass": ("mass",),
}
_LOG_SPACE = ("k_thrust", "k_torque", "mass", "Ixx", "Iyy", "Izz", "motor_tau")
_INERTIA = {
    "Ixx": (0, 0),
    "Iyy": (1, 1),
    "Izz": (2, 2),
    "Ixy": (0, 1),
    "Ixz": (0, 2),
    "Iyz": (1, 2),
}
_VECTOR = {"drag": ("drag_x", "drag_y", "drag_z"), "rotor_drag": FIT_GROUPS["rotor_drag"]}
# When the data fix only a combination, hold the first of these at its prior.
_FIX_PREFERENCE = ("mass", "Izz", "motor_tau", "k_torque", "Ixy", "Ixz", "Iyz", "Iyy", "Ixx")


def fit_names(spec: str | Sequence[str]) -> tuple[str, ...]:
    """Expand a --fit list ("k_thrust,k_torque,inertia") into scalar parameter names."""
    items = [s.strip() for s in spec.split(",")] if isinstance(spec, str) else list(spec)
    out: list[str] = []
    for item in items:
        if not item:
            continue
        if item not in FIT_GROUPS and item not in SCALARS:
            raise UserError(
                f"--fit: unknown parameter '{item}' (choose from {', '.join(FIT_GROUPS)}, "
                "or single entries such as Ixy or drag_z)"
            )
        for name in FIT_GROUPS.get(item, (item,)):
            if name not in out:
                out.append(name)
    if not out:
        raise UserError("--fit: no parameter named")
    return tuple(sorted(out, key=SCALARS.index))


def scalar_value(params: Params, name: str) -> float:
    """The value of one fittable scalar of an unbatched `Params`."""
    if name in _INERTIA:
        i, j = _INERTIA[name]
        return float(np.asarray(params.inertia)[i, j])
    for vec, names in _VECTOR.items():
        if name in names:
            return float(np.asarray(getattr(params, vec))[names.index(name)])
    return float(np.asarray(getattr(params, name)))


def with_scalars(params: Params, values: dict[str, Array]) -> Params:
    """`params` with some fittable scalars replaced (traceable; switches stay as they are)."""
    changes: dict[str, Array] = {}
    inertia = params.inertia
    for name, (i, j) in _INERTIA.items():
        if name in values:
            inertia = inertia.at[i, j].set(values[name]).at[j, i].set(values[name])
    if any(n in values for n in _INERTIA):
        changes["inertia"] = inertia
    for vec, names in _VECTOR.items():
        if any(n in values for n in names):
            arr = getattr(params, vec)
            for k, n in enumerate(names):
                if n in values:
                    arr = arr.at[k].set(values[n])
            changes[vec] = arr
    for name in ("k_thrust", "k_torque", "mass", "motor_tau"):
        if name in values:
            changes[name] = values[name]
    return dataclasses.replace(params, **changes)


def _switch_terms(params: Params, names: Sequence[str]) -> Params:
    """Switch on the force terms of the parameters to fit (a zero parameter is not computed)."""
    terms = params.terms
    if any(n.startswith("drag_") for n in names):
        terms = terms.replace(drag=True)
    if any(n.startswith("rotor_drag_") for n in names):
        terms = terms.replace(rotor_drag=True)
    if "motor_tau" in names:
        terms = terms.replace(motor_lag=True)
    return dataclasses.replace(params, terms=terms)


def _nominal_scale(params: Params, name: str) -> float:
    """A typical size of a parameter, for scaling and for parameters whose prior is zero."""
    m = float(np.asarray(params.mass))
    w_h = float(np.asarray(hover_speed(params)))
    if name.startswith("drag_"):
        return 0.1 * m
    if name.startswith("rotor_drag_"):
        return 0.1 * m / max(w_h, 1.0)
    if name in ("Ixy", "Ixz", "Iyz"):
        return 0.1 * float(np.trace(np.asarray(params.inertia))) / 3.0
    if name == "motor_tau":
        return 0.02
    return abs(scalar_value(params, name))
