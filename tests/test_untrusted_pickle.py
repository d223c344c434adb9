"""Crafted pickles never run: every file-reading path refuses them in one line (docs/trust.md).

Each payload creates ``marker`` when it is unpickled; no loader may let it appear.
"""

from __future__ import annotations

import argparse
import builtins
import json
import math
import os
import pickle
import shlex
import subprocess
import sys
import types
from collections.abc import Callable
from dataclasses import asdict
from functools import partial
from pathlib import Path

import numpy as np
import pytest
import torch

from dgcloc.demo import DEMO_IMAGES
from dgcloc.errors import DgclocError
from dgcloc.io.safe_load import load_torch_file
from dgcloc.model import DGCGNN, DGCGNNConfig, WeightsError, import_authors_checkpoint, load_matcher
from dgcloc.training import cache as cache_module
from dgcloc.training.checkpoints import export_weights, load_checkpoint
from dgcloc.training.config import TrainConfig
from dgcloc.training.sfm_samples import SfmScene
from dgcloc.training.trainer import Trainer

PAYLOADS = ("os.system", "exec", "subprocess")
TORCH_FILES = ("training", "weights", "lightning", "raw")


class _Payload:
    """Unpickling it runs code that creates ``marker``."""

    def __init__(self, kind: str, marker: Path) -> None:
        self.kind, self.marker = kind, marker

    def __reduce__(self) -> tuple:
        if self.kind == "os.system":
            return (os.system, (f"touch {shlex.quote(str(self.marker))}",))
        if self.kind == "exec":
            return (builtins.exec, (f"open({str(self.marker)!r}, 'w').close()",))
        return (subprocess.run, (["touch", str(self.marker)],))


@pytest.fixture(scope="module")
def model_state() -> dict[str, torch.Tensor]:
    torch.manual_seed(0)
    return DGCGNN(DGCGNNConfig.gomatch()).state_dict()


