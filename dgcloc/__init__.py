"""dgcloc: descriptor-free 2D-3D matching (DGC-GNN) and visual localization."""

from pathlib import Path

from .errors import DgclocError
from .geometry import Camera, Rigid3d

__version__ = "0.1.0"

DEFAULT_WEIGHTS = Path(__file__).parent / "weights" / "dgcgnn_dgcloc.pt"


def load_matcher(path: str | Path | None = None, device: str = "cpu"):
    """The DGC-GNN matcher (a ``torch.nn.Module`` in eval mode).

    ``path`` is a dgcloc weights file or the authors' Lightning checkpoint; ``None`` gives the
    weights shipped with dgcloc (docs/model_card.md).
    """
    from .model import load_matcher as _load

    if path is None:
        if not DEFAULT_WEIGHTS.exists():
            raise DgclocError("no default DGC-GNN weights are shipped yet; give a weights path")
        path = DEFAULT_WEIGHTS
    return _load(path, device)


__all__ = ["Camera", "DEFAULT_WEIGHTS", "DgclocError", "Rigid3d", "__version__", "load_matcher"]
