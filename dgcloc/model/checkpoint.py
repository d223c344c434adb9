"""Weights files: import of the authors' Lightning checkpoints and dgcloc's own format.

Both are read with :func:`dgcloc.io.safe_load.load_torch_file`, which never executes pickled
code and maps Lightning/argparse objects to plain dicts. Authors' storages are tagged
``cuda:0``; everything is loaded on CPU.
"""

from __future__ import annotations

import dataclasses
import re
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from ..errors import DgclocError
from ..io.atomic import atomic_path
from ..io.safe_load import first_line, load_torch_file
from ..layout import DEFAULT_WEIGHTS
from .config import DGCGNNConfig
from .dgcgnn import DGCGNN

FORMAT = "dgcloc-dgcgnn"
VERSION = 1
# Config fields that files of this version may still carry but the model no longer has: the
# match threshold became an inference argument (config.MATCH_THRESHOLD).
_DROPPED_CONFIG_FIELDS = ("match_threshold",)


class WeightsError(DgclocError, ValueError):
    """A weights file is missing, truncated, corrupted, unsafe or does not fit the model."""


# --------------------------------------------------------------------------- authors' layout

_ENCODERS = {
    "raw_matcher.kp2d_enc.": "pos_encoder.",
    "raw_matcher.color_enc.": "color_encoder.",
    "classifier.encoder.": "classifier.encoder.",
}
_ENCODER_RULES = [
    (r"conv_in\.0\.(weight|bias)", r"input.\1"),
    (r"conv_(\d+)\.preconv\.0\.(weight|bias)", r"blocks.\1.pre.\2"),
    (r"conv_(\d+)\.conv([12])\.0\.(weight|bias)", r"blocks.\1.conv\2.\3"),
]
_LOFTR = r"((?:q_proj|k_proj|v_proj|merge)\.weight|mlp\.[02]\.weight|norm[12]\.(?:weight|bias))"
_RULES = [
    (r"raw_matcher\.bin_score", "bin_cost"),
    (r"raw_matcher\.attention\.att\.layers\.(\d+)\.(conv[123]\.weight)", r"init_layers.\1.\2"),
    (rf"raw_matcher\.attention\.att\.layers\.(\d+)\.{_LOFTR}", r"init_layers.\1.\2"),
    (rf"raw_matcher\.hier_matcher\.att_l([12])\.{_LOFTR}", r"hierarchical.level\1.\2"),
    (r"classifier\.conv_out\.(weight|bias)", r"classifier.head.\1"),
    (r"gcn_encoding\.layer\.(conv[123]\.weight)", r"global_graph.edge.\1"),
    (r"gcn_encoding\.layer\.ang_embedding\.div_term", "global_graph.angle_embedding.div_term"),
    (r"gcn_encoding\.layer\.proj1\.(weight|bias)", r"global_graph.angle_proj.\1"),
    (r"gcn_encoding\.layer\.multiheadatt\.proj_([qkvp])\.(weight|bias)", r"global_graph.\1.\2"),
    (r"gcn_encoding\.layer\.proj2\.(weight|bias)", r"global_graph.out.\1"),
    (r"gcn_encoding\.layer\.norm\.(weight|bias)", r"global_graph.norm.\1"),
]
_SHARED_ALIAS = ("raw_matcher.kp3d_enc.", "raw_matcher.kp2d_enc.")


def _our_name(key: str) -> str | None:
    """Authors' state-dict key (without ``matcher.``) -> our parameter name, None if unknown."""
    rules, prefix = _RULES, ""
    for src, dst in _ENCODERS.items():
        if key.startswith(src):
            rules, prefix, key = _ENCODER_RULES, dst, key[len(src) :]
            break
    for pattern, target in rules:
        match = re.fullmatch(pattern, key)
        if match is not None:
            return prefix + match.expand(target)
    return None


