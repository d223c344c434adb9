"""Training checkpoints (``last.ckpt``, ``best.ckpt``): read without running pickled code, and
exported as the weights file that ``--weights`` loads."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict
from pathlib import Path

from ..errors import DgclocError
from ..io.safe_load import first_line, load_torch_file
from ..model import DGCGNN, DGCGNNConfig, save_matcher
from .config import TrainConfig
from .datasets import CachedSampleDataset

_STATE_KEYS = ("config", "model", "optimizer", "epoch", "batch_index", "step", "best_val",
               "history", "val_history")


def load_checkpoint(path: Path) -> dict:
    """A training checkpoint's state (``last.ckpt``, ``best.ckpt``) on CPU, read without
    running pickled code (:func:`~dgcloc.io.safe_load.load_torch_file`), with clear errors."""
    path = Path(path)
    state = load_torch_file(path, "training checkpoint")
    if not isinstance(state, dict) or state.get("format") != "dgcloc-train":
        raise DgclocError("not a dgcloc training checkpoint", path)
    if isinstance(state.get("config"), TrainConfig):
        state["config"] = asdict(state["config"])
    missing = [k for k in _STATE_KEYS if k not in state]
    if missing:
        raise DgclocError(f"training checkpoint lacks {missing}", path)
    if not isinstance(state["config"], dict) or not isinstance(state["model"], dict):
        raise DgclocError("training checkpoint has a malformed config or model", path)
    return state


def trained_detector(train_sets: Sequence, init_weights: str | None) -> str | None:
    """The keypoints the weights learn from: the detectors of the cached SfM and RGB-D samples
    (synthetic renders have none) and of the start weights, joined by "+" (None: unknown)."""
    from ..model import weights_detector

    found = {ds.cache.source.get("config", {}).get("extract", {}).get("detector", "sift")
             for ds in train_sets if isinstance(ds, CachedSampleDataset)
             and ds.cache.source.get("kind") in ("sfm", "rgbd")}
    start = None if init_weights is None else weights_detector(init_weights)
    if start:
        found |= set(start.split("+"))
    return "+".join(sorted(found)) or None


def export_weights(checkpoint: Path, weights: Path, half: bool = False) -> int:
    """Write a training checkpoint's model as a weights file (what ``--weights`` loads;
    ``half``: float16 storage, as the shipped weights). Returns the checkpoint's step."""
    state = load_checkpoint(checkpoint)
    try:
        # The model's own configuration (a run from init_weights has no overrides); older
        # checkpoints only hold the overrides.
        config = state.get("model_config") or state["config"].get("model", {})
        model = DGCGNN(DGCGNNConfig(**config))
        model.load_state_dict(state["model"])
    except (TypeError, ValueError, RuntimeError) as exc:
        raise DgclocError(f"checkpoint does not fit the model ({first_line(exc)})",
                          checkpoint) from None
    save_matcher(model.eval(), weights, half=half, detector=state.get("detector"))
    return int(state["step"])
