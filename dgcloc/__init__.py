"""dgcloc: descriptor-free 2D-3D matching (DGC-GNN) and visual localization."""

from pathlib import Path

from .errors import DgclocError
from .layout import DEFAULT_WEIGHTS, default_weights

__version__ = "0.1.0"


def load_matcher(path: str | Path | None = None, device: str = "cpu"):
    """The DGC-GNN matcher (a ``torch.nn.Module`` in eval mode).

    ``path`` is a dgcloc weights file or the authors' Lightning checkpoint; ``None`` gives the
    weights shipped with dgcloc (docs/model_card.md).
    """
    from .model import load_matcher as _load

    return _load(default_weights() if path is None else path, device)


def __getattr__(name: str):
    """``Camera`` and ``Rigid3d`` on first use: they need pycolmap, which ``dgcloc --help`` and
    the import of a stage's config should not pay for."""
    if name in ("Camera", "Rigid3d"):
        from . import geometry

        return getattr(geometry, name)
    raise AttributeError(f"module 'dgcloc' has no attribute {name!r}")


__all__ = ["Camera", "DEFAULT_WEIGHTS", "DgclocError", "Rigid3d", "__version__", "load_matcher"]
