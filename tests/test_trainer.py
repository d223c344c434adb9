"""Training: loss goes down, resume is exact, two processes equal one (torchrun, gloo)."""

import json
import os
import subprocess
import sys
from dataclasses import asdict
from pathlib import Path

import numpy as np
import pytest
import torch

from dgcloc.demo import DEMO_IMAGES
from dgcloc.errors import DgclocError
from dgcloc.model import load_matcher
from dgcloc.training.cache import main as build_cache
from dgcloc.training.config import TrainConfig
from dgcloc.training.trainer import Trainer


@pytest.fixture(scope="module")
def caches(tmp_path_factory):
    root = tmp_path_factory.mktemp("samples")
    train = build_cache("synthetic", root / "train.h5", n=8, seed=0, textures=[DEMO_IMAGES],
                        progress=False)
    val = build_cache("synthetic", root / "val.h5", n=2, seed=1, textures=[DEMO_IMAGES],
                      progress=False)
    return train, val


def config(tmp_path, caches, **kw) -> TrainConfig:
    train, val = caches
    base = dict(output=str(tmp_path / "run"), train_caches=[str(train)], val_caches=[str(val)],
                batch_size=4, epochs=100, npts=(20, 192), checkpoint_every=1000, seed=3,
                num_threads=1)
    base.update(kw)
    return TrainConfig(**base)


def losses(trainer: Trainer) -> list[float]:
    return [h["loss"] for h in trainer.history]


def test_loss_decreases_when_overfitting(tmp_path, caches):
    trainer = Trainer(config(tmp_path, caches, max_steps=16, val_caches=[]))
    trainer.fit(progress=False)
    first, last = np.mean(losses(trainer)[:4]), np.mean(losses(trainer)[-4:])
    assert last < first - 0.05, (first, last)
    assert (tmp_path / "run" / "curves.png").exists()
    assert (tmp_path / "run" / "train_log.csv").read_text().count("\n") == 17


def test_resume_continues_the_exact_trajectory(tmp_path, caches):
    full = Trainer(config(tmp_path / "a", caches, max_steps=6))
    full.fit(progress=False)
    part = Trainer(config(tmp_path / "b", caches, max_steps=3))
    part.fit(progress=False)  # stops mid-epoch 1 (2 steps per epoch)
    resumed = Trainer(config(tmp_path / "b", caches, max_steps=6))
    resumed.resume(tmp_path / "b" / "run" / "last.ckpt")
    resumed.fit(progress=False)
    assert losses(resumed) == losses(full)
    assert [v["loss"] for v in resumed.val_history] == [v["loss"] for v in full.val_history]
    assert (tmp_path / "a" / "run" / "best_weights.pt").exists()


def test_resume_takes_the_learning_rate_of_the_config(tmp_path, caches):
    """A fine-tune resumes the optimiser state but runs at the lr it was asked for."""
    part = Trainer(config(tmp_path, caches, max_steps=1, val_caches=[]))
    part.fit(progress=False)
    tuned = Trainer(config(tmp_path, caches, max_steps=2, val_caches=[], lr=1e-4))
    tuned.resume(tmp_path / "run" / "last.ckpt")
    assert [g["lr"] for g in tuned.optimizer.param_groups] == [1e-4]
    assert tuned.step == 1


