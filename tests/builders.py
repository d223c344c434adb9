"""Small hand-built inputs shared by several test modules."""

import numpy as np

from dgcloc import provenance, scene_map
from dgcloc.geometry import Camera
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
