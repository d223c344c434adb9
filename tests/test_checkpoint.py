"""Weights files: authors' Lightning checkpoint import, dgcloc format, and refusal of bad files."""

from __future__ import annotations

import os
import pickle
import sys
import types
from pathlib import Path

import numpy as np
import pytest
import torch

from dgcloc.errors import DgclocError
from dgcloc.model import (
    DGCGNN,
    DGCGNNConfig,
    WeightsError,
    import_authors_checkpoint,
    load_matcher,
    save_matcher,
)

FIXTURES = Path(__file__).resolve().parents[1].parent / "shared" / "fixtures" / "dgcgnn_reference"
CKPT = FIXTURES / "dgcgnn_reference_random.ckpt"
needs_fixtures = pytest.mark.skipif(not CKPT.is_file(), reason="../shared fixtures not available")


def _inputs(seed: int = 0) -> tuple[torch.Tensor, ...]:
    gen = torch.Generator().manual_seed(seed)
    return (
        torch.rand(60, 2, generator=gen) - 0.5,
        torch.rand(60, 3, generator=gen) * 2 - 1,
        torch.rand(70, 2, generator=gen) - 0.5,
        torch.rand(70, 3, generator=gen) * 2 - 1,
    )


def _scores(model: DGCGNN) -> torch.Tensor:
    with torch.inference_mode():
        return model(*_inputs())["scores"]


@needs_fixtures
def test_import_authors_checkpoint(tmp_path: Path) -> None:
    dst = tmp_path / "dgcgnn.pt"
    cfg = import_authors_checkpoint(CKPT, dst)
    assert cfg == DGCGNNConfig()  # the released configuration
    payload = torch.load(dst, weights_only=True)
    assert payload["format"] == "dgcloc-dgcgnn" and payload["version"] == 1
    assert DGCGNNConfig.from_dict(payload["config"]) == cfg
    state = payload["state_dict"]
    assert len(state) == 241  # 240 parameters + the angular div_term buffer, kp3d_enc deduplicated
    assert state["bin_cost"].shape == () and float(state["bin_cost"]) == 1.0
    authors = torch.load(CKPT, map_location="cpu", weights_only=True)["state_dict"]
    np.testing.assert_array_equal(
        state["global_graph.edge.conv2.weight"].numpy(),
        authors["matcher.gcn_encoding.layer.conv2.weight"].squeeze().numpy(),
    )
    np.testing.assert_array_equal(
        state["pos_encoder.blocks.11.conv2.bias"].numpy(),
        authors["matcher.raw_matcher.kp3d_enc.conv_11.conv2.0.bias"].numpy(),
    )


@needs_fixtures
def test_converted_weights_match_the_checkpoint(tmp_path: Path) -> None:
    dst = tmp_path / "dgcgnn.pt"
    import_authors_checkpoint(CKPT, dst)
    direct, converted = load_matcher(CKPT), load_matcher(dst)
    assert not direct.training and not converted.training
    assert torch.equal(_scores(direct), _scores(converted))


def test_save_and_load_round_trip(tmp_path: Path) -> None:
    torch.manual_seed(0)
    model = DGCGNN(DGCGNNConfig.gomatch()).eval()
    save_matcher(model, tmp_path / "g.pt")
    loaded = load_matcher(tmp_path / "g.pt")
    assert loaded.cfg == model.cfg
    assert torch.equal(_scores(model), _scores(loaded))


def test_files_with_the_former_match_threshold_field_load(tmp_path: Path) -> None:
    """Version-1 files written while the threshold was a config field (e.g. the shipped weights)
    still load: the field is dropped, the threshold is now given at inference."""
    import dgcloc

    torch.manual_seed(0)
    model = DGCGNN(DGCGNNConfig.gomatch()).eval()
    save_matcher(model, tmp_path / "g.pt")
    payload = torch.load(tmp_path / "g.pt", weights_only=True)
    payload["config"]["match_threshold"] = 0.7
    torch.save(payload, tmp_path / "old.pt")
    assert load_matcher(tmp_path / "old.pt").cfg == model.cfg
    assert torch.equal(_scores(load_matcher(tmp_path / "old.pt")), _scores(model))
    if dgcloc.DEFAULT_WEIGHTS.exists():
        assert dgcloc.load_matcher().cfg == DGCGNNConfig()


