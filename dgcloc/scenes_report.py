"""One report across benchmark scenes: the paper's table layout, plots and match pictures.

Input: the work directories of several runs (each with ``report.json`` from
:func:`dgcloc.pipeline.run_scene`). Output: ``report.md`` that opens with the comparison
table (median cm / ° per scene under both protocols, map size), then recall, the error
curves of every scene and match pictures of chosen queries. Reference rows (e.g. the
numbers a paper reports) come from a JSON file the user gives, so nothing is quoted that
was not measured or sourced.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .errors import DgclocError
from .evaluation import Evaluation
from .geometry import Camera
from .io.atomic import write_text_atomic
from .io.features import read_features
from .io.matches import read_all_matches
from .localize import PnPConfig, estimate_pose
from .match import points_by_id
from .report import load_report
from .scene_map import SceneMap
from .visualize import save_match_figure


@dataclass
class SceneRun:
    """One scene's finished run."""

    name: str
    workdir: Path
    record: dict
    evaluation: Evaluation

    @classmethod
    def load(cls, name: str, workdir: Path) -> SceneRun:
        record = load_report(Path(workdir) / "report.json")
        if record.get("queries") is None:
            raise DgclocError("run has no evaluation (no ground truth)", workdir)
        return cls(name, Path(workdir), record, Evaluation.from_dict(record))

    @property
    def map_mb(self) -> float | None:
        return (self.record.get("extra") or {}).get("map", {}).get("file_mb")


def _cm_deg(t: float, r: float, scale: float) -> str:
    if not (math.isfinite(t) and math.isfinite(r)):
        return "–"
    return f"{t * scale:.1f} / {r:.2f}"


def comparison_table(runs: Sequence[SceneRun], reference: Mapping[str, Mapping[str, str]]
                     | None = None, metres_to: float = 100.0) -> str:
    """Rows = methods, columns = scenes; cells 'median t (cm) / median R (°)'."""
    scenes = [r.name for r in runs]
    lines = ["| method | " + " | ".join(scenes) + " |", "|" + "---|" * (len(scenes) + 1)]
    for protocol in ("hloc", "gomatch"):
        cells = [_cm_deg(r.evaluation.summary(protocol).median_translation,
                         r.evaluation.summary(protocol).median_rotation_deg, metres_to)
                 for r in runs]
        lines.append(f"| dgcloc ({protocol} protocol) | " + " | ".join(cells) + " |")
    for method, row in (reference or {}).items():
        lines.append(f"| {method} (reported) | "
                     + " | ".join(str(row.get(s, "–")) for s in scenes) + " |")
    sizes = [f"{r.map_mb:.2f}" if r.map_mb is not None else "–" for r in runs]
    lines.append("| map size, MB (dgcloc) | " + " | ".join(sizes) + " |")
    return "\n".join(lines) + "\n"


def recall_table(runs: Sequence[SceneRun], units: str = "m") -> str:
    """Per scene, recall at that run's own thresholds (datasets use different ones)."""
    lines = ["| scene | localized | recall |", "|---|---|---|"]
    for r in runs:
        s = r.evaluation.hloc
        cells = ", ".join(f"{t.label(units)} {100 * s.recall[t]:.1f} %"
                          for t in r.evaluation.thresholds)
        lines.append(f"| {r.name} | {s.n_localized} / {s.n_queries} | {cells} |")
    return "\n".join(lines) + "\n"


def pick_queries(run: SceneRun, count: int) -> list[str]:
    """The best and the worst localized queries (by camera-centre error), for pictures."""
    rows = sorted((q for q in run.evaluation.queries if q.localized),
                  key=lambda q: q.center_error)
    if len(rows) <= count:
        return [q.name for q in rows]
    half = max(count // 2, 1)
    return [q.name for q in rows[:half]] + [q.name for q in rows[-(count - half):]]


def draw_queries(run: SceneRun, names: Sequence[str], out_dir: Path, images: Path) -> list[Path]:
    """Match pictures of ``names`` from the run's files; RANSAC is seeded, so re-running it
    on the stored matches gives the run's own inliers and pose."""
    log = json.loads((run.workdir / "poses_log.json").read_text())
    cameras = {q["name"]: Camera(**q["camera"]) for q in log["queries"] if "camera" in q}
    pnp = PnPConfig(**log["pnp"])
    matcher = run.record.get("extra", {}).get("matcher", "sift-nn")
    matches = read_all_matches(run.workdir / f"matches-{matcher}.h5")
    smap = SceneMap.load(run.workdir / "map.h5")
    paths = []
    for name in names:
        if name not in cameras or name not in matches:
            continue
        m = matches[name]
        keypoints = read_features(run.workdir / "features.h5", name).keypoints[m.keypoint_index]
        xyz = points_by_id(smap, m.point3D_id)
        res = estimate_pose(name, keypoints, xyz, cameras[name], pnp)
        path = out_dir / f"matches_{run.name}_{name.replace('/', '_')}.png"
        save_match_figure(path, images / name, keypoints, xyz, res.inlier_mask, cameras[name],
                          res.cam_from_world,
                          f"{run.name} {name}: {res.num_inliers}/{res.num_matches} inliers")
        paths.append(path)
    return paths


def write_scenes_report(
    runs: Mapping[str, Path],
    out_dir: Path,
    *,
    title: str = "dgcloc benchmark report",
    reference: Path | None = None,
    images: Mapping[str, Path] | None = None,
    pictures_per_scene: int = 2,
) -> Path:
    """Write ``out_dir/report.md`` (+ copies of the plots) for the runs ``{scene: workdir}``."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    loaded = [SceneRun.load(name, path) for name, path in runs.items()]
    if not loaded:
        raise DgclocError("no runs to report")
    ref_rows = None
    if reference is not None:
        try:
            ref_rows = json.loads(Path(reference).read_text())
        except (OSError, json.JSONDecodeError) as err:
            raise DgclocError(f"cannot read reference rows ({err})", reference) from None
    md = [f"# {title}", "", "Median translation (cm) / rotation (°) per scene.", "",
          comparison_table(loaded, ref_rows), "",
          "hloc protocol: camera-centre error, failures count as ∞; gomatch protocol: "
          "‖t − t_gt‖ of world→camera translations over localized queries only.", "",
          "## Recall (hloc protocol)", "", recall_table(loaded), "", "## Error curves", ""]
    for run in loaded:
        png = run.workdir / "error_curves.png"
        if png.exists():
            target = out_dir / f"error_curves_{run.name}.png"
            target.write_bytes(png.read_bytes())
            md += [f"### {run.name}", "", f"![{run.name} error curves]({target.name})", ""]
    if pictures_per_scene > 0:
        md += ["## Matches (green: RANSAC inliers, red: outliers)", ""]
        for run in loaded:
            root = (images or {}).get(run.name) or run.record.get("extra", {}).get("images")
            if root is None or not Path(root).is_dir():
                continue
            for path in draw_queries(run, pick_queries(run, pictures_per_scene), out_dir,
                                     Path(root)):
                md += [f"![{path.stem}]({path.name})", ""]
    target = out_dir / "report.md"
    write_text_atomic(target, "\n".join(md))
    summary = {r.name: {"hloc": r.evaluation.hloc.median_translation,
                        "gomatch": r.evaluation.gomatch.median_translation} for r in loaded}
    write_text_atomic(out_dir / "scenes.json", json.dumps(
        summary, indent=2, default=lambda x: None if not np.isfinite(x) else x))
    return target
