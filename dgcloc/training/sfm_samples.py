"""Training samples from an SfM model: query keypoints against a covisible db image's points.

As DGC-GNN builds them from MegaDepth (spec §1.2, §1.6, §3.3, §5.1):

* pairs: db images whose covisibility overlap with the query lies in [0.35, 1]. Overlap is
  D2-Net's MegaDepth ``overlap_matrix``: ``overlap[q, d]`` = (3D points seen by both) /
  (3D points seen by q), so it is asymmetric. Queries need ``min_partners`` of them; up to
  ``max_partners`` are kept in a random order and the first ``db_per_query`` become samples
  (top-1 in the reference; :class:`~dgcloc.training.pair_selection.PairSelection`);
* query side: fresh SIFT (≤ 1024, :func:`dgcloc.features.extract_sift`) on the query image;
* db side: the SfM points observed by the db image, projected with its own camera and pose
  and tied to its own fresh SIFT keypoints by mutual nearest neighbour, without threshold;
  bearings in the db frame, colours from the SfM points;
* learned keypoints (``SfmSampleConfig.extract`` with ``detector="xfeat"``) on both sides: the
  model is first re-triangulated on them (:func:`retriangulated_scene`, as the localization
  maps of learned keypoints are), so the db points sit on the db image's own keypoints;
* GT: reprojection with the query pose (:func:`ground_truth_pairs`).

Sources: any COLMAP model plus its image folder (:meth:`SfmScene.from_colmap`), or
MegaDepth's D2-Net layout (:meth:`SfmScene.from_megadepth`).
"""

from __future__ import annotations

import zipfile
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import pycolmap
import scipy.sparse

from ..errors import DgclocError
from ..features import ExtractConfig, extract_features, read_image_rgb
from ..geometry import Camera, Rigid3d
from ..io.colmap import read_model
from ..io.features import Features
from ..io.safe_load import first_line
from ..scene_map import align_to_keypoints
from .pair_selection import PairSelection
from .samples import (
    MatchingSample,
    bearings_in_frame,
    config_record,
    ground_truth_pairs,
    maybe_control_outliers,
)

TRAIN_EXTRACT = ExtractConfig(max_keypoints=1024, keep_descriptors=False)


@dataclass
class SfmView:
    """One registered image: where it is, its camera and pose, the 3D points it observes."""

    name: str
    path: Path
    camera: Camera | None  # None: PINHOLE from ``intrinsics`` once the image size is known
    cam_from_world: Rigid3d
    point_ids: np.ndarray  # (P,) int64, sorted unique
    intrinsics: np.ndarray | None = None  # 3x3 K (MegaDepth), COLMAP pixel convention


