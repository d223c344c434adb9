"""DGC-GNN matcher (CVPR 2024): model, weights import and benchmark."""

from .checkpoint import WeightsError, import_authors_checkpoint, load_matcher, save_matcher
from .config import DGCGNNConfig
from .dgcgnn import DGCGNN

__all__ = [
    "DGCGNN",
    "DGCGNNConfig",
    "WeightsError",
    "import_authors_checkpoint",
    "load_matcher",
    "save_matcher",
]