@pytest.mark.slow
def test_torchrun_two_processes_match_one(tmp_path, caches):
    single = Trainer(config(tmp_path / "single", caches, max_steps=3, val_caches=[]))
    single.fit(progress=False)
    cfg = config(tmp_path / "ddp", caches, max_steps=3, val_caches=[])
    cfg_path = tmp_path / "cfg.json"
    cfg_path.write_text(json.dumps(asdict(cfg)))
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.run(
        [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2",
         "--master_port", "29517", "-m", "dgcloc.cli", "train", "--config", str(cfg_path)],
        capture_output=True, text=True, env=env, timeout=600,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    log = json.loads((tmp_path / "ddp" / "run" / "log.json").read_text())
    ddp = [h["loss"] for h in log["train"]]
    # The first step is equal to float rounding; later steps differ by the order in which
    # gradients were summed, amplified by Adam (measured: 1.6e-4 relative at step 3).
    np.testing.assert_allclose(ddp[0], losses(single)[0], rtol=1e-6)
    np.testing.assert_allclose(ddp, losses(single), rtol=1e-3)


@pytest.mark.parametrize("select_by", ["loss", "precision"])
def test_best_checkpoint_follows_the_chosen_validation_metric(tmp_path, caches, select_by):
    """best.ckpt is the epoch with the lowest loss, or the highest AUC / precision."""
    trainer = Trainer(config(tmp_path, caches, max_steps=8, select_by=select_by))
    trainer.fit(progress=False)
    values = [v[select_by] for v in trainer.val_history]
    pick = int(np.argmin(values) if select_by == "loss" else np.argmax(values))
    best = torch.load(tmp_path / "run" / "best.ckpt", weights_only=True)
    assert best["step"] == trainer.val_history[pick]["step"]
    assert trainer.summary()[f"best_val_{select_by}"] == pytest.approx(values[pick])


def test_select_by_is_checked(tmp_path, caches):
    with pytest.raises(DgclocError, match="select_by"):
        config(tmp_path, caches, select_by="auc@3")


def test_the_shipped_recipe_configs_load_and_differ_only_in_lr():
    """docs/model_card.md trains with config.json, then fine-tunes with finetune.json."""
    recipe = Path(__file__).resolve().parents[1] / "pipelines" / "shipped_model"
    base = asdict(TrainConfig.from_file(recipe / "config.json"))
    tune = asdict(TrainConfig.from_file(recipe / "finetune.json"))
    assert {k for k in base if base[k] != tune[k]} == {"lr"}
    assert tune["lr"] < base["lr"]


def test_the_training_v2_branches_differ_only_where_the_model_card_says():
    """Branches are compared on the same compute, so they share every other key."""
    recipe = Path(__file__).resolve().parents[1] / "pipelines" / "training_v2"
    balanced, extra, small = (asdict(TrainConfig.from_file(recipe / f"{n}.json"))
                              for n in ("balanced", "balanced_extra", "small_natural"))
    assert balanced["loss"] == "balanced" and list(balanced["natural_schedule"]) == [0.25, 1.0, 4]
    assert {k for k in balanced if balanced[k] != extra[k]} == {"output", "train_caches"}
    assert extra["train_caches"][:-1] == balanced["train_caches"]
    assert extra["train_caches"][-1].endswith("train_sfm_extra.h5")
    assert {k for k in balanced if balanced[k] != small[k]} == {
        "output", "init_weights", "model", "lr", "outlier_rate", "natural_schedule"}
    assert small["outlier_rate"] is None and small["init_weights"] is None


def test_the_mixed_keypoint_recipe_is_the_shipped_fine_tune_on_sift_and_xfeat_pairs():
    """pipelines/xfeat_model/mixed.json: the shipped weights fine-tuned with the shipped
    recipe's last phase on SIFT and XFeat SfM pairs side by side (GeoMix-style mixing)."""
    root = Path(__file__).resolve().parents[1] / "pipelines"
    tune = asdict(TrainConfig.from_file(root / "shipped_model" / "finetune.json"))
    mixed = asdict(TrainConfig.from_file(root / "xfeat_model" / "mixed.json"))
    assert {k for k in tune if tune[k] != mixed[k]} == {
        "output", "train_caches", "val_caches", "init_weights", "num_threads", "snapshot_every"}
    assert mixed["init_weights"] == "dgcloc/weights/dgcgnn_dgcloc.pt"
    names = [Path(c).name for c in mixed["train_caches"]]
    assert names[:2] == ["train_sfm.h5", "train_sfm_xfeat.h5"]
    assert names[2:] == [Path(c).name for c in tune["train_caches"][1:]]


def test_weights_record_the_keypoints_they_were_trained_on(tmp_path, caches, caplog):
    """Weights learn the detector of their SfM/RGB-D samples (synthetic renders have none) and
    of their start weights; snapshots, best and exported weights record it, and DGC-GNN then
    warns only on features of another detector."""
    import logging

    from dgcloc import DEFAULT_WEIGHTS, matchers
    from dgcloc.match import check_detector
    from dgcloc.model import read_detector
    from dgcloc.training.cache_format import read_samples, write_samples
    from dgcloc.training.checkpoints import export_weights

    train, val = caches
    xfeat = tmp_path / "xfeat.h5"
    write_samples(xfeat, read_samples(train),
                  {"kind": "sfm", "config": {"extract": {"detector": "xfeat"}}})
    assert Trainer(config(tmp_path / "syn", caches, val_caches=[])).detector is None
    assert Trainer(config(tmp_path / "x", caches, train_caches=[str(train), str(xfeat)],
                          val_caches=[])).detector == "xfeat"
    trainer = Trainer(config(tmp_path / "mix", caches, train_caches=[str(xfeat)], max_steps=2,
                             snapshot_every=1, init_weights=str(DEFAULT_WEIGHTS)))
    assert trainer.detector == "sift+xfeat"
    trainer.fit(progress=False)
    run = tmp_path / "mix" / "run"
    export_weights(run / "last.ckpt", tmp_path / "exported.pt")
    for weights in (run / "snapshots" / "step-000002.pt", run / "best_weights.pt",
                    tmp_path / "exported.pt"):
        assert read_detector(weights) == "sift+xfeat", weights
    assert read_detector(DEFAULT_WEIGHTS) is None  # the shipped file predates the record
    matcher = matchers.create("dgcgnn", weights=tmp_path / "exported.pt")
    assert matcher.trained_detector == "sift+xfeat"
    with caplog.at_level(logging.WARNING, logger="dgcloc"):
        for detector in ("sift", "xfeat"):
            check_detector(matcher, {"config": {"detector": detector}}, xfeat)
    assert "trained on" not in caplog.text


def test_weights_export_gives_the_trained_model(tmp_path, caches):
    """`dgcloc weights export` turns last.ckpt into a file --weights loads (fp32 exact)."""
    trainer = Trainer(config(tmp_path, caches, max_steps=1, val_caches=[]))
    trainer.fit(progress=False)
    for half in (False, True):
        dst = tmp_path / f"w{int(half)}.pt"
        proc = subprocess.run(
            [sys.executable, "-m", "dgcloc.cli", "weights", "export",
             str(tmp_path / "run" / "last.ckpt"), str(dst), *(["--half"] if half else [])],
            capture_output=True, text=True, timeout=120)
        assert proc.returncode == 0, proc.stderr
        assert "step 1" in proc.stdout
        loaded = load_matcher(dst).state_dict()
        for name, value in trainer.model.state_dict().items():
            if half:
                torch.testing.assert_close(loaded[name], value, rtol=1e-3, atol=1e-3)
            else:
                assert torch.equal(loaded[name], value), name


def test_fine_tune_from_weights_with_frozen_modules(tmp_path, caches):
    """init_weights starts from given weights; frozen modules keep them, the rest moves; the
    balanced loss trains too."""
    from dgcloc import DEFAULT_WEIGHTS

    start = load_matcher(DEFAULT_WEIGHTS).state_dict()
    trainer = Trainer(config(tmp_path, caches, max_steps=2, val_caches=[], model={},
                             init_weights=str(DEFAULT_WEIGHTS), loss="balanced",
                             freeze=["pos_encoder", "color_encoder"]))
    trainer.fit(progress=False)
    after = trainer.model.state_dict()
    frozen = [k for k in start if k.startswith(("pos_encoder.", "color_encoder."))]
    assert frozen and all(torch.equal(after[k], start[k]) for k in frozen)
    assert any(not torch.equal(after[k], start[k]) for k in start if k not in frozen)
    with pytest.raises(DgclocError, match="no module 'nope'"):
        Trainer(config(tmp_path, caches, val_caches=[], init_weights=str(DEFAULT_WEIGHTS),
                       freeze=["nope"]))
    with pytest.raises(DgclocError, match="either init_weights or model"):
        TrainConfig(init_weights=str(DEFAULT_WEIGHTS), model={"use_color": False})


def test_natural_ratios_with_the_balanced_loss_do_not_collapse(tmp_path):
    """At natural outlier ratios (the samples as stored, ≤ 256 keypoints against the db view's
    points) the balanced loss falls and the model still predicts matches: no all-dustbin
    collapse (issue 16)."""
    from dgcloc.features import ExtractConfig
    from dgcloc.training.cache import build_cache as build
    from dgcloc.training.synthetic import SyntheticConfig, SyntheticSource, TextureBank

    source = SyntheticSource(TextureBank.from_folders([DEMO_IMAGES]), SyntheticConfig(
        width=320, height=240, focal=(225.0, 300.0),
        extract=ExtractConfig(max_keypoints=256, keep_descriptors=False)))
    cache = build(source, tmp_path / "natural.h5", 4, seed=0, progress=False)
    trainer = Trainer(TrainConfig(
        output=str(tmp_path / "run"), train_caches=[str(cache)], batch_size=2, epochs=100,
        max_steps=16, outlier_rate=None, loss="balanced", lr=1e-3, checkpoint_every=1000,
        seed=3, num_threads=1))
    item = trainer.train_sets[0][0]
    gt = item["mask"][:-1, :-1].sum()
    assert gt < 0.5 * min(item["mask"].shape)  # natural: most of both sides are outliers
    trainer.fit(progress=False)
    first, last = np.mean(losses(trainer)[:4]), np.mean(losses(trainer)[-4:])
    assert last < first - 0.05, (first, last)
    trainer.model.eval()
    with torch.no_grad():
        out = trainer.model(item["pts2d"], item["color2d"], item["pts3d"], item["color3d"])
    assert len(out["matches"]) > 0


def test_snapshots_are_kept_for_checkpoint_selection(tmp_path, caches):
    trainer = Trainer(config(tmp_path, caches, max_steps=4, val_caches=[], snapshot_every=2))
    trainer.fit(progress=False)
    snapshots = sorted((tmp_path / "run" / "snapshots").glob("*.pt"))
    assert [p.name for p in snapshots] == ["step-000002.pt", "step-000004.pt"]
    last = load_matcher(snapshots[-1]).state_dict()
    for name, value in trainer.model.state_dict().items():
        assert torch.equal(last[name], value), name
