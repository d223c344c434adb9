"""What a benchmark run needs on disk, what is missing, and where each file comes from.

``check_dataset`` never reads more than a few small text files and directory listings, so
it is cheap to run before a long job. Download names follow the hloc, PixLoc and GoMatch
instructions (see docs/datasets.md).
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

from rich.console import Console

from .. import layout
from ..errors import DgclocError
from . import cambridge, sevenscenes
from .registry import DATASETS

MSR_7SCENES = ("7-Scenes (Microsoft Research, RGB-D Dataset 7-Scenes project page): "
               "<scene>.zip, then unzip seq-XX.zip inside")
SATTLER_7SCENES = ("hloc pipelines/7Scenes README: 7scenes_sfm_triangulated (Sattler's SIFT "
                   "SfM pseudo ground truth, Brachmann et al. ICCV'21)")
DENSEVLAD_7SCENES = ("hloc pipelines/7Scenes README (PixLoc release): "
                     "7scenes_densevlad_retrieval_top_10")
POSENET = "Cambridge Landmarks (Kendall et al., PoseNet ICCV'15, Cambridge repository): " \
          "<Scene>.zip"
SATTLER_CAMBRIDGE = ("hloc pipelines/Cambridge README: "
                     "CambridgeLandmarks_Colmap_Retriangulated_1024px.zip (Sattler)")
NETVLAD_CAMBRIDGE = ("PixLoc Cambridge-Landmarks release (hloc's pipeline output) or hloc's "
                     "own NetVLAD retrieval: pairs-query-netvlad10.txt")


@dataclass(frozen=True)
class FileStatus:
    """One required (or optional) input of a scene and whether it is there."""

    dataset: str
    scene: str
    item: str
    path: Path
    present: bool
    required_for: tuple[str, ...]  # routes that need it; () = optional
    source: str
    detail: str = ""

    @property
    def optional(self) -> bool:
        return not self.required_for


def _model_present(folder: Path) -> bool:
    return any(all((folder / f"{n}.{ext}").is_file() for n in ("cameras", "images"))
               for ext in ("bin", "txt"))


def _check_7scenes(root: Path, scene: str) -> list[FileStatus]:
    scene_dir = root / scene
    out = []

    def add(item, path, present, routes, source, detail=""):
        out.append(FileStatus("7scenes", scene, item, path, present, routes, source, detail))

    add("scene folder", scene_dir, scene_dir.is_dir(), ("sfm", "depth"), MSR_7SCENES)
    for split in ("TrainSplit.txt", "TestSplit.txt"):
        path = scene_dir / split
        add(split, path, path.is_file(), ("depth",), MSR_7SCENES)
        if not path.is_file():
            continue
        try:
            sequences = sevenscenes.read_split(path)
        except DgclocError as err:
            add(f"{split} contents", path, False, ("depth",), MSR_7SCENES, str(err))
            continue
        for seq in sequences:
            folder = scene_dir / seq
            files = list(folder.glob("frame-*")) if folder.is_dir() else []
            n = {kind: sum(1 for f in files if f.name.endswith(kind))
                 for kind in (".color.png", ".color.jpg", ".depth.png", ".pose.txt")}
            n_color = n[".color.png"] + n[".color.jpg"]
            add(f"{seq} colour frames", folder, n_color > 0, ("sfm", "depth"), MSR_7SCENES,
                f"{n_color} frames")
            add(f"{seq} depth maps", folder, n[".depth.png"] == n_color > 0, ("depth",),
                MSR_7SCENES, f"{n['.depth.png']} of {n_color}")
            add(f"{seq} poses", folder, n[".pose.txt"] == n_color > 0, ("depth",), MSR_7SCENES,
                f"{n['.pose.txt']} of {n_color}")
    model = root / sevenscenes.SFM_DIR / scene / "triangulated"
    own = (model / sevenscenes.TRIANGULATED_NOTE).is_file()
    add("SfM model", model, _model_present(model), ("sfm",),
        SATTLER_7SCENES + ("" if own else "; or `dgcloc data triangulate`"),
        "triangulated by dgcloc, not Sattler's" if own else "")
    test_list = model / "list_test.txt"
    present, detail = _listed_images(test_list, sevenscenes.read_test_list, scene_dir,
                                     "test images")
    add("list_test.txt", test_list, present, ("sfm",), SATTLER_7SCENES, detail)
    pairs = sevenscenes._default_pairs(root, scene)
    found = next((p for p in pairs if p.is_file()), pairs[0])
    add("DenseVLAD pairs", found, found.is_file(), ("sfm",), DENSEVLAD_7SCENES,
        "hloc's protocol; optional for the depth route")
    return out


def _listed_images(list_path: Path, reader, scene_dir: Path, noun: str) -> tuple[bool, str]:
    """Whether a list file exists and every image it names is under ``scene_dir``."""
    if not list_path.is_file():
        return False, ""
    if not scene_dir.is_dir():
        return True, ""
    names = reader(list_path)
    absent = [n for n in names if not (scene_dir / n).is_file()]
    detail = f"{len(names)} {noun}" + (
        f", {len(absent)} missing under {scene_dir} (e.g. {absent[0]})" if absent else "")
    return not absent, detail


def _check_cambridge(root: Path, scene: str) -> list[FileStatus]:
    scene_dir = root / scene
    sattler = root / cambridge.SATTLER_DIR / scene
    out = []

    def add(item, path, present, routes, source, detail=""):
        out.append(FileStatus("cambridge", scene, item, path, present, routes, source, detail))

    add("scene folder", scene_dir, scene_dir.is_dir(), ("sfm",), POSENET)
    n_img = len(list(scene_dir.glob("seq*/*.png"))) if scene_dir.is_dir() else 0
    add("images", scene_dir, n_img > 0, ("sfm",), POSENET, f"{n_img} seq*/*.png")
    for name in ("dataset_train.txt", "dataset_test.txt"):
        add(name, scene_dir / name, (scene_dir / name).is_file(), (), POSENET,
            "PoseNet poses (gt='posenet' only)")
    nvm = scene_dir / "reconstruction.nvm"
    add("reconstruction.nvm", nvm, nvm.is_file(), (), POSENET, "reference='nvm' only")
    add("model_train", sattler / "model_train", _model_present(sattler / "model_train"),
        ("sfm",), SATTLER_CAMBRIDGE)
    add("empty_all", sattler / "empty_all", _model_present(sattler / "empty_all"), ("sfm",),
        SATTLER_CAMBRIDGE)
    query_list = sattler / "list_query.txt"
    present, detail = _listed_images(query_list, cambridge.read_image_list, scene_dir, "queries")
    add("list_query.txt", query_list, present, ("sfm",), SATTLER_CAMBRIDGE, detail)
    pairs = [scene_dir / cambridge.PAIRS_NAME, sattler / cambridge.PAIRS_NAME]
    found = next((p for p in pairs if p.is_file()), pairs[0])
    add("NetVLAD pairs", found, found.is_file(), (), NETVLAD_CAMBRIDGE,
        "optional: dgcloc retrieves without it (not hloc's protocol)")
    return out


_CHECKS = {"7scenes": (_check_7scenes, sevenscenes.SCENES),
           "cambridge": (_check_cambridge, cambridge.SCENES)}


def check_dataset(dataset: str, root: Path, scenes: Iterable[str] | None = None
                  ) -> list[FileStatus]:
    """Per scene, every input file with its presence, the routes needing it and its source."""
    if dataset not in _CHECKS:
        raise DgclocError(f"unknown dataset {dataset!r}; datasets: {', '.join(_CHECKS)}")
    check, all_scenes = _CHECKS[dataset]
    root = Path(root)
    if not root.is_dir():
        raise DgclocError("dataset root not found", root)
    names = [DATASETS[dataset].scene(s) for s in scenes] if scenes else list(all_scenes)
    return [status for scene in names for status in check(root, scene)]


def missing(statuses: Sequence[FileStatus], route: str) -> list[FileStatus]:
    """The absent files that ``route`` needs."""
    return [s for s in statuses if not s.present and route in s.required_for]


def format_check(statuses: Sequence[FileStatus]) -> str:
    """A plain-text table: scene, item, status, needed by, path / detail, then sources."""
    rows = [("scene", "item", "status", "needed by", "path / detail")]
    sources: dict[str, int] = {}
    for s in statuses:
        status = "ok" if s.present else ("missing (optional)" if s.optional else "MISSING")
        ref = sources.setdefault(s.source, len(sources) + 1)
        where = str(s.path) + (f" ({s.detail})" if s.detail else "")
        rows.append((s.scene, s.item, status, ",".join(s.required_for) or "-",
                     f"{where} [{ref}]" if not s.present else where))
    widths = [max(len(r[i]) for r in rows) for i in range(4)]
    lines = ["  ".join(r[i].ljust(widths[i]) for i in range(4)) + "  " + r[4] for r in rows]
    lines.insert(1, "  ".join("-" * w for w in widths) + "  " + "-" * 13)
    absent = {s.source for s in statuses if not s.present}
    if absent:
        lines.append("")
        lines.append("sources of missing files:")
        lines += [f"  [{n}] {src}" for src, n in sources.items() if src in absent]
    return "\n".join(lines)


@contextmanager
def explain_missing_data(dataset: str, root: Path, scene: str, route: str,
                         console: Console | None = None) -> Iterator[None]:
    """Run a benchmark adapter; when it fails on an incomplete download, print what
    `dgcloc data check` prints (each file, where it goes, where it comes from) before the
    error, so the user learns what to fetch instead of one missing path at a time."""
    if not root.is_dir():
        raise DgclocError(f"dataset root not found: put the {dataset} download here "
                          f"(docs/datasets.md lists its files), or give --root DIR, or set "
                          f"${layout.DATA_ENV} to the folder holding {dataset}/", root)
    try:
        yield
    except DgclocError as err:
        statuses = check_dataset(dataset, root, [scene])
        absent = missing(statuses, route)
        if not absent:
            raise
        (console or Console()).print(format_check(statuses), highlight=False, markup=False,
                                     soft_wrap=True)
        raise DgclocError(f"{err}; {len(absent)} file(s) needed by the {route} route are "
                          f"missing under {root} (listed above)") from None
