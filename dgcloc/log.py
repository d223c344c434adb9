"""dgcloc's logger: library code warns through it; the CLI prints ``warning: …`` lines.

Library users see the warnings through the standard :mod:`logging` machinery (Python's
last-resort handler prints them to stderr when no handler is configured).
"""

from __future__ import annotations

import logging

logger = logging.getLogger("dgcloc")


def plural(count: int, one: str, many: str | None = None) -> str:
    """``1 query``, ``3 queries``: counts in messages (``many`` defaults to ``one`` + s)."""
    return f"{count} {one if count == 1 else many or one + 's'}"
