"""``dgcloc adapt``: fine-tune DGC-GNN on a map's own database images (scene adaptation).

A map is its own training data: its registered images, their poses and the SfM tracks give
the supervision of the SfM training samples (docs/training_data.md) — a database image plays
the query, a covisible database image the database, ground truth comes from the tracks. No
query image is involved, and images held out of the map (``holdout``) are never used.

The run starts from given weights (the shipped ones by default), trains within a budget of
minutes or steps, checkpoints as it goes (rerunning the same command resumes), and writes
weights that ``--weights`` loads, with a record (``<output>.json``, ``.md``, loss curve
``.png``) of what it did.
"""

from __future__ import annotations

import json
import shutil
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING

from rich.console import Console

from .errors import DgclocError
from .io.atomic import check_output, write_text_atomic
from .layout import DEFAULT_WEIGHTS
from .options import (
    COUNT,
    Bounds,
    bounded,
    check_fields,
)

if TYPE_CHECKING:
    from .training.config import TrainConfig


class NoSamplesError(DgclocError):
    """The map has too few points per image to make a single training sample."""


# Budgets beyond any real run (a week; ten million steps) are typos, not budgets.
MINUTES = Bounds(low=0, high=7 * 24 * 60, low_open=True)
STEPS = Bounds(low=1, high=10_000_000, integer=True)
MAX_PAIRS_PER_IMAGE = 10  # the pair selection keeps at most 10 covisible partners per image
# The optimisation of an adaptation: the TrainConfig fields it sets (docs/model_card.md, "Scene
# adaptation", says how they were chosen on the validation scenes: 3e-4 beat 1e-4 by one query).
# Outlier ratios are drawn per sample and epoch (spec §1.7).
RECIPE = {"loss": "balanced", "lr": 3e-4, "batch_size": 8, "outlier_rate": (0.5, 1.0),
          "freeze": [], "seed": 0, "checkpoint_every": 5}
# TrainConfig fields each adaptation run sets itself (its samples, start and budget).
RUN_FIELDS = ("output", "train_caches", "init_weights", "epochs", "max_steps", "max_minutes")
# Not part of a run's identity: they change how often it saves and how fast it runs, not what
# it learns (the budget is not either: a larger one continues the same run where it stopped).
NOT_IDENTITY = ("checkpoint_every", "num_threads")


def recipe(**changes) -> TrainConfig:
    """The adaptation's training configuration, with ``changes`` (TrainConfig fields) on top."""
    from .training.config import TrainConfig

    run_set = sorted(set(changes) & set(RUN_FIELDS))
    if run_set:
        raise DgclocError(f"an adaptation sets {', '.join(run_set)} itself (from its map, start "
                          "weights and budget)")
    return TrainConfig(**{**RECIPE, **changes})


# The budget of an adaptation (the best of 2, 5 and 10 minutes on the validation scenes,
# docs/model_card.md), and the map size from which the whole run adapts DGC-GNN by default
# (docs/localization_benchmark.md, "Scene adaptation: where it pays": measured on the
# validation scenes).
DEFAULT_MINUTES = 10.0
ADAPT_FROM_DB_IMAGES = 30


def adapts_by_default(num_db_images: int) -> bool:
    """Whether a whole run adapts DGC-GNN to a map of ``num_db_images`` database images when
    neither ``--adapt`` nor ``--no-adapt`` is given: below the size, adaptation did not pay."""
    return num_db_images >= ADAPT_FROM_DB_IMAGES


@dataclass(frozen=True)
class AdaptConfig:
    """An adaptation: where it starts, its budget, its samples, and how it trains (``train``,
    the trainer's own configuration: :func:`recipe` and its changes)."""

    weights: Path | None = None  # start from these; None: the shipped weights
    minutes: float | None = bounded(DEFAULT_MINUTES, MINUTES, "--minutes")
    steps: int | None = bounded(None, STEPS, "--steps")  # given: the budget is in steps
    pairs_per_image: int = bounded(3, COUNT, "--pairs-per-image")
    train: TrainConfig = field(default_factory=recipe)

    def __post_init__(self) -> None:
        check_fields(self)
        if self.pairs_per_image > MAX_PAIRS_PER_IMAGE:
            raise DgclocError(f"--pairs-per-image must be at most {MAX_PAIRS_PER_IMAGE}, got "
                              f"{self.pairs_per_image}")

    def identity(self) -> dict:
        """What the run learns from besides its map and start weights: the samples and every
        training setting but those of :data:`NOT_IDENTITY` and those each run sets."""
        train = {k: v for k, v in asdict(self.train).items()
                 if k not in RUN_FIELDS + NOT_IDENTITY}
        defaults = asdict(type(self.train)())
        # the recipe's fields always, another field only where it was changed: adaptations
        # made before the recipe moved into TrainConfig keep their identity
        return {"pairs_per_image": self.pairs_per_image,
                **{k: v for k, v in train.items() if k in RECIPE or v != defaults[k]}}

    def start_weights(self) -> Path:
        path = Path(self.weights) if self.weights is not None else DEFAULT_WEIGHTS
        if not path.is_file():
            raise DgclocError("weights to adapt not found", path)
        return path


