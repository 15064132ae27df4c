"""The jaxquad benchmark: `jaxquad bench` as a script (the measurements live in jaxquad.bench).

    python benchmarks/bench.py --quick
    python benchmarks/bench.py --grad --devices 2 --json benchmarks/results.json \
        --plot docs/throughput.png

Every option of `jaxquad bench --help` is accepted; benchmarks/RESULTS.md has the numbers of
a full run and the commands that reproduce them.
"""

from __future__ import annotations

import sys

from jaxquad.cli import main

if __name__ == "__main__":
    sys.exit(main(["bench", *sys.argv[1:]]))