@dataclass
class SfmScene:
    """Registered views, the 3D points (ids sorted) and the views' overlap matrix."""

    name: str
    views: list[SfmView]
    point_ids: np.ndarray  # (P,) int64 sorted
    xyz: np.ndarray  # (P, 3) float64
    rgb: np.ndarray  # (P, 3) uint8
    overlap: np.ndarray  # (V, V) float, overlap[q, d], -1 where unknown
    origin: str = ""  # where it was read from (recorded in caches)

    def point_index(self, ids: np.ndarray) -> np.ndarray:
        """Row of each point id; ids not in the scene raise (corrupt input)."""
        idx = np.searchsorted(self.point_ids, ids)
        idx = np.clip(idx, 0, max(len(self.point_ids) - 1, 0))
        if len(ids) and (len(self.point_ids) == 0 or (self.point_ids[idx] != ids).any()):
            raise DgclocError(f"scene {self.name}: a view observes a 3D point id not in points3D")
        return idx

    @classmethod
    def from_colmap(cls, model_dir: Path, image_dir: Path, name: str | None = None,
                    exclude: Sequence[str] = ()) -> SfmScene:
        """A COLMAP model (binary or text) and the folder its image names are relative to.

        Images named in ``exclude`` (held-out queries) are left out as views: no sample uses
        their pixels, poses or observations.
        """
        model_dir, image_dir = Path(model_dir), Path(image_dir)
        if not image_dir.is_dir():
            raise DgclocError("image folder not found", image_dir)
        rec = read_model(model_dir)
        excluded = set(exclude)
        registered = {im.name for im in rec.images.values() if im.has_pose}
        unknown = sorted(excluded - registered)
        if unknown:
            raise DgclocError(f"held-out image {unknown[0]!r} is not registered in the model",
                              model_dir)
        views = []
        for im in sorted((im for im in rec.images.values()
                          if im.has_pose and im.name not in excluded), key=lambda i: i.name):
            ids = np.unique(np.array(
                [p.point3D_id for p in im.points2D if p.has_point3D()], dtype=np.int64))
            views.append(SfmView(
                name=im.name,
                path=image_dir / im.name,
                camera=Camera.from_pycolmap(rec.cameras[im.camera_id]),
                cam_from_world=Rigid3d.from_pycolmap(im.cam_from_world()),
                point_ids=ids,
            ))
        point_ids, xyz, rgb = model_points(rec)
        return cls(
            name=name or (image_dir.parent.name if image_dir.name == "images" else image_dir.name),
            views=views, point_ids=point_ids, xyz=xyz, rgb=rgb,
            overlap=covisibility_overlap([v.point_ids for v in views]),
            origin=f"{model_dir.resolve().as_posix()} {image_dir.resolve().as_posix()}"
                   + (f" without {','.join(sorted(excluded))}" if excluded else ""),
        )

    @classmethod
    def from_megadepth(cls, root: Path, scene: str, trust_pickle: bool = False) -> SfmScene:
        """MegaDepth as D2-Net preprocessed it (spec §5.1).

        ``root/scene_info/<scene>.npz`` (``image_paths``, ``intrinsics``, ``poses`` 4x4
        world→camera, ``points3D_id_to_2D``, ``overlap_matrix``), images at
        ``root/<image_path>`` (or with the ``Undistorted_SfM/`` prefix stripped), points at
        ``root/Undistorted_SfM/<scene>/sparse/`` or ``root/<scene>/sparse/`` (the COLMAP model
        the scene info was made from, read with pycolmap).
        The npz holds pickled Python objects (dicts, arrays), which can run code when loaded:
        it is refused unless ``trust_pickle`` (``--trust-pickle``) says it comes from a
        trusted source (docs/trust.md).
        """
        root = Path(root)
        info_path = root / "scene_info" / f"{scene}.npz"
        info = _load_scene_info(info_path, trust_pickle)
        sparse = next((d for d in (root / "Undistorted_SfM" / scene / "sparse",
                                   root / scene / "sparse") if d.is_dir()), None)
        if sparse is None:
            raise DgclocError(f"no sparse/ COLMAP model for scene {scene}", root)
        point_ids, xyz, rgb = model_points(read_model(sparse))
        overlap_full = np.asarray(info["overlap_matrix"], np.float64)
        keep, views = [], []
        for i, rel in enumerate(info["image_paths"]):
            if rel is None or info["intrinsics"][i] is None or info["poses"][i] is None:
                continue
            rel = str(rel)
            path = root / rel
            if not path.is_file() and rel.startswith("Undistorted_SfM/"):
                path = root / rel[len("Undistorted_SfM/"):]
            pose = info["poses"][i]
            obs = info["points3D_id_to_2D"][i]
            views.append(SfmView(
                name=rel.removeprefix("Undistorted_SfM/"),
                path=path,
                camera=None,
                cam_from_world=Rigid3d.from_matrix(pose, snap=False),
                point_ids=np.unique(np.fromiter((int(k) for k in obs), np.int64, len(obs))),
                intrinsics=np.asarray(info["intrinsics"][i], np.float64),
            ))
            keep.append(i)
        if overlap_full.shape != (len(info["image_paths"]),) * 2:
            raise DgclocError("overlap_matrix does not match image_paths", info_path)
        sc = cls(scene, views, point_ids, xyz, rgb, overlap_full[np.ix_(keep, keep)],
                 origin=info_path.resolve().as_posix())
        for v in views:  # fail early on ids missing from the model
            if len(v.point_ids) and not np.isin(v.point_ids, point_ids).all():
                raise DgclocError(f"{v.name} observes 3D points missing from {sparse}",
                                  info_path)
        return sc


