"""Training the DGC-GNN matcher (spec §3): OT NLL + weighted BCE, Adam 1e-3, batch 8.

Reproducibility is by construction: the sample order of epoch e is a permutation seeded by
(seed, e) and each sample's outlier control by (seed, e, index), so a run resumed from any
checkpoint continues the exact loss trajectory of an uninterrupted one. Several processes
(``torchrun --nproc_per_node K``) split each global batch; every rank scales its loss so the
averaged gradient equals the single-process gradient of the same global batch.
"""

from __future__ import annotations

import csv
import json
import math
import os
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist
from rich.console import Console
from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn

from ..errors import DgclocError
from ..evaluation import gt_reprojection_error, matching_precision, reprojection_auc
from ..geometry import Rigid3d
from ..io.atomic import atomic_path, write_text_atomic
from ..io.plain_json import json_default
from ..io.safe_load import first_line
from ..model import DGCGNN, MATCH_THRESHOLD, DGCGNNConfig, load_matcher, save_matcher
from ..model.losses import OT_LOSSES, classifier_loss
from ..pnp import confs as pnp_confs
from ..pnp import estimate_pose
from .cache import make_source
from .checkpoints import load_checkpoint, trained_detector
from .config import TrainConfig
from .curves import plot_curves
from .datasets import CachedSampleDataset, SyntheticDataset
from .samples import MatchingSample, classifier_labels


@dataclass
class StepRecord:
    epoch: int
    step: int
    loss: float
    ot_loss: float
    cls_loss: float
    samples: int
    samples_per_s: float


def _rank_world() -> tuple[int, int]:
    if dist.is_available() and dist.is_initialized():
        return dist.get_rank(), dist.get_world_size()
    return 0, 1


def _device(name: str) -> torch.device:
    if name == "auto":
        if torch.cuda.is_available():
            return torch.device("cuda", int(os.environ.get("LOCAL_RANK", "0")))
        return torch.device("cpu")
    return torch.device(name)


def candidate_labels(item: dict, candidates: torch.Tensor) -> torch.Tensor:
    """Float classifier targets of the model's candidates (i3d, i2d) for a
    :func:`~dgcloc.training.samples.to_tensors` item: :func:`classifier_labels` under the
    item's GT query pose."""
    pose = Rigid3d(item["query_R"].numpy(), item["query_t"].numpy())
    labels = classifier_labels(candidates.cpu().numpy(), item["pts2d"].numpy(),
                               item["xyz3d"].numpy(), pose)
    return torch.from_numpy(labels).float()


def sample_loss(model: DGCGNN, item: dict, device: torch.device,
                loss: str = "reference") -> tuple[torch.Tensor, ...]:
    """(total, OT, classifier) loss of one sample (spec §3.1; ``loss`` names the OT loss)."""
    out = model(*(item[k].to(device) for k in ("pts2d", "color2d", "pts3d", "color3d")))
    l_ot = OT_LOSSES[loss](out["log_scores"], item["mask"].to(device))
    labels = candidate_labels(item, out["candidates"]).to(device)
    l_cls = classifier_loss(out["cls_logits"], labels)
    return l_ot + l_cls, l_ot, l_cls


