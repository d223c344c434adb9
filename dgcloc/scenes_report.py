"""One report across benchmark scenes: the paper's table layout, plots and match pictures.

Input: the work directories of several runs (each with ``report.json`` from
:func:`dgcloc.pipeline.run_scene`). Output: ``report.md`` that opens with the comparison
table (median translation / ° per scene under both protocols, map size), then each scene's
protocol notes, recall, the error curves of every scene and match pictures of chosen
queries. Translations are in cm only for runs in metres; other runs keep their own units
(an SfM model's scale is arbitrary, so ×100 would invent centimetres). Reference rows (e.g.
the numbers a paper reports) come from a JSON file the user gives, so nothing is quoted that
was not measured or sourced.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

from . import layout
from .errors import DgclocError
from .evaluation import Evaluation
from .geometry import Camera
from .io.atomic import write_text_atomic
from .io.features import read_features
from .io.matches import read_all_matches
from .io.plain_json import finite_or_none
from .match import points_by_id
from .pnp import PnPConfig, estimate_pose
from .report import JSON_NAME, PNG_NAME, clean_notes, load_report, read_pose_log
from .scene_map import SceneMap
from .visualize import save_match_figure

METRE_NAMES = frozenset({"m", "meter", "meters", "metre", "metres"})
DEFAULT_UNITS = "scene units"


def is_metres(units: str) -> bool:
    """Whether a report's ``units`` label means metres (only then are cm shown)."""
    return units.strip().lower() in METRE_NAMES


@dataclass
class SceneRun:
    """One scene's finished run."""

    name: str
    workdir: Path
    record: dict
    evaluation: Evaluation

    @classmethod
    def load(cls, name: str, workdir: Path) -> SceneRun:
        path = Path(workdir) / JSON_NAME
        record = load_report(path)
        if record.get("queries") is None:
            raise DgclocError("run has no evaluation (no ground truth)", workdir)
        units, notes = record.get("units", DEFAULT_UNITS), record.get("notes", [])
        if not isinstance(units, str) or not units.strip():
            raise DgclocError("'units' must be a non-empty text", path)
        if not isinstance(notes, (str, list)) or not all(isinstance(n, str) for n in notes):
            raise DgclocError("'notes' must be a list of texts", path)
        try:
            evaluation = Evaluation.from_dict(record)
        except DgclocError as err:
            raise DgclocError(str(err), path) from None
        return cls(name, Path(workdir), record, evaluation)

    @property
    def units(self) -> str:
        """The run's own translation units (thresholds and errors are in these)."""
        return self.record.get("units", DEFAULT_UNITS).strip()

    @property
    def table_units(self) -> str:
        return "cm" if is_metres(self.units) else self.units

    @property
    def table_scale(self) -> float:
        return 100.0 if is_metres(self.units) else 1.0

    @property
    def notes(self) -> list[str]:
        return clean_notes(self.record.get("notes", []))

    @property
    def extra(self) -> dict:
        extra = self.record.get("extra")
        return extra if isinstance(extra, dict) else {}

    @property
    def map_mb(self) -> float | None:
        info = self.extra.get("map")
        mb = info.get("file_mb") if isinstance(info, dict) else None
        return float(mb) if isinstance(mb, (int, float)) and not isinstance(mb, bool) else None


def _t_deg(t: float, r: float, run: SceneRun) -> str:
    if not (math.isfinite(t) and math.isfinite(r)):
        return "–"
    if is_metres(run.units):
        return f"{t * run.table_scale:.1f} / {r:.2f}"
    return f"{t:.3g} / {r:.2f}"  # an SfM scale can be anything: keep 3 significant digits


def _md(text: object) -> str:
    return str(text).replace("|", "\\|").replace("\n", " ")


def mixed_units(runs: Sequence[SceneRun]) -> bool:
    return len({r.table_units for r in runs}) > 1


def comparison_table(runs: Sequence[SceneRun],
                     reference: Mapping[str, Mapping[str, str]] | None = None) -> str:
    """Rows = methods, columns = scenes; cells 'median t / median R (°)', t in cm for runs in
    metres and in the run's own units otherwise. Mixed units are named in each column."""
    mixed = mixed_units(runs)
    scenes = [f"{_md(r.name)} ({_md(r.table_units)})" if mixed else _md(r.name) for r in runs]
    lines = ["| method | " + " | ".join(scenes) + " |", "|" + "---|" * (len(scenes) + 1)]
    for protocol in ("hloc", "gomatch"):
        cells = [_t_deg(r.evaluation.summary(protocol).median_translation,
                        r.evaluation.summary(protocol).median_rotation_deg, r)
                 for r in runs]
        lines.append(f"| dgcloc ({protocol} protocol) | " + " | ".join(cells) + " |")
    for method, row in (reference or {}).items():
        lines.append(f"| {_md(method)} (reported) | "
                     + " | ".join(_md(row.get(r.name, "–")) for r in runs) + " |")
    sizes = [f"{r.map_mb:.2f}" if r.map_mb is not None else "–" for r in runs]
    lines.append("| map size, MB (dgcloc) | " + " | ".join(sizes) + " |")
    return "\n".join(lines) + "\n"


def table_caption(runs: Sequence[SceneRun]) -> str:
    """The sentence above :func:`comparison_table` that says the translation unit."""
    if mixed_units(runs):
        return ("Median translation / rotation (°) per scene; each column names its translation "
                "unit (cm for scenes in metres, otherwise the scene's own units).")
    return f"Median translation ({runs[0].table_units}) / rotation (°) per scene."