@pytest.fixture(scope="module")
def samples(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("samples")
    return cache_module.main("synthetic", root / "s.h5", n=1, seed=0, textures=[DEMO_IMAGES],
                             progress=False)


def _train_config(tmp_path: Path, samples: Path) -> TrainConfig:
    return TrainConfig(output=str(tmp_path / "run"), train_caches=[str(samples)], batch_size=1,
                       npts=(10, 64), num_threads=1, model=asdict(DGCGNNConfig.gomatch()))


def _lightning_checkpoint(payload: _Payload, path: Path, state: dict) -> None:
    """As the authors' PL checkpoints: argparse hparams, a Lightning callback keyed by class
    (payloads in both; the first also runs where Lightning is not installed)."""
    name = "pytorch_lightning.callbacks.model_checkpoint"
    module = types.ModuleType(name)

    class ModelCheckpoint:
        def __init__(self) -> None:
            self.monitor, self.note = "val/loss", payload

    ModelCheckpoint.__module__, ModelCheckpoint.__qualname__ = name, "ModelCheckpoint"
    module.ModelCheckpoint = ModelCheckpoint
    with pytest.MonkeyPatch.context() as mp:
        for parent in ("pytorch_lightning", "pytorch_lightning.callbacks"):
            mp.setitem(sys.modules, parent, types.ModuleType(parent))
        mp.setitem(sys.modules, name, module)
        torch.save({
            "epoch": 3, "global_step": 120, "pytorch-lightning_version": "1.4.9",
            "state_dict": {f"matcher.{k}": v for k, v in list(state.items())[:4]},
            "hyper_parameters": argparse.Namespace(
                matcher_class="OTMatcherCls", p3d_type="bvs", share_kp2d_enc=True,
                att_layers=["self", "cross"], note=payload),
            "callbacks": {ModelCheckpoint: ModelCheckpoint()},
        }, path)


def _write(kind: str, payload: _Payload, path: Path, state: dict) -> Path:
    """A file of ``kind`` that looks like what dgcloc reads, with ``payload`` inside."""
    if kind == "training":
        torch.save({
            "format": "dgcloc-train", "config": asdict(TrainConfig()), "model": state,
            "optimizer": {"state": {}, "param_groups": [{"lr": 1e-3, "params": [0]}]},
            "epoch": 0, "batch_index": 1, "step": 1, "best_val": math.inf,
            "history": [{"epoch": 0, "step": 1, "loss": 2.5, "note": payload}],
            "val_history": [],
        }, path)
    elif kind == "weights":
        torch.save({"format": "dgcloc-dgcgnn", "version": 1,
                    "config": {**asdict(DGCGNNConfig.gomatch()), "note": payload},
                    "state_dict": state}, path)
    elif kind == "lightning":
        _lightning_checkpoint(payload, path, state)
    else:
        path.write_bytes(pickle.dumps({"format": "dgcloc-train", "model": payload}, protocol=2))
    return path


def _megadepth(root: Path, payload: _Payload) -> Path:
    """D2-Net's scene_info layout with the payload inside an object array."""
    (root / "scene_info").mkdir(parents=True)
    obs = np.empty(2, dtype=object)
    obs[:] = [{1: (0.5, 0.5)}, payload]
    np.savez(root / "scene_info" / "0000.npz", image_paths=np.array(["a.jpg", "b.jpg"]),
             intrinsics=np.stack([np.eye(3)] * 2), poses=np.stack([np.eye(4)] * 2),
             points3D_id_to_2D=obs, overlap_matrix=-np.ones((2, 2)))
    return root


def _refused(call: Callable[[], object], marker: Path, error: type = DgclocError) -> str:
    """The one-line message ``call`` fails with; the payload must not have run."""
    with pytest.raises(error) as info:
        call()
    message = str(info.value)
    assert "\n" not in message, message
    assert not marker.exists(), "the payload ran"
    return message


@pytest.mark.parametrize("kind", PAYLOADS)
def test_the_payloads_run_when_unpickled(tmp_path: Path, kind: str) -> None:
    """The control: plain pickle runs them, so a loader that does would fail these tests."""
    marker = tmp_path / "pwned"
    pickle.loads(pickle.dumps(_Payload(kind, marker)))
    assert marker.exists()


def _library_loaders(tmp_path: Path, samples: Path) -> dict[str, Callable[[Path], object]]:
    return {
        "load_torch_file": load_torch_file,
        "load_matcher": load_matcher,
        "import_authors_checkpoint": lambda p: import_authors_checkpoint(p, tmp_path / "o.pt"),
        "load_checkpoint": load_checkpoint,
        "export_weights": lambda p: export_weights(p, tmp_path / "o.pt"),
        "Trainer.resume": Trainer(_train_config(tmp_path, samples)).resume,
    }


@pytest.mark.parametrize("payload", PAYLOADS)
@pytest.mark.parametrize("kind", TORCH_FILES)
def test_library_loaders_refuse_pickled_code(tmp_path, model_state, samples, kind, payload):
    marker = tmp_path / "pwned"
    path = _write(kind, _Payload(payload, marker), tmp_path / f"{kind}.ckpt", model_state)
    for name, load in _library_loaders(tmp_path, samples).items():
        message = _refused(partial(load, path), marker)
        assert message.startswith(f"{path}: refusing to load pickled global "), (name, message)
        assert "could run code" in message, name
    assert not (tmp_path / "o.pt").exists()


def test_weights_loaders_raise_weights_error(tmp_path, model_state):
    marker = tmp_path / "pwned"
    path = _write("weights", _Payload("os.system", marker), tmp_path / "w.pt", model_state)
    for load in (load_matcher, lambda p: import_authors_checkpoint(p, tmp_path / "o.pt")):
        message = _refused(partial(load, path), marker, WeightsError)
        assert "posix.system" in message or "nt.system" in message


def test_clean_files_still_load(tmp_path, samples):
    """The loader keeps what dgcloc writes: a real run's checkpoint resumes and exports."""
    trainer = Trainer(_train_config(tmp_path, samples))
    trainer.cfg.max_steps = 1
    trainer.fit(progress=False)
    ckpt = tmp_path / "run" / "last.ckpt"
    assert load_checkpoint(ckpt)["best_val"] == math.inf
    resumed = Trainer(_train_config(tmp_path, samples))
    resumed.resume(ckpt)
    assert resumed.step == 1 and resumed.history == trainer.history
    assert export_weights(ckpt, tmp_path / "w.pt") == 1
    assert load_matcher(tmp_path / "w.pt").cfg == DGCGNNConfig.gomatch()


def test_restricted_fallback_keeps_what_checkpoints_hold(tmp_path, samples):
    """Past weights_only=True (which refuses argparse and dataclasses): tensors, containers,
    numbers, strings, dtypes and the config dataclasses still load."""
    from collections import OrderedDict

    value = {"hp": argparse.Namespace(lr=1e-3), "cfg": DGCGNNConfig.gomatch(),
             "t": OrderedDict(w=torch.arange(3.0)), "size": torch.Size([2, 3]),
             "dtype": torch.float16, "set": {1, 2}, "frozen": frozenset("ab"),
             "misc": [None, True, 1.5, math.inf, "x", b"y", (1, 2)]}
    torch.save(value, tmp_path / "v.pt")
    with pytest.raises(pickle.UnpicklingError):
        torch.load(tmp_path / "v.pt", weights_only=True)
    loaded = load_torch_file(tmp_path / "v.pt")
    assert loaded["hp"] == {"lr": 1e-3} and loaded["cfg"] == DGCGNNConfig.gomatch()
    assert torch.equal(loaded["t"]["w"], torch.arange(3.0)) and loaded["size"] == (2, 3)
    assert (loaded["dtype"], loaded["set"], loaded["frozen"]) == (torch.float16, {1, 2},
                                                                  frozenset("ab"))
    assert loaded["misc"] == value["misc"]
    torch.manual_seed(0)
    model = DGCGNN(DGCGNNConfig.gomatch())
    torch.save({"format": "dgcloc-dgcgnn", "version": 1, "config": model.cfg,
                "state_dict": model.state_dict()}, tmp_path / "w.pt")
    assert load_matcher(tmp_path / "w.pt").cfg == model.cfg
    trainer = Trainer(_train_config(tmp_path, samples))
    torch.save({**trainer.state(), "config": trainer.cfg}, tmp_path / "t.ckpt")
    assert load_checkpoint(tmp_path / "t.ckpt")["config"] == asdict(trainer.cfg)


@pytest.mark.parametrize("payload", PAYLOADS)
def test_megadepth_scene_info_needs_trust_pickle(tmp_path, payload):
    marker = tmp_path / "pwned"
    root = _megadepth(tmp_path / "md", _Payload(payload, marker))
    for call in (
        lambda: SfmScene.from_megadepth(root, "0000"),
        lambda: cache_module.make_source("sfm", megadepth=root, scenes=["0000"]),
        lambda: cache_module.main("sfm", tmp_path / "x.h5", megadepth=root, scenes=["0000"],
                                  progress=False),
    ):
        message = _refused(call, marker)
        assert "pickled Python objects" in message and "--trust-pickle" in message
    assert not (tmp_path / "x.h5").exists()


def test_megadepth_pickle_file_in_npz_clothing_is_refused(tmp_path):
    marker = tmp_path / "pwned"
    (tmp_path / "scene_info").mkdir()
    path = tmp_path / "scene_info" / "0000.npz"
    path.write_bytes(pickle.dumps(_Payload("os.system", marker)))
    assert "not an .npz file" in _refused(lambda: SfmScene.from_megadepth(tmp_path, "0000"),
                                          marker)


def _cli(*args: str | Path) -> subprocess.CompletedProcess:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "COLUMNS": "80"}
    return subprocess.run([sys.executable, "-m", "dgcloc.cli", *map(str, args)],
                          capture_output=True, text=True, env=env, timeout=120)