@needs_fixtures
def test_old_lightning_globals_use_the_restricted_unpickler(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """PL < 1.5 keyed callbacks by class and could store an argparse Namespace: such a file is
    refused by weights_only=True but loads through the restricted fallback, without Lightning."""
    import argparse

    name = "pytorch_lightning.callbacks.model_checkpoint"
    module = types.ModuleType(name)

    class ModelCheckpoint:
        def __init__(self) -> None:
            self.monitor = "val/loss"

    ModelCheckpoint.__module__, ModelCheckpoint.__qualname__ = name, "ModelCheckpoint"
    module.ModelCheckpoint = ModelCheckpoint
    for parent in ("pytorch_lightning", "pytorch_lightning.callbacks"):
        monkeypatch.setitem(sys.modules, parent, types.ModuleType(parent))
    monkeypatch.setitem(sys.modules, name, module)
    ckpt = torch.load(CKPT, map_location="cpu", weights_only=True)
    del ckpt["optimizer_states"]  # not read by the loader; keeps the pure-Python unpickling short
    ckpt["callbacks"] = {ModelCheckpoint: ModelCheckpoint()}
    ckpt["hyper_parameters"] = argparse.Namespace(**ckpt["hyper_parameters"])
    torch.save(ckpt, tmp_path / "old.ckpt")
    monkeypatch.undo()
    assert name not in sys.modules
    with pytest.raises(pickle.UnpicklingError):
        torch.load(tmp_path / "old.ckpt", map_location="cpu", weights_only=True)
    assert torch.equal(_scores(load_matcher(tmp_path / "old.ckpt")), _scores(load_matcher(CKPT)))


class _Exploit:
    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self) -> tuple:
        return (os.system, (f"touch {self.marker}",))


def _bad_files(tmp_path: Path) -> dict[str, Path]:
    files = {}
    torch.manual_seed(0)
    good = tmp_path / "good.pt"
    save_matcher(DGCGNN(DGCGNNConfig.gomatch()), good)
    data = good.read_bytes()
    files["truncated"] = tmp_path / "truncated.pt"
    files["truncated"].write_bytes(data[: len(data) // 2])
    files["random"] = tmp_path / "random.pt"
    files["random"].write_bytes(np.random.default_rng(0).bytes(4096))
    files["empty"] = tmp_path / "empty.pt"
    files["empty"].write_bytes(b"")
    marker = tmp_path / "pwned"
    files["exploit-zip"] = tmp_path / "exploit_zip.pt"
    torch.save({"state_dict": _Exploit(marker)}, files["exploit-zip"])
    files["exploit-raw"] = tmp_path / "exploit_raw.pt"
    files["exploit-raw"].write_bytes(pickle.dumps(_Exploit(marker), protocol=2))
    files["not-a-model"] = tmp_path / "other.pt"
    torch.save({"weights": torch.zeros(3)}, files["not-a-model"])
    payload = torch.load(good, weights_only=True)
    payload["state_dict"]["bin_cost"] = torch.zeros(2)
    files["wrong-shape"] = tmp_path / "wrong_shape.pt"
    torch.save(payload, files["wrong-shape"])
    files["missing"] = tmp_path / "does_not_exist.pt"
    return files


@pytest.mark.parametrize(
    "kind",
    [
        "truncated",
        "random",
        "empty",
        "exploit-zip",
        "exploit-raw",
        "not-a-model",
        "wrong-shape",
        "missing",
    ],
)
def test_bad_files_raise_weights_error(tmp_path: Path, kind: str) -> None:
    path = _bad_files(tmp_path)[kind]
    with pytest.raises(WeightsError) as info:
        load_matcher(path)
    assert str(path) in str(info.value)
    assert isinstance(info.value, ValueError) and isinstance(info.value, DgclocError)
    assert not (tmp_path / "pwned").exists()


@needs_fixtures
def test_authors_checkpoint_with_a_foreign_tensor_is_refused(tmp_path: Path) -> None:
    ckpt = torch.load(CKPT, map_location="cpu", weights_only=True)
    ckpt["state_dict"]["matcher.raw_matcher.extra.weight"] = torch.zeros(1)
    torch.save(ckpt, tmp_path / "extra.ckpt")
    with pytest.raises(WeightsError, match="unknown tensor"):
        load_matcher(tmp_path / "extra.ckpt")
    ckpt = torch.load(CKPT, map_location="cpu", weights_only=True)
    ckpt["hyper_parameters"]["matcher_class"] = "OTMatcher"
    torch.save(ckpt, tmp_path / "cls.ckpt")
    with pytest.raises(WeightsError, match="matcher_class"):
        load_matcher(tmp_path / "cls.ckpt")