def recall_table(runs: Sequence[SceneRun]) -> str:
    """Per scene, recall at that run's own thresholds and units (datasets use different ones)."""
    lines = ["| scene | localized | recall |", "|---|---|---|"]
    for r in runs:
        s = r.evaluation.hloc
        cells = ", ".join(f"{t.label(r.units)} {100 * s.recall[t]:.1f} %"
                          for t in r.evaluation.thresholds)
        lines.append(f"| {_md(r.name)} | {s.n_localized} / {s.n_queries} | {_md(cells)} |")
    return "\n".join(lines) + "\n"


def notes_section(runs: Sequence[SceneRun]) -> list[str]:
    """Markdown lines of every scene's protocol notes; none when no run has any."""
    lines = [f"- **{_md(r.name)}**: {_md(n)}" for r in runs for n in r.notes]
    return ["## Protocol notes", "", *lines, ""] if lines else []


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
    log_path = layout.log_for(run.workdir / layout.POSES)
    log = read_pose_log(log_path)
    try:
        cameras = {q["name"]: Camera(**q["camera"]) for q in log["queries"] if "camera" in q}
        pnp = PnPConfig(**log["pnp"])
    except (TypeError, ValueError):
        raise DgclocError("the cameras or PnP settings in this pose log cannot be read",
                          log_path) from None
    matcher = run.extra.get("matcher", "sift-nn")
    matches = read_all_matches(run.workdir / layout.matches(matcher))
    smap = SceneMap.load(run.workdir / layout.MAP)
    paths = []
    for name in names:
        if name not in cameras or name not in matches:
            continue
        m = matches[name]
        keypoints = read_features(run.workdir / layout.FEATURES, name).keypoints[m.keypoint_index]
        xyz = points_by_id(smap, m.point3D_id)
        res = estimate_pose(name, keypoints, xyz, cameras[name], pnp)
        path = out_dir / f"matches_{run.name}_{name.replace('/', '_')}.png"
        save_match_figure(path, images / name, keypoints, xyz, res.inlier_mask, cameras[name],
                          res.cam_from_world,
                          f"{run.name} {name}: {res.num_inliers}/{res.num_matches} inliers")
        paths.append(path)
    return paths


def parse_runs(items: Sequence[str]) -> dict[str, Path]:
    """``NAME=WORKDIR`` items (``dgcloc report --run``) as {name: workdir}."""
    runs = {}
    for item in items:
        name, sep, path = item.partition("=")
        if not sep or not name or not path:
            raise DgclocError(f"--run takes NAME=WORKDIR, got {item!r}")
        runs[name] = Path(path)
    return runs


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
    ref_rows = None if reference is None else read_reference(Path(reference))
    md = [f"# {title}", "", table_caption(loaded), "", comparison_table(loaded, ref_rows), "",
          "hloc protocol: camera-centre error, failures count as ∞; gomatch protocol: "
          "‖t − t_gt‖ of world→camera translations over localized queries only.", ""]
    if ref_rows and not all(is_metres(r.units) for r in loaded):
        md += ["Reported rows are quoted as given (cm / ° in papers); they compare only with "
               "scenes in metres.", ""]
    md += notes_section(loaded)
    md += ["## Recall (hloc protocol)", "", recall_table(loaded), "", "## Error curves", ""]
    for run in loaded:
        png = run.workdir / PNG_NAME
        if png.exists():
            target = out_dir / f"error_curves_{run.name}.png"
            target.write_bytes(png.read_bytes())
            md += [f"### {run.name}", "", f"![{run.name} error curves]({target.name})", ""]
    if pictures_per_scene > 0:
        md += ["## Matches (green: RANSAC inliers, red: outliers)", ""]
        for run in loaded:
            root = (images or {}).get(run.name) or run.extra.get("images")
            if root is None or not Path(root).is_dir():
                continue
            for path in draw_queries(run, pick_queries(run, pictures_per_scene), out_dir,
                                     Path(root)):
                md += [f"![{path.stem}]({path.name})", ""]
    target = out_dir / "report.md"
    write_text_atomic(target, "\n".join(md))
    summary = {r.name: {"units": r.units,
                        "hloc": finite_or_none(r.evaluation.hloc.median_translation),
                        "gomatch": finite_or_none(r.evaluation.gomatch.median_translation)}
               for r in loaded}
    write_text_atomic(out_dir / "scenes.json", json.dumps(summary, indent=2, allow_nan=False))
    return target


def read_reference(path: Path) -> dict[str, dict[str, str]]:
    """The ``--reference`` rows ``{method: {scene: 'cm / deg'}}``, checked before use."""
    try:
        rows = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise DgclocError("reference rows not found", path) from None
    except (OSError, UnicodeDecodeError):
        raise DgclocError("cannot read the reference rows", path) from None
    except json.JSONDecodeError as e:
        raise DgclocError(f"not valid JSON ({e.msg} at line {e.lineno})", path) from None
    if not isinstance(rows, dict) or not all(isinstance(v, dict) for v in rows.values()):
        raise DgclocError("reference rows must look like {\"method\": {\"scene\": \"cm / deg\"}}",
                          path)
    return {str(m): {str(k): str(v) for k, v in row.items()} for m, row in rows.items()}

