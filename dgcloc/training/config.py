"""The training run's configuration (``dgcloc train --config C.json``): everything a run
depends on, checked on construction and saved in every checkpoint."""

from __future__ import annotations

import json
from dataclasses import dataclass, field, fields
from pathlib import Path

from ..errors import DgclocError
from ..model.losses import OT_LOSSES
from ..options import (
    COUNT,
    NON_NEGATIVE_INT,
    POSITIVE,
    UNIT_INTERVAL,
    bounded,
    check_fields,
    check_number,
)

SELECT_BY = ("loss", "auc@1", "auc@5", "auc@10", "precision")


@dataclass
class TrainConfig:
    """Everything a run depends on; saved in every checkpoint."""

    output: str = "outputs/train"
    train_caches: list[str] = field(default_factory=list)
    val_caches: list[str] = field(default_factory=list)
    # on-the-fly renders added to every training epoch
    synthetic_per_epoch: int = bounded(0, NON_NEGATIVE_INT, "synthetic_per_epoch")
    synthetic_textures: list[str] = field(default_factory=list)
    model: dict = field(default_factory=dict)  # DGCGNNConfig overrides
    # Weights to start from (dgcloc's or the authors' format); their configuration is the
    # model's, so ``model`` must then be empty. None: a fresh model seeded by ``seed``.
    init_weights: str | None = None
    # Parameters whose names start with one of these module names stay fixed
    # (e.g. ["pos_encoder", "color_encoder"] adapts only the later layers).
    freeze: list[str] = field(default_factory=list)
    loss: str = "reference"  # OT loss: "reference" (spec §3.1) | "balanced" (LightGlue's)
    lr: float = bounded(1e-3, POSITIVE, "lr")
    batch_size: int = bounded(8, COUNT, "batch_size")
    epochs: int = bounded(50, COUNT, "epochs")
    max_steps: int | None = bounded(None, COUNT)
    # Budget of training time (steps only, not validation); a resumed run counts the time
    # its checkpoint already spent.
    max_minutes: float | None = bounded(None, POSITIVE, "max_minutes")
    seed: int = bounded(93, NON_NEGATIVE_INT)
    # Outlier ratio range drawn per sample (spec §1.7); None: natural ratios, every keypoint
    # and point of the pair as localization sees them (85-95 % of the 2D side are outliers).
    outlier_rate: tuple[float, float] | None = (0.5, 0.5)
    # Schedule from controlled towards natural ratios: (fraction of the samples taken at their
    # natural ratio at epoch 0, the fraction from epoch ``ramp`` on, ramp), linear between.
    # None: every sample controlled by outlier_rate.
    natural_schedule: tuple[float, float, int] | None = None
    npts: tuple[int, int] = (100, 1024)
    # steps between resumable checkpoints
    checkpoint_every: int = bounded(50, COUNT, "checkpoint_every")
    # steps between kept weight snapshots (snapshots/step-NNNNNN.pt), the candidates of a
    # checkpoint selection by localization (pipelines/shipped_model/select_by_localization.py)
    snapshot_every: int | None = bounded(None, COUNT, "snapshot_every")
    num_threads: int | None = bounded(None, COUNT, "num_threads")
    device: str = "auto"
    # Validation metric that picks best.ckpt: "loss" (lowest, the reference's choice), or
    # "auc@1" / "auc@5" / "auc@10" / "precision" (highest). The validation loss can rise
    # while matching improves (docs/model_card.md).
    select_by: str = "loss"

    def __post_init__(self) -> None:
        if self.select_by not in SELECT_BY:
            raise DgclocError(f"select_by must be one of {', '.join(SELECT_BY)}, "
                              f"got {self.select_by!r}")
        if self.loss not in OT_LOSSES:
            raise DgclocError(f"loss must be one of {', '.join(OT_LOSSES)}, got {self.loss!r}")
        if self.init_weights is not None and self.model:
            raise DgclocError("give either init_weights or model overrides: the weights carry "
                              "their own configuration")
        check_fields(self)
        if self.natural_schedule is not None:
            schedule = self.natural_schedule
            if not isinstance(schedule, list | tuple) or len(schedule) != 3:
                raise DgclocError("natural_schedule must be [start fraction, end fraction, "
                                  f"ramp epochs], got {schedule!r}")
            for value in schedule[:2]:
                check_number("natural_schedule", value, UNIT_INTERVAL)
            check_number("natural_schedule ramp", schedule[2], COUNT)
        for name, bounds in (("outlier_rate", UNIT_INTERVAL), ("npts", COUNT)):
            pair = getattr(self, name)
            if pair is None and name == "outlier_rate":
                continue
            if not isinstance(pair, list | tuple) or len(pair) != 2:
                raise DgclocError(f"{name} must be a [low, high] pair, got {pair!r}")
            for value in pair:
                check_number(name, value, bounds)
            if pair[0] > pair[1]:
                raise DgclocError(f"{name} must be [low, high] with low ≤ high, got {pair!r}")

    @classmethod
    def from_file(cls, path: Path, **overrides) -> TrainConfig:
        path = Path(path)
        try:
            data = json.loads(path.read_text())
        except FileNotFoundError:
            raise DgclocError("file not found", path) from None
        except json.JSONDecodeError as err:
            raise DgclocError(f"not valid JSON ({err})", path) from None
        known = {f.name for f in fields(cls)}
        unknown = set(data) - known
        if unknown:
            raise DgclocError(f"unknown training options {sorted(unknown)}", path)
        data.update({k: v for k, v in overrides.items() if v is not None})
        try:
            return cls(**data)
        except DgclocError as err:
            raise DgclocError(str(err), path) from None
