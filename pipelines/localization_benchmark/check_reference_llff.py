"""A benchmark reference SfM against a capture's upstream LLFF camera poses.

    python pipelines/localization_benchmark/check_reference_llff.py \
        OUT/scenes/mold_gold_cape/reference/model ../shared/data/train/vork_mold_gold_cape

The two sets of camera centres are aligned by a similarity (Umeyama); printed are the centres'
distances after alignment, as a percentage of the mean camera distance from their centroid,
and the rotation differences. ``poses_bounds.npy`` rows follow the sorted image names; the LLFF
rotation's columns are (down, right, backward), so COLMAP's camera-to-world rotation is its
columns [1, 0, -2] (the capture's SOURCE.md).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from dgcloc.geometry import Rigid3d, camera_center
from dgcloc.io.colmap import read_model


def compare(model_dir: Path, capture: Path) -> dict[str, float]:
    rows = np.load(capture / "poses_bounds.npy")
    names = sorted(p.name for p in (capture / "images").iterdir())
    ours, theirs, pairs = [], [], []
    for image in read_model(model_dir).images.values():
        if not image.has_pose:
            continue
        llff = rows[names.index(image.name), :15].reshape(3, 5)
        world_from_cam = llff[:, [1, 0, 2]] * np.array([1.0, 1.0, -1.0])
        pose = Rigid3d.from_pycolmap(image.cam_from_world())
        ours.append(camera_center(pose))
        theirs.append(llff[:, 3])
        pairs.append((pose.rotation.T, world_from_cam))
    a, b = np.array(ours), np.array(theirs)
    a0, b0 = a - a.mean(0), b - b.mean(0)
    u, s, vt = np.linalg.svd(b0.T @ a0)
    d = np.diag([1.0, 1.0, np.sign(np.linalg.det(u @ vt))])
    rotation = u @ d @ vt
    scale = float((s * np.diag(d)).sum() / (a0**2).sum())
    aligned = scale * a0 @ rotation.T + b.mean(0)
    error = np.linalg.norm(aligned - b, axis=1) / np.linalg.norm(b0, axis=1).mean()
    angles = [np.degrees(np.arccos(np.clip((np.trace((rotation @ mine).T @ up) - 1) / 2, -1, 1)))
              for mine, up in pairs]
    return {"images": len(a), "centre_median_pct": 100 * float(np.median(error)),
            "centre_max_pct": 100 * float(error.max()),
            "rotation_median_deg": float(np.median(angles)),
            "rotation_max_deg": float(np.max(angles))}


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("model", type=Path)
    parser.add_argument("capture", type=Path)
    args = parser.parse_args()
    r = compare(args.model, args.capture)
    print(f"{r['images']} images; centres after a similarity: median "
          f"{r['centre_median_pct']:.2f} %, max {r['centre_max_pct']:.2f} % of the mean camera "
          f"distance; rotations: median {r['rotation_median_deg']:.2f}°, max "
          f"{r['rotation_max_deg']:.2f}°")