def _authors_config(hparams: Any, keys: set[str], path: Path) -> DGCGNNConfig:
    if not isinstance(hparams, dict):
        raise WeightsError("checkpoint has no hyper_parameters dict", path)
    matcher = hparams.get("matcher_class")
    if matcher != "OTMatcherCls":
        raise WeightsError(f"unsupported matcher_class {matcher!r} (need 'OTMatcherCls')", path)
    if hparams.get("p3d_type", "bvs") != "bvs":
        raise WeightsError(f"unsupported p3d_type {hparams.get('p3d_type')!r} (need 'bvs')", path)
    if not hparams.get("share_kp2d_enc", False):
        raise WeightsError("checkpoint does not share the 2D/3D position encoder", path)
    layers = hparams.get("att_layers")
    if not isinstance(layers, list | tuple) or any(x not in ("self", "cross") for x in layers):
        raise WeightsError(f"bad att_layers {layers!r}", path)
    has = lambda prefix: any(k.startswith(prefix) for k in keys)  # noqa: E731
    return DGCGNNConfig(
        att_layers=tuple(layers),
        use_color=has("raw_matcher.color_enc."),
        global_embedding="gcn" if has("gcn_encoding.") else "off",
        use_cluster_attention=has("raw_matcher.hier_matcher."),
    )


def _convert_authors(ckpt: Any, path: Path) -> tuple[DGCGNNConfig, dict[str, Tensor]]:
    if not isinstance(ckpt, dict) or not isinstance(ckpt.get("state_dict"), dict):
        raise WeightsError("not a Lightning checkpoint (no state_dict)", path)
    raw = {}
    for key, value in ckpt["state_dict"].items():
        if not isinstance(key, str) or not key.startswith("matcher."):
            raise WeightsError(f"unexpected state_dict key {key!r}", path)
        if not isinstance(value, Tensor):
            raise WeightsError(f"{key} is not a tensor", path)
        raw[key[len("matcher.") :]] = value
    # The shared position encoder is stored under both names; keep one after checking equality.
    for key in [k for k in raw if k.startswith(_SHARED_ALIAS[0])]:
        twin = _SHARED_ALIAS[1] + key[len(_SHARED_ALIAS[0]) :]
        alias = raw.pop(key)
        if twin not in raw or not torch.equal(raw[twin], alias):
            raise WeightsError(f"{key} is not a copy of {twin}", path)
    cfg = _authors_config(ckpt.get("hyper_parameters"), set(raw), path)
    expected = DGCGNN(cfg).state_dict()
    state: dict[str, Tensor] = {}
    for key, value in raw.items():
        name = _our_name(key)
        if name is None or name not in expected:
            raise WeightsError(f"unknown tensor {key}", path)
        target = expected[name].shape
        if value.shape != target:
            if value.numel() != target.numel() or value.shape[: len(target)] != target:
                raise WeightsError(
                    f"{key} has shape {tuple(value.shape)}, need {tuple(target)}", path
                )
            value = value.reshape(target)  # 1x1 convolutions -> linear layers
        state[name] = value.detach().float().contiguous().clone()
    missing = sorted(set(expected) - set(state))
    if missing:
        raise WeightsError(f"checkpoint lacks {len(missing)} tensors, e.g. {missing[0]}", path)
    return cfg, state


# --------------------------------------------------------------------------- public API


def _read(path: Path) -> tuple[DGCGNNConfig, dict[str, Tensor]]:
    ckpt = load_torch_file(path, "weights", WeightsError)
    if isinstance(ckpt, dict) and ckpt.get("format") == FORMAT:
        if ckpt.get("version") != VERSION:
            raise WeightsError(f"unsupported {FORMAT} version {ckpt.get('version')!r}", path)
        try:
            config = ckpt["config"]
            if isinstance(config, DGCGNNConfig):  # re-validated: unpickling skips __init__
                config = dataclasses.asdict(config)
            config = {k: v for k, v in dict(config).items() if k not in _DROPPED_CONFIG_FIELDS}
            cfg = DGCGNNConfig.from_dict(config)
        except (KeyError, TypeError, ValueError) as exc:
            raise WeightsError(f"bad config ({exc})", path) from None
        state = ckpt.get("state_dict")
        if not isinstance(state, dict) or not all(isinstance(v, Tensor) for v in state.values()):
            raise WeightsError("bad state_dict", path)
        return cfg, state
    return _convert_authors(ckpt, path)


