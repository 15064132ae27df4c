"""Reference trajectories (polynomials, circles, minimum snap) and their inverse dynamics.

`jaxquad.trajectory.polynomial` holds the flat outputs of time; `jaxquad.trajectory.flatness`
turns them into states and rotor speeds (differential flatness).
"""

from jaxquad.trajectory.polynomial import *  # noqa: F403
from jaxquad.trajectory.polynomial import __all__  # noqa: F401