class Trainer:
    """One training run in ``cfg.output``: checkpoints, logs and curves live there."""

    def __init__(self, cfg: TrainConfig, console: Console | None = None):
        self.cfg = cfg
        self.rank, self.world = _rank_world()
        self.console = console or Console()
        self.out = Path(cfg.output)
        if cfg.num_threads:
            torch.set_num_threads(cfg.num_threads)
        if cfg.batch_size % self.world:
            raise DgclocError(f"batch size {cfg.batch_size} must divide by {self.world} ranks")
        self.device = _device(cfg.device)
        torch.manual_seed(cfg.seed)
        self.model = (load_matcher(cfg.init_weights) if cfg.init_weights is not None
                      else DGCGNN(DGCGNNConfig(**cfg.model))).to(self.device)
        self.trainable = trainable_parameters(self.model, cfg.freeze)
        self.optimizer = torch.optim.Adam(self.trainable, lr=cfg.lr)
        self.train_sets = self._train_sets()
        self.detector = trained_detector(self.train_sets, cfg.init_weights)
        self.val_sets = [CachedSampleDataset(Path(p), (0.0, 1.0), (10, 1024), cfg.seed)
                         for p in cfg.val_caches]
        self.epoch, self.batch_index, self.step = 0, 0, 0
        self.train_seconds = 0.0
        self.best_val = math.inf
        self.history: list[dict] = []
        self.val_history: list[dict] = []

    def _train_sets(self) -> list:
        cfg = self.cfg
        rate = None if cfg.outlier_rate is None else tuple(cfg.outlier_rate)
        sets: list = [CachedSampleDataset(Path(p), rate, tuple(cfg.npts), cfg.seed)
                      for p in cfg.train_caches]
        if cfg.synthetic_per_epoch:
            if not cfg.synthetic_textures:
                raise DgclocError("synthetic_per_epoch needs synthetic_textures (a photo folder)")
            source = make_source("synthetic", textures=[Path(t) for t in cfg.synthetic_textures])
            sets.append(SyntheticDataset(source, cfg.synthetic_per_epoch, cfg.seed,
                                         rate, tuple(cfg.npts)))
        if not sets:
            raise DgclocError("no training data: give train_caches or synthetic_per_epoch")
        return sets

    # ---- data order -------------------------------------------------------------------
    def _epoch_items(self, epoch: int) -> list[tuple[int, int]]:
        """(dataset, index) pairs of one epoch, shuffled by (seed, epoch)."""
        items = [(d, i) for d, ds in enumerate(self.train_sets) for i in range(len(ds))]
        order = np.random.default_rng([self.cfg.seed, epoch]).permutation(len(items))
        return [items[k] for k in order]

    def natural_fraction(self, epoch: int) -> float:
        """The fraction of this epoch's samples taken at their natural outlier ratio."""
        if self.cfg.natural_schedule is None:
            return 0.0
        start, end, ramp = self.cfg.natural_schedule
        return start + (end - start) * min(1.0, epoch / ramp)

    def _load_items(self, refs: Sequence[tuple[int, int]], epoch: int) -> list[dict]:
        out = []
        for d, i in refs:
            self.train_sets[d].set_epoch(epoch, self.natural_fraction(epoch))
            item = self.train_sets[d][i]
            if item is not None:
                out.append(item)
        return out

    # ---- checkpoints ------------------------------------------------------------------
    def state(self) -> dict:
        return {
            "format": "dgcloc-train", "config": asdict(self.cfg),
            "model_config": asdict(self.model.cfg), "model": self.model.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "epoch": self.epoch, "batch_index": self.batch_index, "step": self.step,
            "train_seconds": self.train_seconds, "best_val": self.best_val,
            "history": self.history, "val_history": self.val_history,
            "detector": self.detector,
        }

    def save(self, name: str) -> Path:
        path = self.out / name
        if self.rank == 0:
            with atomic_path(path) as tmp:
                torch.save(self.state(), tmp)
        return path

    def resume(self, path: Path) -> None:
        state = load_checkpoint(path)  # on CPU; load_state_dict moves it to the model's device
        try:
            self.model.load_state_dict(state["model"])
            self.optimizer.load_state_dict(state["optimizer"])
        except (TypeError, ValueError, RuntimeError, KeyError) as exc:
            raise DgclocError(f"checkpoint does not fit this run ({first_line(exc)})",
                              path) from None
        for group in self.optimizer.param_groups:  # the config's lr wins, e.g. to fine-tune
            group["lr"] = self.cfg.lr
        self.epoch, self.batch_index, self.step = (state[k] for k in ("epoch", "batch_index",
                                                                      "step"))
        self.best_val, self.history, self.val_history = (
            state["best_val"], state["history"], state["val_history"])
        self.train_seconds = float(state.get("train_seconds", 0.0))  # older checkpoints: 0

    # ---- loop -------------------------------------------------------------------------
    def train_step(self, items: list[dict], n_global: int) -> tuple[float, float, float]:
        """One optimiser step on this rank's share of a global batch of ``n_global`` items."""
        self.model.train()
        self.optimizer.zero_grad(set_to_none=True)
        totals = torch.zeros(3, dtype=torch.float64)
        scale = self.world / max(n_global, 1)  # DDP averages over ranks
        for item in items:
            loss, l_ot, l_cls = sample_loss(self.model, item, self.device, self.cfg.loss)
            (loss * scale).backward()
            totals += torch.tensor([loss.item(), l_ot.item(), l_cls.item()], dtype=torch.float64)
        for p in self.trainable:
            # A module no sample used (e.g. cluster attention on small groups) gets a zero
            # gradient, so Adam treats it the same whatever the number of processes.
            if p.grad is None:
                p.grad = torch.zeros_like(p)
        if self.world > 1:
            for p in self.trainable:
                dist.all_reduce(p.grad)
                p.grad /= self.world
            dist.all_reduce(totals)
        self.optimizer.step()
        return tuple((totals / max(n_global, 1)).tolist())

    def _global_count(self, n_local: int) -> int:
        if self.world == 1:
            return n_local
        t = torch.tensor([n_local])
        dist.all_reduce(t)
        return int(t.item())

    def fit(self, progress: bool = True) -> dict:
        cfg = self.cfg
        self.out.mkdir(parents=True, exist_ok=True)
        steps_per_epoch = len(self._epoch_items(0)) // cfg.batch_size
        if steps_per_epoch == 0:
            raise DgclocError(f"fewer training samples than one batch ({cfg.batch_size})")
        total = cfg.max_steps or steps_per_epoch * cfg.epochs
        # A time budget without a step count: the bar counts minutes instead of steps.
        by_time = cfg.max_minutes is not None and cfg.max_steps is None
        unit = "min" if by_time else "steps"
        bar = Progress(TextColumn("[bold]train"), BarColumn(),
                       TextColumn(f"{{task.completed:.4g}}/{{task.total:.4g}} {unit}"),
                       TextColumn("{task.fields[info]}"), TimeRemainingColumn(),
                       console=self.console, disable=not progress or self.rank != 0)

        def done() -> float:
            return self.train_seconds / 60.0 if by_time else self.step

        with bar:
            task = bar.add_task("train", total=cfg.max_minutes if by_time else total,
                                completed=done(), info="")
            while self.epoch < cfg.epochs and self.step < total and not self.out_of_time():
                refs = self._epoch_items(self.epoch)
                while (self.batch_index < steps_per_epoch and self.step < total
                       and not self.out_of_time()):
                    t0 = time.perf_counter()
                    batch = refs[self.batch_index * cfg.batch_size:
                                 (self.batch_index + 1) * cfg.batch_size]
                    share = len(batch) // self.world
                    mine = self._load_items(batch[self.rank * share:(self.rank + 1) * share],
                                            self.epoch)
                    n_global = self._global_count(len(mine))
                    self.batch_index += 1
                    if n_global == 0:
                        continue
                    loss, l_ot, l_cls = self.train_step(mine, n_global)
                    self.step += 1
                    dt = time.perf_counter() - t0
                    self.train_seconds += dt
                    rec = StepRecord(self.epoch, self.step, loss, l_ot, l_cls, n_global,
                                     n_global / dt)
                    self.history.append(asdict(rec))
                    bar.update(task, completed=done(),
                               info=f"step {self.step}  loss {loss:.3f}  "
                                    f"{rec.samples_per_s:.1f} samples/s")
                    if self.step % cfg.checkpoint_every == 0:
                        self.save("last.ckpt")
                        self.write_logs()
                    if cfg.snapshot_every and self.step % cfg.snapshot_every == 0 \
                            and self.rank == 0:
                        save_matcher(self.model, self.out / "snapshots" /
                                     f"step-{self.step:06d}.pt", detector=self.detector)
                if self.batch_index >= steps_per_epoch:
                    self.end_epoch()
        self.save("last.ckpt")
        self.write_logs()
        return self.summary()

    def out_of_time(self) -> bool:
        minutes = self.cfg.max_minutes
        return minutes is not None and self.train_seconds >= 60.0 * minutes

    def end_epoch(self) -> None:
        metrics = self.validate() if self.val_sets else {}
        metrics.update(epoch=self.epoch, step=self.step)
        self.val_history.append(metrics)
        self.epoch += 1
        self.batch_index = 0
        # best_val is kept as "lower is better": the negated metric unless it is the loss.
        sign = 1.0 if self.cfg.select_by == "loss" else -1.0
        score = sign * metrics.get(self.cfg.select_by, sign * math.inf)
        if self.val_sets and score < self.best_val:
            self.best_val = score
            self.save("best.ckpt")
            if self.rank == 0:
                save_matcher(self.model, self.out / "best_weights.pt", detector=self.detector)
        self.save("last.ckpt")
        self.write_logs()

    @torch.no_grad()
    def validate(self) -> dict:
        """Val loss and matching metrics (spec §4): reprojection AUC@1/5/10 px, precision P."""
        self.model.eval()
        losses, errors, inliers, matches = [], [], [], []
        for ds in self.val_sets:
            ds.set_epoch(0)
            for i in range(len(ds)):
                sample = ds.sample(i)
                if sample is None:
                    errors.append(math.inf)
                    inliers.append(0)
                    matches.append(0)
                    continue
                item = ds[i]
                losses.append(sample_loss(self.model, item, self.device, self.cfg.loss)[0].item())
                metrics = pose_metrics(self.model, sample, item, self.device)
                errors.append(metrics["reprojection_error_px"])
                inliers.append(metrics["num_inliers"])
                matches.append(metrics["num_matches"])
        auc = reprojection_auc(errors, (1, 5, 10))
        return {
            "loss": float(np.mean(losses)) if losses else math.inf,
            "auc@1": auc[1], "auc@5": auc[5], "auc@10": auc[10],
            "precision": matching_precision(inliers, matches),
            "n_samples": len(errors),
        }

    # ---- logs -------------------------------------------------------------------------
    def write_logs(self) -> None:
        if self.rank != 0:
            return
        self.out.mkdir(parents=True, exist_ok=True)
        if self.history:
            with atomic_path(self.out / "train_log.csv") as tmp, open(tmp, "w", newline="") as f:
                writer = csv.DictWriter(f, fieldnames=list(self.history[0]))
                writer.writeheader()
                writer.writerows(self.history)
        write_text_atomic(self.out / "log.json", json.dumps(
            {"config": asdict(self.cfg), "train": self.history, "val": self.val_history},
            indent=1, default=json_default))
        plot_curves(self.history, self.val_history, self.out / "curves.png")

    def summary(self) -> dict:
        last = self.val_history[-1] if self.val_history else {}
        best = self.best_val if self.cfg.select_by == "loss" else -self.best_val
        return {"steps": self.step, "epochs": self.epoch,
                f"best_val_{self.cfg.select_by}": best,
                "last_train_loss": self.history[-1]["loss"] if self.history else None,
                "last_val": last, "output": str(self.out)}


