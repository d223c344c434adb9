"""Held-out evaluation of a trained DGC-GNN (the numbers of docs/model_card.md).

Usage: python pipelines/shipped_model/evaluate.py WEIGHTS OUT_DIR [DATA_DIR]

1. Matching benchmark on SfM pairs of a real scene never trained on (vggsfm_british_museum),
   the 7Scenes stairs RGB-D pairs, and held-out synthetic renders: trained vs untrained twin
   vs Oracle.
2. Localization on the bundled Sacré-Cœur photos, leave-one-out: trained vs untrained vs the
   SIFT baseline.
3. Localization on the shared 7Scenes stairs frames (depth route).
4. Outlier sensitivity on the two held-out real scenes: all british_museum query–db pairs
   (up to 10 db images per query, k = 1) and the SfM pairs of the bundled Sacré-Cœur photos
   (its demo reference model, up to 5 db images per query), with at most 50 % / 80 % outliers
   per side and unfiltered (the localization setting: 1024 query keypoints against the points
   of one db image).
"""

import json
import sys
import tempfile
from pathlib import Path

import torch
from outlier_auc import SHARED, by_outlier_rate, real_pairs
from rich.console import Console

from dgcloc import demo, evaluate_matching
from dgcloc.datasets import prepare_scene
from dgcloc.model import DGCGNN, load_matcher, save_matcher
from dgcloc.pipeline import RunConfig, run_scene
from dgcloc.pnp import confs
from dgcloc.training.cache import main as build_cache
from dgcloc.training.cache_format import read_samples


def main(weights: Path, out: Path, data: Path) -> dict:
    out.mkdir(parents=True, exist_ok=True)
    console = Console(quiet=True)
    torch.manual_seed(0)
    untrained = out / "untrained.pt"
    save_matcher(DGCGNN(load_matcher(weights).cfg), untrained)
    results: dict = {"matching": {}, "localization": {}}

    stairs = data / "stairs_rgbd.h5"
    build_cache("rgbd", stairs, seed=0, progress=False,
                rgbd=[SHARED / "data/real/7scenes_stairs_kapture"])
    sets = {"british_museum (SfM, held out)": data / "val_sfm.h5",
            "synthetic (held out)": data / "val_syn.h5",
            "7scenes stairs (RGB-D)": stairs}
    fns = {"Oracle": evaluate_matching.oracle,
           "DGC-GNN trained": evaluate_matching.dgcgnn(load_matcher(weights)),
           "DGC-GNN untrained": evaluate_matching.dgcgnn(load_matcher(untrained))}
    for name, path in sets.items():
        samples = read_samples(path)
        rows = [evaluate_matching.evaluate(m, samples, fn) for m, fn in fns.items()]
        results["matching"][name] = {
            "table": evaluate_matching.markdown_table(rows),
            "rows": [r.to_dict() for r in rows],
        }

    for label, w in (("trained", weights), ("untrained", untrained)):
        outputs = demo.main(out / f"demo_{label}", ["dgcgnn"], progress=False, console=console,
                            matcher_options={"dgcgnn": {"weights": w}})
        results["localization"][f"Sacré-Cœur LOO, DGC-GNN {label}"] = _summary(
            json.loads(outputs["dgcgnn:json"].read_text()))
    outputs = demo.main(out / "demo_sift", ["sift-nn"], progress=False, console=console)
    results["localization"]["Sacré-Cœur LOO, SIFT baseline"] = _summary(
        json.loads(outputs["sift-nn:json"].read_text()))

    results["matching"].update(by_outlier_rate(fns, real_pairs(data, out)))

    root = Path(tempfile.mkdtemp())
    (root / "stairs").symlink_to(SHARED / "data/real/7scenes_stairs_kapture")
    for label, w in (("trained", weights), ("untrained", untrained), ("sift", None)):
        inputs = prepare_scene("7scenes", "stairs", root, out / f"stairs_{label}", "depth")
        conf = RunConfig(matcher="sift-nn" if w is None else "dgcgnn",
                         matcher_options={} if w is None else {"weights": w},
                         pnp=confs[inputs.protocol.pnp], units="m")
        res = run_scene(inputs, out / f"stairs_{label}", conf,
                        progress=False, console=console)
        rec = json.loads(res.report.read_text())
        results["localization"][f"7scenes stairs, {label}"] = _summary(rec)
    (out / "results.json").write_text(json.dumps(results, indent=2, default=str))
    return results


def _summary(record: dict) -> dict:
    keys = ("median_translation", "median_rotation_deg", "n_localized", "n_queries")
    return {p: {k: record[p][k] for k in keys} for p in ("hloc", "gomatch")}


if __name__ == "__main__":
    w, o = Path(sys.argv[1]), Path(sys.argv[2])
    d = Path(sys.argv[3]) if len(sys.argv) > 3 else Path("outputs/shipped_model/data")
    print(json.dumps(main(w, o, d), indent=2, default=str))
