"""dgcloc: descriptor-free 2D-3D matching (DGC-GNN) and visual localization."""

from .errors import DgclocError
from .geometry import Camera, Rigid3d

__version__ = "0.1.0"

__all__ = ["Camera", "DgclocError", "Rigid3d", "__version__"]
