"""Small hand-built inputs shared by several test modules."""

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from dgcloc import provenance, scene_map
from dgcloc.datasets.flat_text import format_numbers, join_records, join_rows
from dgcloc.datasets.model_arrays import ModelArrays, principal_point
from dgcloc.errors import DgclocError
from dgcloc.geometry import Camera
from dgcloc.io.atomic import write_text_atomic
from dgcloc.io.features import Features, write_features
from dgcloc.io.h5 import open_h5
from dgcloc.scene_map import SceneMap

# The provenance of hand-built features files: not from an image folder.
TOY_FEATURES = provenance.Provenance.create("extract", {"toy": True})


def make_features(rng, n=50, descriptors=True):
    return Features(
        keypoints=rng.uniform(0, 100, (n, 2)).astype(np.float32),
        scores=rng.uniform(0, 1, n).astype(np.float32),
        colors=rng.integers(0, 256, (n, 3)).astype(np.uint8),
        image_size=(120, 90),
        descriptors=rng.uniform(0, 200, (n, 128)).astype(np.float32) if descriptors else None,
    )


def write_features_file(path, features_by_name, prov=TOY_FEATURES):
    """A features.h5 of hand-made features, with a provenance record as extract writes one."""
    with open_h5(path, "w") as fd:
        provenance.write_h5(fd, prov)
        for name, features in features_by_name.items():
            write_features(fd, name, features)
    return path


def toy_map(features=TOY_FEATURES) -> SceneMap:
    """3 images, 4 points. Tracks: p0 {0,1,2}, p1 {0,1}, p2 {1,2}, p3 {0,2}.

    Its provenance says it was built from ``features`` (the hand-built features by default).
    """
    tracks = [[0, 1, 2], [0, 1], [1, 2], [0, 2]]
    obs = {0: [(5, 0), (6, 1), (7, 3)], 1: [(1, 0), (2, 1), (3, 2)], 2: [(0, 0), (4, 2), (9, 3)]}
    cam = Camera("PINHOLE", 100, 100, (50, 50, 50, 50))
    return SceneMap(
        point_ids=np.array([10, 11, 12, 13]),
        xyz=np.arange(12, dtype=float).reshape(4, 3),
        rgb=np.zeros((4, 3), np.uint8),
        track_offsets=scene_map._csr(np.array([len(t) for t in tracks])),
        track_image=np.concatenate(tracks),
        image_names=["a", "b", "c"],
        cameras=[cam] * 3,
        cam_from_world_q=np.tile([1.0, 0, 0, 0], (3, 1)),
        cam_from_world_t=np.zeros((3, 3)),
        obs_offsets=scene_map._csr(np.array([3, 3, 3])),
        obs_keypoint=np.array([k for i in range(3) for k, _ in obs[i]]),
        obs_point=np.array([p for i in range(3) for _, p in obs[i]]),
        obs_align_error=np.arange(9, dtype=np.float32),
        n_model_observations=9,
        provenance=provenance.Provenance.create("map", {"toy": True},
                                                {"features": features.fingerprint}),
    )


def write_nvm(path: Path, models: Sequence[ModelArrays]) -> None:
    """NVM_V3 of SIMPLE_RADIAL / pinhole models, as COLMAP's ExportNVM writes it."""
    parts = ["NVM_V3\n"]
    for model in models:
        cam_lines = []
        for i, name in enumerate(model.image_names):
            cam = model.camera(i)
            if cam.model not in ("SIMPLE_RADIAL", "SIMPLE_PINHOLE", "PINHOLE"):
                raise DgclocError(f"NVM stores SIMPLE_RADIAL or pinhole cameras, not "
                                  f"{cam.model} ({name})")
            k = -cam.params[3] if cam.model == "SIMPLE_RADIAL" else 0.0
            pose = model.cam_from_world(i)
            values = [cam.mean_focal, *pose.quat_wxyz, *pose.origin_of_source, k, 0]
            cam_lines.append(" ".join([name, *format_numbers(np.array(values))]) + "\n")
        kp_img = model.keypoint_image()
        has = np.flatnonzero(model.kp_point >= 0)
        order = has[np.argsort(model.kp_point[has], kind="stable")]
        pp = np.array([principal_point(model.camera(i)) for i in range(model.num_images)]
                      ).reshape(-1, 2)
        rel = model.kp_xy[order] - pp[kp_img[order]]
        idx2d = np.arange(len(model.kp_point)) - np.repeat(model.kp_offsets[:-1],
                                                           np.diff(model.kp_offsets))
        elems = np.char.add(" ", join_rows(format_numbers(np.c_[kp_img[order], idx2d[order],
                                                                rel])))
        n_obs = np.bincount(model.kp_point[has], minlength=len(model.point_ids))
        heads = join_rows(format_numbers(np.c_[model.xyz, model.rgb, n_obs]))
        parts += ["\n", f"{model.num_images}\n", *cam_lines, "\n", f"{len(heads)}",
                  join_records(heads, elems, n_obs), "\n"]
    parts.append("\n0\n")
    write_text_atomic(path, "".join(parts))