@dataclass
class AdaptRecord:
    """What one adaptation did (``<output>.json``)."""

    run: str  # the run's identity (:func:`run_id`): map, images, hold-outs, start, recipe
    budget: dict  # the minutes or steps it was asked for
    output: str
    start_weights: str
    start_sha256: str
    model: str  # the COLMAP model's content digest
    holdout: list[str]
    images: int  # database images the samples come from
    samples: int
    batch_size: int  # the recipe's, or every sample when the map has fewer
    steps: int
    train_minutes: float
    final_loss: float | None
    config: dict


def build_samples(images: Path, sfm: Path, cache: Path, conf: AdaptConfig,
                  holdout: Sequence[str] = (), progress: bool = True) -> tuple[Path, list[str]]:
    """The db-db samples of the map (cached in ``cache``, resumable); returns the cache and the
    database images they come from."""
    from .training.cache import build_cache
    from .training.sfm_samples import SfmSampleConfig, SfmScene, SfmSource

    scene = SfmScene.from_colmap(sfm, images, exclude=holdout)
    source = SfmSource([scene], SfmSampleConfig(
        min_partners=1, db_per_query=conf.pairs_per_image, pair_seed=conf.train.seed))
    if len(source) == 0:
        raise DgclocError(f"no two of the map's {len(scene.views)} database images share "
                          "enough points (35 % of one's points) to make a training sample",
                          sfm)
    return (build_cache(source, cache, seed=conf.train.seed, progress=progress),
            sorted(v.name for v in scene.views))


def run_id(images: Path, sfm: Path, conf: AdaptConfig, holdout: Sequence[str] = ()) -> str:
    """What an adaptation run is: its map, images, hold-outs, start weights and recipe (not
    its budget, so a larger budget continues the run)."""
    from .provenance import file_digest, fingerprint
    from .scene_map import model_digest

    return fingerprint(model=model_digest(sfm), images=Path(images).resolve().as_posix(),
                       holdout=sorted(holdout), start=file_digest(conf.start_weights()),
                       recipe=conf.identity())


RECORD_SUFFIXES = (".json", ".md", ".png")  # written beside the weights


def check_outputs(output: Path, conf: AdaptConfig) -> Path:
    """The weights path and the record beside it, checked before any sample is built: not the
    start weights, and not a name the record files would write over."""
    output = check_output(output, [conf.start_weights()])
    if output.suffix.lower() in RECORD_SUFFIXES:
        raise DgclocError(f"--output is the weights file; its record goes beside it as "
                          f"{', '.join(RECORD_SUFFIXES)}, so it cannot end in "
                          f"{output.suffix}: give a .pt path", output)
    for path in (output.with_suffix(s) for s in RECORD_SUFFIXES):
        check_output(path, [conf.start_weights()])
    return output


def budget_of(conf: AdaptConfig) -> dict:
    return {"steps": conf.steps} if conf.steps is not None else {"minutes": conf.minutes}


def finished(output: Path, run: str, conf: AdaptConfig) -> AdaptRecord | None:
    """The record of ``output`` if it is this run at this budget (then nothing is redone)."""
    record = Path(output).with_suffix(".json")
    if not (Path(output).is_file() and record.is_file()):
        return None
    try:
        data = json.loads(record.read_text())
        data.pop("losses", None)
        done = AdaptRecord(**data)
    except (ValueError, TypeError):
        return None
    return done if (done.run, done.budget) == (run, budget_of(conf)) else None


