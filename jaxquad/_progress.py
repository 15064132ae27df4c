"""Progress of a long run on stderr: a tqdm bar when tqdm is installed, else plain lines."""

from __future__ import annotations

import sys
from typing import Any


class Progress:
    """A tqdm bar over `total` steps, or nothing (then `line` prints plain lines).

    The bar is shown when `enabled`, `total` > 0 and tqdm is installed, and, with
    `terminal_only`, only when stderr is a terminal; `bar_options` go to `tqdm`.
    """

    def __init__(self, total: int, enabled: bool, *, terminal_only: bool, **bar_options: Any):
        self.enabled = enabled
        self.bar = None
        if not (enabled and total) or (terminal_only and not sys.stderr.isatty()):
            return
        try:
            from tqdm import tqdm
        except ImportError:
            return
        self.bar = tqdm(total=total, file=sys.stderr, **bar_options)

    def line(self, text: str) -> None:
        """Print `text` on stderr when enabled and no bar is shown."""
        if self.enabled and self.bar is None:
            print(text, file=sys.stderr, flush=True)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