def trainable_parameters(model: DGCGNN, frozen: Sequence[str]) -> list[torch.nn.Parameter]:
    """The parameters to train: those outside the ``frozen`` modules, which stop requiring
    gradients. An unknown module name is an error naming the model's modules."""
    modules = {name for name, _ in model.named_modules() if name}
    unknown = [f for f in frozen if f not in modules]
    if unknown:
        top = sorted(name for name, _ in model.named_children())
        raise DgclocError(f"freeze: no module {unknown[0]!r} in the model; its modules: "
                          f"{', '.join(top)}")
    trainable = []
    for name, p in model.named_parameters():
        if any(name.startswith(f + ".") for f in frozen):
            p.requires_grad_(False)
        else:
            trainable.append(p)
    if not trainable:
        raise DgclocError("freeze leaves no parameter to train")
    return trainable


def pose_metrics(model: DGCGNN, sample: MatchingSample, item: dict,
                 device: torch.device) -> dict:
    """Matches → PnP (DGC-GNN protocol) → mean pixel reprojection error of the GT matches."""
    out = model(*(item[k].to(device) for k in ("pts2d", "color2d", "pts3d", "color3d")),
                match_threshold=MATCH_THRESHOLD)
    m = out["matches"].cpu().numpy()
    res = estimate_pose(sample.name, sample.keypoints2d[m[:, 1]], sample.xyz3d[m[:, 0]],
                        sample.query_camera, pnp_confs["dgcgnn"])
    err = math.inf
    if res.success:
        err = gt_reprojection_error(res.cam_from_world, sample.query_camera,
                                    sample.keypoints2d[sample.gt_pairs[:, 1]],
                                    sample.xyz3d[sample.gt_pairs[:, 0]])
    return {"reprojection_error_px": err, "num_inliers": res.num_inliers,
            "num_matches": res.num_matches}


def main(cfg: TrainConfig, resume: Path | None = None, progress: bool = True) -> dict:
    """Train (or resume), from a single process or under ``torchrun``."""
    distributed = int(os.environ.get("WORLD_SIZE", "1")) > 1
    if distributed and not dist.is_initialized():
        dist.init_process_group("nccl" if torch.cuda.is_available() else "gloo")
    try:
        trainer = Trainer(cfg)
        if resume is not None:
            trainer.resume(resume)
        return trainer.fit(progress)
    finally:
        if distributed and dist.is_initialized():
            dist.destroy_process_group()
