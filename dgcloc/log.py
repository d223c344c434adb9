"""dgcloc's logger: library code warns through it; the CLI prints ``warning: …`` lines.

Library users see the warnings through the standard :mod:`logging` machinery (Python's
last-resort handler prints them to stderr when no handler is configured).
"""

from __future__ import annotations

import logging

logger = logging.getLogger("dgcloc")
