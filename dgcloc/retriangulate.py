"""Re-triangulate a map on dgcloc's own keypoints, with the model's poses held fixed.

A COLMAP model's points sit on COLMAP's SIFT keypoints. Learned keypoints (XFeat) fall
elsewhere: on a real map only ~20 % of the model's observations find an XFeat keypoint to tie
to, too few to localize. As hloc's ``triangulation`` does, the database images' own keypoints
are matched across covisible pairs (the model's covisibility) and triangulated from the known
poses:

1. 2D-2D matches per pair by the detector's matcher (LighterGlue for XFeat), kept when they
   agree with the pair's known relative pose (epipolar distance);
2. tracks = connected components of the matches; a track with two keypoints of one image is
   ambiguous and dropped;
3. each track is triangulated by a linear multi-view DLT (batched over tracks); while an
   observation reprojects beyond ``max_reprojection_px``, the worst one of its track is
   dropped and the track re-triangulated (``refine_rounds`` times, as COLMAP filters tracks
   rather than losing them to one wrong match);
4. a track is kept when two or more observations remain, it lies in front of each camera,
   reprojects within ``max_reprojection_px`` in each and sees a triangulation angle of at
   least ``min_angle_deg``.

The output is a COLMAP model (cameras, images with poses and keypoints, points) that the map
stage reads as any other.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import pycolmap
from rich.progress import track
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from .errors import DgclocError
from .geometry import Camera, Rigid3d, camera_center
from .io.colmap import read_model
from .io.features import Features, read_features_many
from .options import COUNT, NON_NEGATIVE_INT, POSITIVE, bounded, check_fields

# The matcher that pairs database images for each detector (2D-2D, same as 2D-3D's), with its
# options pinned: mapping is offline, so LighterGlue runs all its layers whatever early
# stopping localization uses, and a change of a matcher's default cannot change the maps.
PAIR_MATCHER: dict[str, tuple[str, dict]] = {
    "xfeat": ("lighterglue", {"depth_confidence": -1.0}),
    "sift": ("sift-nn", {}),
}
# Changes when the same inputs would triangulate differently (2: track refinement, 3: the pair
# matcher's options pinned and recorded), so maps of learned keypoints are rebuilt, not reused.
RETRIANGULATION_VERSION = 3


@dataclass(frozen=True)
class TriangulationConfig:
    pairs_per_image: int = bounded(10, COUNT, "--pairs-per-image")  # most covisible partners
    max_epipolar_px: float = bounded(4.0, POSITIVE)
    max_reprojection_px: float = bounded(4.0, POSITIVE)
    min_angle_deg: float = bounded(1.5, POSITIVE)
    # rounds that drop the worst observation of each track over the bound, then re-triangulate
    refine_rounds: int = bounded(3, NON_NEGATIVE_INT, "--refine-rounds")

    def __post_init__(self) -> None:
        check_fields(self)


def retriangulation_settings(conf: TriangulationConfig = TriangulationConfig()) -> dict:
    """What a re-triangulated map depends on besides its inputs (recorded in its provenance)."""
    return {"version": RETRIANGULATION_VERSION, **asdict(conf),
            "pair_matchers": {d: [name, options] for d, (name, options) in PAIR_MATCHER.items()}}


def _skew(v: np.ndarray) -> np.ndarray:
    return np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])


def epipolar_distance(bearings_a: np.ndarray, bearings_b: np.ndarray, a_from_world: Rigid3d,
                      b_from_world: Rigid3d) -> np.ndarray:
    """Symmetric point-to-epipolar-line distance (normalised image units) of matches a ↔ b
    under the known poses."""
    b_from_a = b_from_world * a_from_world.inverse()
    essential = _skew(b_from_a.translation / max(np.linalg.norm(b_from_a.translation), 1e-12)) \
        @ b_from_a.rotation
    xa = np.hstack([bearings_a, np.ones((len(bearings_a), 1))])
    xb = np.hstack([bearings_b, np.ones((len(bearings_b), 1))])
    line_b = xa @ essential.T  # epipolar lines in b
    line_a = xb @ essential  # in a
    residual = np.abs(np.sum(xb * line_b, axis=1))
    return 0.5 * residual * (1 / np.maximum(np.linalg.norm(line_b[:, :2], axis=1), 1e-12)
                             + 1 / np.maximum(np.linalg.norm(line_a[:, :2], axis=1), 1e-12))


def triangulate_tracks(bearings: np.ndarray, track_id: np.ndarray, rotations: np.ndarray,
                       translations: np.ndarray, n_tracks: int) -> np.ndarray:
    """Linear multi-view triangulation of every track at once: for each observation (bearing
    (x, y), camera R, t) the DLT rows x·P₃ − P₁ and y·P₃ − P₂ are accumulated into the track's
    4×4 normal matrix, whose smallest eigenvector is the point. Returns (T, 3) world points."""
    projection = np.concatenate([rotations, translations[:, :, None]], axis=2)  # (O, 3, 4)
    rows = np.stack([bearings[:, :1] * projection[:, 2] - projection[:, 0],
                     bearings[:, 1:] * projection[:, 2] - projection[:, 1]], axis=1)
    rows /= np.maximum(np.linalg.norm(rows, axis=2, keepdims=True), 1e-12)
    normal = np.zeros((n_tracks, 4, 4))
    np.add.at(normal, track_id, np.einsum("ori,orj->oij", rows, rows))
    _, vectors = np.linalg.eigh(normal)
    homogeneous = vectors[:, :, 0]
    w = homogeneous[:, 3:]
    return homogeneous[:, :3] / np.where(np.abs(w) < 1e-12, 1e-12, w)


def pair_matches(matcher, fa: Features, fb: Features, bearings_a: np.ndarray,
                 bearings_b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Keypoint indices (i in a, j in b) matched by a 2D-3D matcher used 2D-2D: b's keypoints
    stand in for its points (point index = keypoint index). The bearings are each image's,
    computed once per image by the caller."""
    from .matchers.base import DatabaseView, QueryView

    query = QueryView("a", fa.keypoints, bearings_a, fa.colors, fa.descriptors, fa.image_size)
    db = DatabaseView("b", np.arange(len(fb)), bearings_b, fb.colors, fb.descriptors,
                      fb.keypoints, fb.image_size)
    m = matcher.match(query, [db])
    return m.keypoint_index, m.point_index


