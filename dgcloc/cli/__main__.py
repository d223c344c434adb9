"""``python -m dgcloc.cli``: the same entry point as the ``dgcloc`` command."""

from . import main

main()
