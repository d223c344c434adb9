"""``matches-<matcher>.h5``: per query group (nested by ``/`` as hloc), its 2D-3D correspondences.

Datasets: ``keypoint_index`` (K,) int64 into the query's keypoints in features.h5,
``point3D_id`` (K,) int64 COLMAP point ids, ``scores`` (K,) float32. Attributes: the
matcher name and the database images it was matched against, in retrieval order.
"""

from __future__ import annotations

from dataclasses import dataclass

import h5py
import numpy as np

from .h5 import open_h5


@dataclass
class QueryMatches:
    keypoint_index: np.ndarray
    point3D_id: np.ndarray
    scores: np.ndarray
    matcher: str
    db_images: list[str]

    def __len__(self) -> int:
        return len(self.keypoint_index)


def write_query_matches(fd: h5py.File, name: str, m: QueryMatches) -> None:
    if name in fd:
        del fd[name]
    grp = fd.create_group(name)
    grp.create_dataset("keypoint_index", data=m.keypoint_index.astype(np.int64))
    grp.create_dataset("point3D_id", data=m.point3D_id.astype(np.int64))
    grp.create_dataset("scores", data=m.scores.astype(np.float32))
    grp.attrs["matcher"] = m.matcher
    grp.attrs["db_images"] = np.array(m.db_images, dtype=h5py.string_dtype())


def read_all_matches(path) -> dict[str, QueryMatches]:
    out: dict[str, QueryMatches] = {}
    with open_h5(path, "r") as fd:

        def visit(name, obj):
            if isinstance(obj, h5py.Group) and "keypoint_index" in obj:
                out[name] = QueryMatches(
                    obj["keypoint_index"][()],
                    obj["point3D_id"][()],
                    obj["scores"][()],
                    str(obj.attrs["matcher"]),
                    [str(s) for s in obj.attrs["db_images"]],
                )

        fd.visititems(visit)
    return out