def retriangulate(rec: pycolmap.Reconstruction, feature_path: Path, detector: str,
                  pairs: Mapping[str, Sequence[str]], output: Path,
                  conf: TriangulationConfig = TriangulationConfig(),
                  progress: bool = True) -> Path:
    """Write ``output`` (a COLMAP model) triangulated on the keypoints of ``feature_path`` for
    the registered images ``pairs`` names, from ``rec``'s cameras and poses."""
    from . import matchers

    images = sorted((im for im in rec.images.values() if im.has_pose and im.name in pairs),
                    key=lambda im: im.name)
    names = [im.name for im in images]
    index = {n: i for i, n in enumerate(names)}
    cameras = [Camera.from_pycolmap(rec.cameras[im.camera_id]) for im in images]
    poses = [Rigid3d.from_pycolmap(im.cam_from_world()) for im in images]
    feats = read_features_many(feature_path, names)
    offsets = np.cumsum([0] + [len(feats[n]) for n in names])
    bearings = {n: cameras[index[n]].bearings(feats[n].keypoints) for n in names}
    name, options = PAIR_MATCHER[detector]
    matcher = matchers.create(name, **options)
    todo = sorted({tuple(sorted((a, b))) for a in names for b in pairs[a]
                   if b in index and b != a})
    edges = []
    for a, b in track(todo, description="triangulate: match", disable=not progress):
        ia, ib = index[a], index[b]
        i, j = pair_matches(matcher, feats[a], feats[b], bearings[a], bearings[b])
        if len(i) == 0:
            continue
        focal = max(cameras[ia].mean_focal, cameras[ib].mean_focal)
        dist = epipolar_distance(bearings[a][i], bearings[b][j], poses[ia], poses[ib])
        keep = dist * focal <= conf.max_epipolar_px
        edges.append(np.stack([offsets[ia] + i[keep], offsets[ib] + j[keep]], axis=1))
    if not edges or not sum(len(e) for e in edges):
        raise DgclocError("re-triangulation: no database image pair has matches that agree "
                          "with its poses", feature_path)
    edges = np.concatenate(edges)
    n_nodes = int(offsets[-1])
    graph = coo_matrix((np.ones(len(edges)), (edges[:, 0], edges[:, 1])), (n_nodes, n_nodes))
    _, component = connected_components(graph, directed=False)
    nodes = np.unique(edges)
    node_image = np.searchsorted(offsets, nodes, side="right") - 1
    comp = component[nodes]
    # Tracks: components with keypoints of ≥ 2 images and never two of one image.
    per_comp = np.bincount(comp, minlength=n_nodes)
    distinct = np.bincount(np.unique(np.stack([comp, node_image], 1), axis=0)[:, 0],
                           minlength=n_nodes)
    valid = (per_comp == distinct) & (per_comp >= 2)
    keep = valid[comp]
    nodes, node_image, comp = nodes[keep], node_image[keep], comp[keep]
    _, track_id = np.unique(comp, return_inverse=True)
    n_tracks = int(track_id.max()) + 1 if len(track_id) else 0
    if n_tracks == 0:
        raise DgclocError("re-triangulation: no consistent track", feature_path)
    kp = nodes - offsets[node_image]
    obs_bearings = gather([bearings[n] for n in names], node_image, kp)
    keypoints = [feats[n].keypoints for n in names]
    xyz, active, good = triangulate_and_filter(obs_bearings, track_id, node_image, kp,
                                               keypoints, cameras, poses, conf)
    if not good.any():
        raise DgclocError("re-triangulation: no track passed the reprojection and angle tests "
                          "(the database images' matches disagree with their poses, or the "
                          "views they link are too close together)", feature_path)
    keep = active & good[track_id]
    return _write_model(images, rec, feats, xyz, track_id[keep], node_image[keep], kp[keep],
                        output)