def _load_scene_info(path: Path, trust_pickle: bool = False) -> dict:
    """The npz's arrays; object arrays are unpickled only with ``trust_pickle``."""
    if not path.is_file():
        raise DgclocError("MegaDepth scene info not found", path)
    if not zipfile.is_zipfile(path):  # np.load would unpickle a plain pickle file
        raise DgclocError("not an .npz file", path)
    try:
        with np.load(path, allow_pickle=trust_pickle) as npz:
            info = {k: npz[k] for k in npz.files}
    except ValueError as err:
        if not trust_pickle and "allow_pickle" in str(err):
            raise DgclocError(
                "scene info holds pickled Python objects, which can run code when loaded; "
                "pass --trust-pickle (trust_pickle=True) only for files from a trusted source "
                "(D2-Net's MegaDepth preprocessing)", path) from None
        raise DgclocError(f"cannot read scene info ({first_line(err)})", path) from None
    except Exception as err:  # truncated, or (trusted) pickles this Python cannot rebuild
        raise DgclocError(f"cannot read scene info ({first_line(err)})", path) from None
    missing = {"image_paths", "intrinsics", "poses", "points3D_id_to_2D", "overlap_matrix"}
    missing -= set(info)
    if missing:
        raise DgclocError(f"scene info lacks {sorted(missing)}", path)
    return info