def _cli_commands(tmp_path: Path, samples: Path, files: dict[str, Path]) -> dict[str, list]:
    config = tmp_path / "C.json"
    config.write_text(json.dumps(asdict(_train_config(tmp_path, samples))))
    out = tmp_path / "out.pt"
    return {
        "weights export": ["weights", "export", files["training"], out],
        "weights export (raw pickle)": ["weights", "export", files["raw"], out],
        "weights import": ["weights", "import", files["lightning"], out],
        "train --resume": ["train", "--config", config, "--resume", files["training"]],
        "evaluate-matching --weights": ["evaluate-matching", "--samples", samples, "--output",
                                        tmp_path / "eval", "--weights", files["weights"]],
        "train-data megadepth": ["train-data", "sfm", "--megadepth", files["megadepth"],
                                 "--scene", "0000", "--output", tmp_path / "md.h5"],
    }


@pytest.mark.parametrize("command", ["weights export", "weights export (raw pickle)",
                                     "weights import", "train --resume",
                                     "evaluate-matching --weights", "train-data megadepth"])
def test_cli_refuses_pickled_code(tmp_path, model_state, samples, command):
    marker = tmp_path / "pwned"
    payload = _Payload("os.system", marker)
    files = {k: _write(k, payload, tmp_path / f"{k}.ckpt", model_state) for k in TORCH_FILES}
    files["megadepth"] = _megadepth(tmp_path / "md", payload)
    proc = _cli(*_cli_commands(tmp_path, samples, files)[command])
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode == 1, proc.stderr[-2000:]
    assert len(lines) == 1 and lines[0].startswith("error: "), proc.stderr[-2000:]
    assert "refusing to load pickled global" in lines[0] or "--trust-pickle" in lines[0]
    assert not marker.exists()
    assert not (tmp_path / "out.pt").exists() and not (tmp_path / "md.h5").exists()
