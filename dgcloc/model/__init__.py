"""DGC-GNN matcher (CVPR 2024): the model, its configuration and weights files.

The names below are imported on first use, so that :mod:`.config` (the hyper-parameters and
:data:`~.config.MATCH_THRESHOLD`) can be read by torch-free code, such as the matcher options
of a ``sift-nn`` run, without importing torch.
"""

from __future__ import annotations

import importlib
from typing import Any

_EXPORTS = {
    ".checkpoint": ("WeightsError", "import_authors_checkpoint", "load_matcher", "read_adaptation",
                    "read_detector", "save_matcher", "weights_detector"),
    ".config": ("MATCH_THRESHOLD", "DGCGNNConfig"),
    ".dgcgnn": ("DGCGNN",),
}
_HOME = {name: module for module, names in _EXPORTS.items() for name in names}

__all__ = sorted(_HOME)


def __getattr__(name: str) -> Any:
    if name not in _HOME:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    return getattr(importlib.import_module(_HOME[name], __name__), name)


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