def model_points(rec: pycolmap.Reconstruction) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(ids, xyz, rgb) of a reconstruction's 3D points, ids sorted.

    Filled straight from pycolmap's point map with ``np.fromiter``: on a 1M-point model this
    keeps no Python object per point (+75 MiB, 1.8 s, against +460 MiB for lists of arrays).
    """
    points, n = rec.points3D, rec.num_points3D()
    ids = np.fromiter(points.keys(), np.int64, n)
    xyz = np.fromiter((p.xyz for p in points.values()), np.dtype((np.float64, 3)), n)
    rgb = np.fromiter((p.color for p in points.values()), np.dtype((np.uint8, 3)), n)
    order = np.argsort(ids)
    return ids[order], xyz[order].reshape(-1, 3), rgb[order].reshape(-1, 3)


def covisibility_overlap(point_ids: list[np.ndarray]) -> np.ndarray:
    """D2-Net MegaDepth overlap: ``ov[q, d]`` = |P_q ∩ P_d| / |P_q|; diagonal -1."""
    lengths = np.array([len(p) for p in point_ids])
    all_ids = np.concatenate(point_ids) if point_ids else np.zeros(0, np.int64)
    _, cols = np.unique(all_ids, return_inverse=True)
    rows = np.repeat(np.arange(len(point_ids)), lengths)
    inc = scipy.sparse.csr_matrix(
        (np.ones(len(rows), np.float32), (rows, cols.ravel())),
        shape=(len(point_ids), int(cols.max()) + 1 if len(cols) else 0))
    shared = np.asarray((inc @ inc.T).todense(), np.float64)
    overlap = shared / np.maximum(lengths, 1)[:, None]
    np.fill_diagonal(overlap, -1.0)
    return overlap


def align_points(
    keypoints: np.ndarray, camera: Camera, cam_from_world: Rigid3d, xyz: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """(keypoint, point) index pairs tying a db image's points to its keypoints (spec §1.2),
    exactly as the localization map does (:func:`dgcloc.scene_map.align_to_keypoints`)."""
    kp_idx, pt_idx, _ = align_to_keypoints(keypoints, camera, cam_from_world, xyz)
    return kp_idx, pt_idx


@dataclass(frozen=True)
class SfmSampleConfig(PairSelection):
    """Pair selection and sample construction; defaults follow the reference."""

    gt_threshold: float = 0.001
    min_points3d: int = 10  # fewer db points: the sample is empty (spec §1.4)
    outlier_rate: tuple[float, float] | None = None  # e.g. (0.5, 0.5) for training (§1.7)
    npts: tuple[int, int] = (100, 1024)
    extract: ExtractConfig = field(default_factory=lambda: TRAIN_EXTRACT)


class SfmSource:
    """The (query, db) pairs of one or more SfM scenes as a finite, indexable sample source."""

    def __init__(self, scenes: list[SfmScene], config: SfmSampleConfig | None = None):
        self.scenes = list(scenes)
        self.config = config or SfmSampleConfig()
        c = self.config
        self.pairs: list[tuple[int, int, int]] = [
            (s, q, d) for s, scene in enumerate(self.scenes) for q, d in c.select(scene.overlap)
        ]
        self._features: dict[tuple[int, int], tuple[Features, Camera]] = {}

    def __len__(self) -> int:
        return len(self.pairs)

    def describe(self) -> dict:
        """What the samples depend on (stored in caches to refuse mixing sources)."""
        return {"kind": "sfm", "scenes": [[s.name, s.origin] for s in self.scenes],
                "config": config_record(self.config)}

    def view_features(self, scene_index: int, view_index: int) -> tuple[Features, Camera]:
        """Keypoints and colours of a view (computed once), and its camera."""
        key = (scene_index, view_index)
        if key not in self._features:
            view = self.scenes[scene_index].views[view_index]
            image = read_image_rgb(view.path)
            h, w = image.shape[:2]
            camera = view.camera
            if camera is None:
                k = view.intrinsics
                camera = Camera("PINHOLE", w, h, (k[0, 0], k[1, 1], k[0, 2], k[1, 2]))
            if (camera.width, camera.height) != (w, h):
                raise DgclocError(
                    f"image is {w}x{h} but its camera is {camera.width}x{camera.height}",
                    view.path)
            self._features[key] = (extract_features(image, self.config.extract), camera)
        return self._features[key]

    def sample(self, index: int, seed: int = 0) -> MatchingSample | None:
        """Pair ``index`` as a sample; None if the db image ties fewer than ``min_points3d``
        points or outlier control (drawn with ``item_rng(seed, index)``) drops it."""
        s, q, d = self.pairs[index]
        scene = self.scenes[s]
        qview, dview = scene.views[q], scene.views[d]
        qfeat, qcam = self.view_features(s, q)
        dfeat, dcam = self.view_features(s, d)
        rows = scene.point_index(dview.point_ids)
        _, pt = align_points(dfeat.keypoints, dcam, dview.cam_from_world, scene.xyz[rows])
        rows = np.sort(rows[pt])  # point-id order, as the reference stores pts3d
        if len(rows) < self.config.min_points3d:
            return None
        xyz = scene.xyz[rows]
        bearings3d, _ = bearings_in_frame(dview.cam_from_world, xyz)
        sample = MatchingSample(
            name=f"{scene.name}:{qview.name}:{dview.name}",
            keypoints2d=qfeat.keypoints,
            bearings2d=qcam.bearings(qfeat.keypoints),
            colors2d=qfeat.colors,
            bearings3d=bearings3d,
            colors3d=scene.rgb[rows],
            xyz3d=xyz,
            gt_pairs=ground_truth_pairs(
                qfeat.keypoints, qcam, qview.cam_from_world, xyz, self.config.gt_threshold),
            query_cam_from_world=qview.cam_from_world,
            db_cam_from_world=dview.cam_from_world,
            query_camera=qcam,
        )
        c = self.config
        return maybe_control_outliers(sample, c.outlier_rate, c.npts, seed, index)


def colmap_scene_from_images(image_dir: Path, work_dir: Path, seed: int = 0,
                             extract: ExtractConfig = TRAIN_EXTRACT) -> SfmScene:
    """Reconstruct a folder of photos with pycolmap (dgcloc.sfm) and load it as a scene (on
    learned keypoints: re-triangulated on them)."""
    from ..sfm import reconstruct

    image_dir = Path(image_dir)
    model_dir = reconstruct(image_dir, Path(work_dir), seed=seed)
    return scene_for(model_dir, image_dir, Path(work_dir), extract)


def scene_for(model_dir: Path, image_dir: Path, work_dir: Path,
              extract: ExtractConfig = TRAIN_EXTRACT) -> SfmScene:
    """The scene of a COLMAP model for samples on ``extract``'s keypoints."""
    if extract.detector == "sift":
        return SfmScene.from_colmap(model_dir, image_dir)
    return retriangulated_scene(model_dir, image_dir, work_dir, extract)


def retriangulated_scene(model_dir: Path, image_dir: Path, work_dir: Path,
                         extract: ExtractConfig) -> SfmScene:
    """A COLMAP model re-triangulated, poses fixed, on learned keypoints of its registered
    images (``work_dir/features-<detector>.h5``, ``work_dir/model-<detector>``): its points
    then sit on the keypoints the samples are built from. Both are reused when present."""
    from .. import features as extract_stage
    from ..retriangulate import retriangulate_model

    image_dir, work_dir = Path(image_dir), Path(work_dir)
    detector = extract.detector
    rec = read_model(model_dir)
    names = sorted(im.name for im in rec.images.values() if im.has_pose)
    feature_path = work_dir / f"features-{detector}.h5"
    # descriptors for the 2D-2D matching; the keypoints are those the samples extract again
    extract_stage.main(image_dir, feature_path, names, replace(extract, keep_descriptors=True),
                       progress=False)
    output = work_dir / f"model-{detector}"
    if not (output / "points3D.bin").is_file():
        retriangulate_model(rec, feature_path, detector, [], output, progress=False)
    return SfmScene.from_colmap(output, image_dir,
                                name=image_dir.parent.name if image_dir.name == "images"
                                else image_dir.name)
