"""``matches-<matcher>.h5``: per query group (nested by ``/`` as hloc), its 2D-3D correspondences.

Datasets: ``keypoint_index`` (K,) int64 into the query's keypoints in features.h5,
``point3D_id`` (K,) int64 COLMAP point ids, ``scores`` (K,) float32. Attributes: the
matcher name and the database images it was matched against, in retrieval order.
"""

from __future__ import annotations

from dataclasses import dataclass

import h5py
import numpy as np

from ..errors import DgclocError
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


def _checked(path, name: str, m: QueryMatches) -> QueryMatches:
    """A query's matches as the localize stage may use them: three 1-D arrays of one length,
    integer indices that are not negative, finite scores."""
    arrays = (m.keypoint_index, m.point3D_id, m.scores)
    if any(a.ndim != 1 for a in arrays) or len({len(a) for a in arrays}) != 1:
        raise DgclocError(f"corrupt matches of {name!r}: keypoint_index, point3D_id and scores "
                          f"have shapes {[a.shape for a in arrays]}", path)
    if not all(np.issubdtype(a.dtype, np.integer) for a in arrays[:2]) \
            or (len(m) and (m.keypoint_index.min() < 0 or m.point3D_id.min() < 0)):
        raise DgclocError(f"corrupt matches of {name!r}: indices must be integers ≥ 0", path)
    if not np.all(np.isfinite(m.scores)):
        raise DgclocError(f"corrupt matches of {name!r}: non-finite scores", path)
    return m


def read_all_matches(path) -> dict[str, QueryMatches]:
    out: dict[str, QueryMatches] = {}
    with open_h5(path, "r") as fd:

        def visit(name, obj):
            if isinstance(obj, h5py.Group) and "keypoint_index" in obj:
                try:
                    m = QueryMatches(obj["keypoint_index"][()], obj["point3D_id"][()],
                                     obj["scores"][()], str(obj.attrs["matcher"]),
                                     [str(s) for s in obj.attrs["db_images"]])
                except KeyError as err:
                    raise DgclocError(f"corrupt matches of {name!r} ({err})", path) from None
                out[name] = _checked(path, name, m)

        fd.visititems(visit)
    return out
