"""`python -m jaxquad.cli` runs the `jaxquad` command."""

import sys

from jaxquad.cli import console

sys.exit(console())