def main(
    images: Path,
    sfm: Path,
    output: Path,
    conf: AdaptConfig | None = None,
    holdout: Sequence[str] = (),
    workdir: Path | None = None,
    progress: bool = True,
    console: Console | None = None,
) -> AdaptRecord:
    """Adapt the matcher to the map of ``sfm`` (images in ``images``) and write ``output``.

    Samples and checkpoints live in ``workdir`` (default ``<output>_adapt/``), one run per
    inputs and recipe: a rerun resumes from its last checkpoint, and a larger budget (more
    minutes or steps) continues it; another recipe or map starts its own run. An output that
    is already this run at this budget is kept as it is.
    """
    import torch

    from .model import save_matcher
    from .provenance import file_digest
    from .scene_map import model_digest
    from .training.cache_format import SampleCache
    from .training.trainer import Trainer

    console = console or Console()
    conf = conf or AdaptConfig()
    output = check_outputs(output, conf)
    workdir = Path(workdir) if workdir is not None else output.with_name(f"{output.stem}_adapt")
    start = conf.start_weights()
    check_recipe(conf, start)
    holdout = sorted(holdout)
    stamp = run_id(images, sfm, conf, holdout)
    done = finished(output, stamp, conf)
    if done is not None:
        console.print(f"{output} is already this adaptation ({done.steps} steps): kept")
        return done
    run_dir = workdir / f"run-{stamp[:12]}"
    cache, db_images = build_samples(images, sfm, workdir / f"samples-{stamp[:12]}.h5", conf,
                                    holdout, progress)
    n_samples = len(SampleCache(cache))
    if n_samples == 0:
        raise NoSamplesError("the map gives no training sample: its database images tie too "
                             "few 3D points to their keypoints", sfm)
    train = replace(
        conf.train, output=str(run_dir), train_caches=[str(cache)], init_weights=str(start),
        batch_size=min(conf.train.batch_size, n_samples),  # a small map: every sample a step
        epochs=1_000_000, max_steps=conf.steps,
        max_minutes=conf.minutes if conf.steps is None else None)
    threads = torch.get_num_threads()
    try:
        trainer = Trainer(train, console)  # sets the thread count asked for
        last = run_dir / "last.ckpt"
        if last.exists():
            _check_not_past(last, trainer, conf)
            console.print(f"resuming from step {trainer.step} ({last})")
        summary = trainer.fit(progress)
    finally:
        torch.set_num_threads(threads)  # a library call leaves the process as it found it
    output.parent.mkdir(parents=True, exist_ok=True)
    save_matcher(trainer.model.eval(), output,
                 adaptation={"map": model_digest(sfm), "run": stamp, "steps": trainer.step,
                             "images": db_images})
    record = AdaptRecord(
        run=stamp, budget=budget_of(conf), output=str(output), start_weights=str(start),
        start_sha256=file_digest(start),
        model=model_digest(sfm), holdout=holdout, images=len(db_images),
        samples=n_samples, batch_size=train.batch_size, steps=trainer.step,
        train_minutes=round(trainer.train_seconds / 60.0, 3),
        final_loss=summary["last_train_loss"],
        config=json.loads(json.dumps({**asdict(conf), "weights": str(start)}, default=str)))
    write_record(record, trainer.history, output, run_dir)
    return record


def check_recipe(conf: AdaptConfig, start: Path) -> None:
    """The frozen modules, checked against the model before the samples are built (minutes on
    a large map; the loss is checked by TrainConfig itself)."""
    from .model import load_matcher
    from .training.trainer import trainable_parameters

    if conf.train.freeze:
        trainable_parameters(load_matcher(start), conf.train.freeze)  # unknown: refused


def _check_not_past(last: Path, trainer, conf: AdaptConfig) -> None:
    """Resume ``trainer`` from ``last``, refusing a run that already went past this budget
    (its weights would be labelled with less training than they had)."""
    from .training.checkpoints import load_checkpoint

    asked = load_checkpoint(last)["config"]
    trainer.resume(last)
    if conf.steps is not None:
        past = trainer.step > conf.steps
        spent = f"{trainer.step} steps, more than --steps {conf.steps}"
    else:
        minutes = trainer.train_seconds / 60.0
        past = minutes >= conf.minutes and (asked.get("max_minutes") or 0) > conf.minutes
        spent = f"{minutes:.2f} min, more than --minutes {conf.minutes:g}"
    if past:
        raise DgclocError(f"this adaptation already trained {spent}: give at least that "
                          "much, or remove the folder to start over", last.parent)


def write_record(record: AdaptRecord, history: list[dict], output: Path, run_dir: Path) -> None:
    """``<output>.json`` (the record and the per-step losses), ``.md`` and the loss curve."""
    write_text_atomic(output.with_suffix(".json"), json.dumps(
        {**asdict(record), "losses": [h["loss"] for h in history]}, indent=1, default=str))
    curve = run_dir / "curves.png"
    if curve.exists():
        shutil.copyfile(curve, output.with_suffix(".png"))
    budget = ", ".join(f"{v:g} {k}" for k, v in record.budget.items())
    rows = [("start weights", f"`{record.start_weights}`"), ("budget", budget),
            ("database images", record.images), ("samples", record.samples),
            ("steps", record.steps),
            ("training time", f"{record.train_minutes:.2f} min"),
            ("last loss", "–" if record.final_loss is None else f"{record.final_loss:.4f}"),
            ("held out", ", ".join(record.holdout) or "none")]
    rows += [(k, f"`{v}`") for k, v in record.config.items()
             if k not in ("weights", "minutes", "steps")]  # the budget row says them
    table = "\n".join(f"| {k} | {v} |" for k, v in rows)
    write_text_atomic(output.with_suffix(".md"), (
        f"# Scene adaptation: {output.name}\n\n| | |\n|---|---|\n{table}\n\n"
        f"![training loss]({output.with_suffix('.png').name})\n"))


__all__ = ["AdaptConfig", "AdaptRecord", "build_samples", "main"]
