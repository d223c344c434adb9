"""The localization benchmark's scenes: real captures from ``shared/``, each with its split.

Every choice is tuned on the ``validation`` scenes; the ``evaluation`` scenes are only reported.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

from .errors import DgclocError

Split = Literal["validation", "evaluation"]


@dataclass(frozen=True)
class Capture:
    """One real capture of the localization benchmark (``dgcloc benchmark localization
    --scene kermit``), as opposed to a dataset's benchmark scene (``dgcloc localize --scene
    chess``, :mod:`dgcloc.datasets`); ``path`` is relative to the shared folder."""

    name: str
    path: str
    split: Split
    reference: Literal["sfm", "7scenes"]
    licence: str
    kind: str
    # one camera for all photos: a fixed lens whose files carry no focal length
    single_camera: bool = False

    def images(self, shared: Path) -> Path:
        root = Path(shared) / self.path
        return root / "images" if (root / "images").is_dir() else root


SCENES: tuple[Capture, ...] = (
    Capture("british_museum", "data/train/vggsfm_british_museum", "validation", "sfm",
                   "CC BY-NC 4.0 (evaluation only)", "Internet photos, landmark facade"),
    # Not trained on by the shipped model; a model trained on them must drop them from here.
    Capture("et", "data/train/bundler_et", "validation", "sfm", "GPL",
                   "plush toy on books, indoor"),
    Capture("kermit", "data/train/bundler_kermit", "validation", "sfm", "GPL",
                   "plush toy on a chair, indoor"),
    Capture("copr", "data/train/odm_copr", "validation", "sfm", "CC BY-SA 4.0",
                   "low-altitude aerial, coastal dunes"),
    # A dense museum capture (CC BY-NC-SA 4.0, evaluation only): square crops of one camera
    # whose focal tag was removed, so one shared camera (its SOURCE.md).
    Capture("alexander", "data/train/vork_alexander", "validation", "sfm",
                   "CC BY-NC-SA 4.0 (evaluation only)", "marble head in a gallery, dense",
                   single_camera=True),
    # The second dense museum capture (119 photos, CC BY-NC-SA 4.0, evaluation only), square
    # crops of one camera with the focal tag removed, as alexander.
    Capture("mold_gold_cape", "data/train/vork_mold_gold_cape", "validation", "sfm",
                   "CC BY-NC-SA 4.0 (evaluation only)", "gold cape on its support, dense",
                   single_camera=True),
    # Not trained on by the shipped model (Apache-2.0, so a later model may train on it and
    # must then drop it from here).
    Capture("viking", "data/train/sfm_viking", "validation", "sfm", "Apache-2.0",
                   "painted figurine, ring of views, dense"),
    Capture("kitchen", "data/train/vggsfm_kitchen", "evaluation", "sfm",
                   "CC BY-NC 4.0 (evaluation only)", "LEGO on a table, indoor 360°"),
    Capture("apple", "data/train/vggsfm_apple", "evaluation", "sfm",
                   "CC BY-NC 4.0 (evaluation only)", "object on a table, indoor"),
    Capture("s06", "data/train/vggsfm_s06", "evaluation", "sfm",
                   "CC BY-NC 4.0 (evaluation only)", "building entrance, outdoor"),
    Capture("statue", "data/train/vggsfm_statue", "evaluation", "sfm",
                   "CC BY-NC 4.0 (evaluation only)", "statue in a station hall"),
    Capture("stairs", "data/real/7scenes_stairs_kapture", "evaluation", "7scenes",
                   "MSR-LA (7-Scenes)", "7Scenes RGB-D frames, indoor"),
    Capture("sacre_coeur", "data/real/hloc_sacre_coeur/mapping", "evaluation", "sfm",
                   "Flickr CC (hloc demo)", "tourist photos, wide baseline"),
)


def select_scenes(names: Sequence[str] = (), split: str = "all") -> list[Capture]:
    """The scenes named, or those of ``split`` (validation | evaluation | all)."""
    if split not in ("validation", "evaluation", "all"):
        raise DgclocError(f"--split must be validation, evaluation or all, got {split!r}")
    by_name = {s.name: s for s in SCENES}
    unknown = [n for n in names if n not in by_name]
    if unknown:
        raise DgclocError(f"unknown benchmark scene {unknown[0]!r}; scenes: "
                          f"{', '.join(by_name)}")
    chosen = [by_name[n] for n in names] if names else list(SCENES)
    return [s for s in chosen if split == "all" or s.split == split]
