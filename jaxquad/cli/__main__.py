"""`python -m jaxquad.cli` runs the `jaxquad` command."""

import sys

from jaxquad.cli import main

sys.exit(main())
