"""How far apart the two PnP solvers put each query, on the same matches, in benchmark runs.

    python pipelines/localization_benchmark/solver_agreement.py OUT [OUT ...] [--matcher xfeat-nn]

A diagnostic for a verification statistic not in dgcloc yet: each benchmark fold localizes the
same matches with OpenCV's and pycolmap's LO-RANSAC (``runs/<scene>/fold<f>/poses-<label>-
<solver>.txt``). Where both estimate a pose, their camera centres' distance (% of the scene
depth, from ``records.json``) and rotation difference are printed, split by whether the
estimates are right (both within (5 %, 10°)) or not, so one can see whether disagreement
separates the near misses that no inlier, coverage or rival threshold refuses.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from dgcloc.benchmark_records import PRECISION_THRESHOLD, load_records, within
from dgcloc.geometry import camera_center, rotation_angle_deg
from dgcloc.io.text import read_poses


def agreement(outputs: list[Path], matchers: set[str]) -> list[dict]:
    rows = []
    for out in outputs:
        records = load_records(out / "records.json")
        depth = {(r.scene, r.matcher): r.depth for r in records}
        by_query = {}
        for r in records:
            for q in r.queries:
                by_query[(r.scene, r.matcher, r.solver, q.name)] = q
        for fold in sorted((out / "runs").glob("*/fold*")):
            scene = fold.parent.name
            for opencv in sorted(fold.glob("poses-*-opencv.txt")):
                label = opencv.name[len("poses-"):-len("-opencv.txt")]
                if matchers and label not in matchers:
                    continue
                a, b = read_poses(opencv), read_poses(fold / f"poses-{label}-pycolmap.txt")
                for name in sorted(set(a) & set(b)):
                    qa = by_query.get((scene, label, "opencv", name))
                    qb = by_query.get((scene, label, "pycolmap", name))
                    if qa is None or qb is None or (scene, label) not in depth:
                        continue
                    rows.append({
                        "scene": scene, "matcher": label, "query": name,
                        "apart_rel": float(np.linalg.norm(camera_center(a[name])
                                                          - camera_center(b[name])))
                        / depth[(scene, label)],
                        "apart_deg": rotation_angle_deg(a[name], b[name]),
                        "right": within(qa, PRECISION_THRESHOLD) and within(qb,
                                                                           PRECISION_THRESHOLD),
                        "errors": (qa.translation_rel, qb.translation_rel)})
    return rows


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("outputs", type=Path, nargs="+")
    parser.add_argument("--matcher", action="append", default=[])
    args = parser.parse_args()
    rows = agreement(args.outputs, set(args.matcher))
    for right in (True, False):
        group = [r for r in rows if r["right"] is right]
        if not group:
            continue
        apart = np.array([r["apart_rel"] for r in group]) * 100
        print(f"{'right' if right else 'not right (either solver)'}: {len(group)} queries, "
              f"solvers apart (% of depth) median {np.median(apart):.2f}, "
              f"90th percentile {np.percentile(apart, 90):.2f}, max {apart.max():.2f}")
    for r in sorted((r for r in rows if not r["right"]), key=lambda r: r["apart_rel"]):
        print(f"  {r['scene']:15s} {r['matcher']:20s} {r['query']:16s} apart "
              f"{100 * r['apart_rel']:6.2f} % {r['apart_deg']:6.2f}°, errors (opencv, "
              f"pycolmap) {100 * r['errors'][0]:.1f} %, {100 * r['errors'][1]:.1f} %")
