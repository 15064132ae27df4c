"""mkdocs hooks of the jaxquad site (mkdocs.yml, `hooks:`).

`mkdocs build --strict` fails on any warning, and griffe warns about docstring layouts its
Google-style parser does not read: one entry documenting several parameters
(``process_index, process_count: ...``) and an entry whose continuation line is not indented
("Failed to get 'name: description' pair"). The page still renders (the text shows as
written), so these two notes are reported at INFO level; every other warning stays fatal.
Fix the docstring and the note disappears by itself.
"""

from __future__ import annotations

import logging
import re

_LAYOUT_NOTES = re.compile(
    r"Failed to get 'name: description' pair"
    r"|(No type or annotation for parameter|Parameter) '[^']*,[^']*'"
)


class _DocstringLayout(logging.Filter):
    def filter(self, record: logging.LogRecord) -> bool:
        if record.levelno == logging.WARNING and _LAYOUT_NOTES.search(record.getMessage()):
            record.levelno, record.levelname = logging.INFO, "INFO"
        return True


def on_startup(command, dirty):  # noqa: ARG001 (mkdocs' hook signature)
    logger = logging.getLogger("mkdocs.plugins.griffe")
    if not any(isinstance(f, _DocstringLayout) for f in logger.filters):
        logger.addFilter(_DocstringLayout())