def triangulate_and_filter(bearings: np.ndarray, track_id: np.ndarray, node_image: np.ndarray,
                           kp: np.ndarray, keypoints: Sequence[np.ndarray],
                           cameras: Sequence[Camera], poses: Sequence[Rigid3d],
                           conf: TriangulationConfig
                           ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Triangulate the tracks; while an observation reprojects beyond the bound, drop the
    worst one of its track (as COLMAP filters tracks rather than losing them to one wrong
    match) and re-triangulate, ``refine_rounds`` times. Returns the (T, 3) points, the
    observations still used and the tracks that pass :func:`_good_tracks`."""
    n_tracks = int(track_id.max()) + 1
    rotations = np.stack([p.rotation for p in poses])[node_image]
    translations = np.stack([p.translation for p in poses])[node_image]
    active = np.ones(len(kp), bool)
    for round_ in range(conf.refine_rounds + 1):
        xyz = triangulate_tracks(bearings[active], track_id[active], rotations[active],
                                 translations[active], n_tracks)
        err = _reprojection_errors(xyz, track_id, node_image, kp, keypoints, cameras, poses)
        err[~active] = -np.inf
        bad_tracks = np.unique(track_id[err > conf.max_reprojection_px])
        if not len(bad_tracks) or round_ == conf.refine_rounds:
            break
        order = np.lexsort((-err, track_id))  # by track, worst observation first
        first = np.flatnonzero(np.r_[True, track_id[order][1:] != track_id[order][:-1]])
        worst = order[first]
        active[worst[np.isin(track_id[worst], bad_tracks)]] = False
    return xyz, active, _good_tracks(xyz, track_id, node_image, err, active, poses, conf)


def gather(per_image: Sequence[np.ndarray], node_image: np.ndarray, kp: np.ndarray
           ) -> np.ndarray:
    """Rows ``per_image[i][k]`` of the observations (image i, keypoint k), one gather per
    image."""
    out = np.zeros((len(kp), *per_image[0].shape[1:]), per_image[0].dtype)
    for i, rows in enumerate(per_image):
        mine = node_image == i
        out[mine] = rows[kp[mine]]
    return out


def covisible_pairs(rec: pycolmap.Reconstruction, names: Sequence[str], k: int
                    ) -> dict[str, list[str]]:
    """For each of ``names``, the ``k`` others sharing most of the model's 3D points."""
    index = {im.image_id: i for i, im in enumerate(rec.images.values()) if im.name in set(names)}
    ids = {i: rec.images[image_id].name for image_id, i in index.items()}
    rows, cols = [], []
    for pid, point in enumerate(rec.points3D.values()):
        for element in point.track.elements:
            if element.image_id in index:
                rows.append(index[element.image_id])
                cols.append(pid)
    incidence = coo_matrix((np.ones(len(rows)), (rows, cols)),
                           (len(rec.images), max(len(rec.points3D), 1))).tocsr()
    incidence.data[:] = 1.0  # an image observing a point twice counts once
    shared = (incidence @ incidence.T).toarray()
    np.fill_diagonal(shared, 0)
    pairs = {}
    for i, name in ids.items():
        order = np.lexsort((np.arange(len(shared)), -shared[i]))
        pairs[name] = [ids[j] for j in order[:k] if shared[i, j] > 0 and j in ids]
    return pairs


def retriangulate_model(rec: pycolmap.Reconstruction, feature_path: Path, detector: str,
                        exclude: Sequence[str], output: Path,
                        conf: TriangulationConfig = TriangulationConfig(),
                        progress: bool = True) -> pycolmap.Reconstruction:
    """The model re-triangulated on the features' keypoints, without the ``exclude`` images
    (held-out queries contribute neither matches nor points)."""

    names = sorted(im.name for im in rec.images.values()
                   if im.has_pose and im.name not in set(exclude))
    pairs = covisible_pairs(rec, names, conf.pairs_per_image)
    return read_model(retriangulate(rec, feature_path, detector, pairs, output, conf, progress))


def _reprojection_errors(xyz: np.ndarray, track_id: np.ndarray, node_image: np.ndarray,
                         kp: np.ndarray, keypoints: Sequence[np.ndarray],
                         cameras: Sequence[Camera], poses: Sequence[Rigid3d]) -> np.ndarray:
    """Pixel reprojection error of every observation (inf behind its camera)."""
    err = np.full(len(kp), np.inf)
    for i in range(len(keypoints)):
        mine = np.flatnonzero(node_image == i)
        points_cam = poses[i].transform(xyz[track_id[mine]])
        front = points_cam[:, 2] > 0
        if front.any():
            err[mine[front]] = np.linalg.norm(
                cameras[i].project(points_cam[front]) - keypoints[i][kp[mine[front]]], axis=1)
    return err


def _good_tracks(xyz: np.ndarray, track_id: np.ndarray, node_image: np.ndarray,
                 err: np.ndarray, active: np.ndarray, poses: Sequence[Rigid3d],
                 conf: TriangulationConfig) -> np.ndarray:
    """Tracks with two or more active observations, in front of each camera and within the
    reprojection bound in each, and with a triangulation angle of at least
    ``min_angle_deg``."""
    n_tracks = len(xyz)
    ok = np.isfinite(xyz).all(axis=1)
    ok &= np.bincount(track_id[active], minlength=n_tracks) >= 2
    failing = active & ~(err <= conf.max_reprojection_px)
    ok &= np.bincount(track_id[failing], minlength=n_tracks) == 0
    track_id, node_image = track_id[active], node_image[active]
    centres = np.stack([camera_center(p) for p in poses])
    # The largest angle between two rays of a track, from its extreme viewing directions:
    # the angle to the mean ray bounds it from below by half, so compare twice that.
    rays = xyz[track_id] - centres[node_image]
    rays /= np.maximum(np.linalg.norm(rays, axis=1, keepdims=True), 1e-12)
    mean = np.zeros((n_tracks, 3))
    np.add.at(mean, track_id, rays)
    mean /= np.maximum(np.linalg.norm(mean, axis=1, keepdims=True), 1e-12)
    spread = np.degrees(np.arccos(np.clip(np.sum(rays * mean[track_id], axis=1), -1, 1)))
    widest = np.zeros(n_tracks)
    np.maximum.at(widest, track_id, spread)
    return ok & (2 * widest >= conf.min_angle_deg)


def _write_model(images, rec: pycolmap.Reconstruction, feats: Mapping[str, Features],
                 xyz: np.ndarray, track_id: np.ndarray, node_image: np.ndarray, kp: np.ndarray,
                 output: Path) -> Path:
    """The model: the cameras and poses of ``rec``'s images, every keypoint as a 2D point
    (COLMAP's pixel convention), the tracks of the observations given as 3D points coloured
    by their keypoints."""
    model = pycolmap.Reconstruction()
    for im in images:
        camera = rec.cameras[im.camera_id]
        if not model.exists_camera(camera.camera_id):
            model.add_camera_with_trivial_rig(camera)
        keypoints = feats[im.name].keypoints.astype(np.float64) + 0.5  # COLMAP: pixel corner
        model.add_image_with_trivial_frame(
            pycolmap.Image(name=im.name, keypoints=keypoints, camera_id=im.camera_id,
                           image_id=im.image_id), im.cam_from_world())
    order = np.argsort(track_id, kind="stable")
    tid, img, k = track_id[order], node_image[order], kp[order]
    colors = gather([feats[im.name].colors.astype(np.float64) for im in images], img, k)
    color_sum = np.zeros((len(xyz), 3))
    np.add.at(color_sum, tid, colors)
    color = np.round(color_sum / np.maximum(np.bincount(tid, minlength=len(xyz)), 1)[:, None])
    image_ids = np.array([im.image_id for im in images])[img]
    starts = np.flatnonzero(np.r_[True, tid[1:] != tid[:-1]])
    ends = np.r_[starts[1:], len(tid)]
    for start, end in zip(starts, ends, strict=True):  # pycolmap takes one point at a time
        elements = [pycolmap.TrackElement(int(i), int(j))
                    for i, j in zip(image_ids[start:end], k[start:end], strict=True)]
        model.add_point3D(xyz[tid[start]], pycolmap.Track(elements),
                          color[tid[start]].astype(np.uint8))
    output = Path(output)
    output.mkdir(parents=True, exist_ok=True)
    model.write(output)
    return output