def _marks(path: str | Path) -> dict:
    """The marks of a dgcloc weights file, checked: ``adaptation`` (the map it was adapted to)
    and ``detector`` (its training keypoints); empty for other files (the authors')."""
    ckpt = load_torch_file(Path(path), "weights", WeightsError)
    if not (isinstance(ckpt, dict) and ckpt.get("format") == FORMAT):
        return {}
    mark, detector = ckpt.get("adaptation"), ckpt.get("detector")
    if mark is not None and not (isinstance(mark, dict) and all(
            isinstance(k, str) and (isinstance(v, str | int) or (
                k == "images" and isinstance(v, list) and all(isinstance(n, str) for n in v)))
            for k, v in mark.items())):
        raise WeightsError("bad adaptation record", path)
    if detector is not None and not isinstance(detector, str):
        raise WeightsError("bad detector record", path)
    return {"adaptation": mark, "detector": detector}


def read_adaptation(path: str | Path) -> dict | None:
    """The ``adaptation`` mark of a dgcloc weights file (None: not scene-adapted)."""
    return _marks(path).get("adaptation")


def read_detector(path: str | Path) -> str | None:
    """The keypoints a dgcloc weights file was trained on (``sift``, ``xfeat``, ``sift+xfeat``);
    None when the file does not say (older files, the authors' checkpoints)."""
    return _marks(path).get("detector")


def weights_detector(path: str | Path) -> str | None:
    """The keypoints weights were trained on, where known: the shipped ones and their
    adaptations are SIFT's (docs/model_card.md); trained files record theirs
    (:func:`read_detector`); older and the authors' files do not say."""
    if Path(path).resolve() == DEFAULT_WEIGHTS.resolve():
        return "sift"
    marks = _marks(path)
    return "sift" if marks.get("adaptation") is not None else marks.get("detector")


def load_matcher(path: str | Path, device: str | torch.device = "cpu") -> DGCGNN:
    """Load a dgcloc weights file or an authors' Lightning checkpoint, in eval mode.

    It changes no process-wide setting; CPU forwards get 15-25 % faster when the program opts in
    to :func:`dgcloc.performance.allocator.keep_freed_memory`.
    """
    path = Path(path)
    cfg, state = _read(path)
    model = DGCGNN(cfg)
    try:
        model.load_state_dict(state, strict=True)
    except RuntimeError as exc:
        raise WeightsError(f"weights do not fit the model ({first_line(exc)})", path) from None
    return model.to(device).eval()


def save_matcher(model: DGCGNN, path: str | Path, half: bool = False,
                 adaptation: dict[str, str | int | list[str]] | None = None,
                 detector: str | None = None) -> None:
    """Write ``model`` in dgcloc's format (loadable with ``torch.load(weights_only=True)``).

    ``half`` stores the weight matrices in float16 (half the size, as the shipped weights);
    buffers and scalars stay float32. Loading casts back to float32. ``adaptation`` marks
    weights fine-tuned to one map (``dgcloc adapt``: the map's digest, the steps), which
    verify with their own rule (:func:`dgcloc.verification.default_for`). ``detector`` names
    the keypoints of the training samples (:func:`read_detector`).
    """
    buffers = {name for name, _ in model.named_buffers()}

    def stored(name: str, value: Tensor) -> Tensor:
        value = value.detach().cpu().contiguous().clone()
        if half and value.is_floating_point() and value.numel() > 1 and name not in buffers:
            return value.half()
        return value

    payload = {
        "format": FORMAT,
        "version": VERSION,
        "config": dataclasses.asdict(model.cfg),
        "state_dict": {k: stored(k, v) for k, v in model.state_dict().items()},
    }
    if adaptation is not None:
        payload["adaptation"] = dict(adaptation)
    if detector is not None:
        payload["detector"] = detector
    with atomic_path(Path(path)) as tmp:
        torch.save(payload, tmp)


def import_authors_checkpoint(src: str | Path, dst: str | Path) -> DGCGNNConfig:
    """Convert an authors' ``.ckpt`` into a dgcloc weights file; returns the model config."""
    model = load_matcher(src)
    save_matcher(model, dst)
    return model.cfg
