"""Stage 2 — the descriptor-free map: 3D points with colour, and the db images that see them.

Read from a COLMAP model. Each database image's 3D points are tied to its *own* detected
keypoints (spec §1.2): the points it observes are projected with its pose and camera
(z > 0 kept) and matched to its keypoints by mutual nearest neighbour, without a distance
threshold, so every matcher sees the same points and a db image contributes at most as
many points as it has keypoints. No descriptor is stored.
"""

from __future__ import annotations

import functools
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np
import pycolmap
import scipy.sparse
from rich.progress import track
from scipy.spatial import cKDTree

from .errors import DgclocError
from .geometry import Camera, Rigid3d
from .io.atomic import atomic_path, check_output
from .io.colmap import read_model
from .io.features import features_provenance, read_features
from .io.h5 import open_h5
from .layout import MAP
from .options import POSITIVE, check_number
from .provenance import Provenance, file_digest, read_h5, require_input, write_h5

MAP_FORMAT = "dgcloc-map"
MAP_VERSION = 3


def _csr(lengths: np.ndarray) -> np.ndarray:
    return np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64)


@dataclass
class SceneMap:
    """Points (P), database images (I) and the image→point observations (O), as flat arrays.

    ``track_*`` is the COLMAP track restricted to the database images (for covisibility
    and leave-one-out); ``obs_*`` are the keypoint-aligned observations the matchers use.
    """

    point_ids: np.ndarray  # (P,) int64, COLMAP point3D ids
    xyz: np.ndarray  # (P, 3) float64, world frame
    rgb: np.ndarray  # (P, 3) uint8
    track_offsets: np.ndarray  # (P+1,) int64
    track_image: np.ndarray  # (T,) int64 index into images
    image_names: list[str]
    cameras: list[Camera]
    cam_from_world_q: np.ndarray  # (I, 4) wxyz
    cam_from_world_t: np.ndarray  # (I, 3)
    obs_offsets: np.ndarray  # (I+1,) int64
    obs_keypoint: np.ndarray  # (O,) int64 index into the image's keypoints
    obs_point: np.ndarray  # (O,) int64 index into points
    obs_align_error: np.ndarray  # (O,) float32 px between keypoint and projected point
    n_model_observations: int  # 2D observations in the source model (for the DB-map cost)
    provenance: Provenance | None = None  # what a saved map was built from (saved maps have one)
    detector: str = "sift"  # the keypoints the observations are tied to (features.DETECTORS)

    @property
    def num_points(self) -> int:
        return len(self.point_ids)

    @property
    def num_images(self) -> int:
        return len(self.image_names)

    @functools.cached_property
    def _name_to_index(self) -> dict[str, int]:
        return {n: i for i, n in enumerate(self.image_names)}

    def image_index(self, name: str) -> int:
        try:
            return self._name_to_index[name]
        except KeyError:
            raise DgclocError(f"image {name!r} is not a database image of the map") from None

    def image_indices(self, names: Iterable[str]) -> np.ndarray:
        """Indices of those ``names`` that are database images of the map (others skipped)."""
        return np.array([self._name_to_index[n] for n in names if n in self._name_to_index],
                        np.int64)

    def cam_from_world(self, index: int) -> Rigid3d:
        return Rigid3d.from_quat_wxyz(self.cam_from_world_q[index], self.cam_from_world_t[index])

    def observations(self, index: int) -> tuple[np.ndarray, np.ndarray]:
        """(keypoint indices, point indices) of database image ``index``."""
        lo, hi = self.obs_offsets[index], self.obs_offsets[index + 1]
        return self.obs_keypoint[lo:hi], self.obs_point[lo:hi]

    def incidence(self) -> scipy.sparse.csr_array:
        """(I, P) int64 image × point matrix: 1 where the point's track lists the image.

        Sparse, so it grows with the track entries: a dense one of an Aachen-sized map
        (thousands of images × 1.5 M points) would take tens of GB.
        """
        point_of_entry = np.repeat(np.arange(self.num_points), np.diff(self.track_offsets))
        incidence = scipy.sparse.csr_array(
            (np.ones(len(self.track_image), np.int64), (self.track_image, point_of_entry)),
            shape=(self.num_images, self.num_points))
        incidence.data[:] = 1  # an entry listed twice still counts once
        return incidence

    def covisibility(self) -> scipy.sparse.csr_array:
        """(I, I) int64 number of 3D points shared by each pair of database images.

        Sparse, with only the pairs sharing a point stored (none on the diagonal), each row's
        column indices sorted.
        """
        incidence = self.incidence()
        covis = (incidence @ incidence.T).tocoo()
        off_diagonal = covis.row != covis.col
        covis = scipy.sparse.csr_array(
            (covis.data[off_diagonal], (covis.row[off_diagonal], covis.col[off_diagonal])),
            shape=covis.shape)
        covis.sort_indices()
        return covis

    def without_images(self, names: Iterable[str], min_track_length: int = 2) -> SceneMap:
        """The map as if built without ``names``: their observations removed, and points
        seen by fewer than ``min_track_length`` remaining images dropped (leave-one-out)."""
        drop = np.zeros(self.num_images, bool)
        for name in names:
            drop[self.image_index(name)] = True
        keep_img = ~drop
        new_img_index = np.cumsum(keep_img) - 1

        lengths = np.diff(self.track_offsets)
        entry_point = np.repeat(np.arange(self.num_points), lengths)
        entry_keep = keep_img[self.track_image]
        remaining = np.bincount(entry_point[entry_keep], minlength=self.num_points)
        keep_pt = remaining >= min_track_length
        new_pt_index = np.cumsum(keep_pt) - 1

        entry_sel = entry_keep & keep_pt[entry_point]
        obs_img = np.repeat(np.arange(self.num_images), np.diff(self.obs_offsets))
        obs_sel = keep_img[obs_img] & keep_pt[self.obs_point]
        return SceneMap(
            point_ids=self.point_ids[keep_pt],
            xyz=self.xyz[keep_pt],
            rgb=self.rgb[keep_pt],
            track_offsets=_csr(remaining[keep_pt]),
            track_image=new_img_index[self.track_image[entry_sel]],
            image_names=[n for n, k in zip(self.image_names, keep_img, strict=True) if k],
            cameras=[c for c, k in zip(self.cameras, keep_img, strict=True) if k],
            cam_from_world_q=self.cam_from_world_q[keep_img],
            cam_from_world_t=self.cam_from_world_t[keep_img],
            obs_offsets=_csr(np.bincount(obs_img[obs_sel], minlength=self.num_images)[keep_img]),
            obs_keypoint=self.obs_keypoint[obs_sel],
            obs_point=new_pt_index[self.obs_point[obs_sel]],
            obs_align_error=self.obs_align_error[obs_sel],
            n_model_observations=int(entry_sel.sum()),
            detector=self.detector,
        )  # no provenance: this map is not the one that was saved

    def info(self, path: Path | None = None) -> dict[str, float]:
        """Counts and storage; a descriptor-based map would add one descriptor per observation
        of the source model (``features.DESCRIPTOR_BYTES``)."""
        from .features import DESCRIPTOR_BYTES

        stats = {
            "points": self.num_points,
            "database_images": self.num_images,
            "observations_aligned": len(self.obs_point),
            "model_observations": self.n_model_observations,
            "mean_points_per_image": float(np.mean(np.diff(self.obs_offsets)))
            if self.num_images
            else 0.0,
            "median_align_error_px": float(np.median(self.obs_align_error))
            if len(self.obs_align_error)
            else 0.0,
            "descriptor_bytes": DESCRIPTOR_BYTES[self.detector],
            "descriptor_map_mb": self.n_model_observations * DESCRIPTOR_BYTES[self.detector]
            / 2**20,
        }
        if path is not None:
            stats["file_mb"] = Path(path).stat().st_size / 2**20
        stats["points_xyz_rgb_mb"] = self.num_points * (3 * 4 + 3) / 2**20
        return stats

    def save(self, path: Path) -> None:
        """Write the map with its provenance (which every saved map must have)."""
        if self.provenance is None:
            raise ValueError("a map is saved with its provenance (set SceneMap.provenance)")
        with atomic_path(path) as tmp, h5py.File(tmp, "w") as fd:
            write_h5(fd, self.provenance)
            fd.attrs["format"] = MAP_FORMAT
            fd.attrs["version"] = MAP_VERSION
            fd.attrs["n_model_observations"] = self.n_model_observations
            fd.attrs["detector"] = self.detector
            pts = fd.create_group("points3D")
            pts["ids"] = self.point_ids
            pts["xyz"] = self.xyz
            pts["rgb"] = self.rgb
            pts["track_offsets"] = self.track_offsets
            pts["track_image"] = self.track_image
            img = fd.create_group("images")
            img["names"] = np.array(self.image_names, dtype=h5py.string_dtype())
            img["cameras"] = np.array(
                [" ".join(c.to_tokens()) for c in self.cameras],
                dtype=h5py.string_dtype(),
            )
            img["cam_from_world_qvec"] = self.cam_from_world_q
            img["cam_from_world_tvec"] = self.cam_from_world_t
            img["obs_offsets"] = self.obs_offsets
            img["obs_keypoint"] = self.obs_keypoint
            img["obs_point"] = self.obs_point
            img["obs_align_error"] = self.obs_align_error

    @classmethod
    def load(cls, path: Path) -> SceneMap:
        path = Path(path)
        with open_h5(path, "r") as fd:
            if fd.attrs.get("format") != MAP_FORMAT:
                raise DgclocError("not a dgcloc map file (run `dgcloc map`)", path)
            if fd.attrs.get("version") != MAP_VERSION:
                raise DgclocError(
                    f"map format version {fd.attrs.get('version')}, this dgcloc reads "
                    f"{MAP_VERSION}: rebuild it with `dgcloc map`", path)
            provenance = read_h5(fd, path, "map")
            try:
                pts, img = fd["points3D"], fd["images"]
                cameras = [Camera.from_tokens(line.split()) for line in img["cameras"].asstr()[()]]
                return cls(
                    point_ids=pts["ids"][()],
                    xyz=pts["xyz"][()],
                    rgb=pts["rgb"][()],
                    track_offsets=pts["track_offsets"][()],
                    track_image=pts["track_image"][()],
                    image_names=list(img["names"].asstr()[()]),
                    cameras=cameras,
                    cam_from_world_q=img["cam_from_world_qvec"][()],
                    cam_from_world_t=img["cam_from_world_tvec"][()],
                    obs_offsets=img["obs_offsets"][()],
                    obs_keypoint=img["obs_keypoint"][()],
                    obs_point=img["obs_point"][()],
                    obs_align_error=img["obs_align_error"][()],
                    n_model_observations=int(fd.attrs["n_model_observations"]),
                    provenance=provenance,
                    detector=str(fd.attrs.get("detector", "sift")),  # maps before XFeat: SIFT
                ).check_consistent(path)
            except (KeyError, ValueError) as err:
                raise DgclocError(f"corrupt map file ({err})", path) from None

    def check_consistent(self, path: Path) -> SceneMap:
        """Every array of a loaded map against the others: shapes, finite numbers, indices in
        range and offsets that partition their arrays, image names that stay under the image
        root. A map file edited by hand or cut short would otherwise give another pose, with
        no error."""
        from .io.text import check_image_name

        n, m = len(self.point_ids), len(self.image_names)

        def bad(why: str):
            raise DgclocError(f"corrupt map file ({why})", path)

        def offsets(name: str, values: np.ndarray, rows: int, total: int) -> None:
            if values.shape != (rows + 1,) or values[0] != 0 or values[-1] != total \
                    or np.any(np.diff(values) < 0):
                bad(f"{name} does not partition its {total} entries into {rows} rows")

        for name, array, shape in (("xyz", self.xyz, (n, 3)), ("rgb", self.rgb, (n, 3)),
                                   ("cam_from_world_qvec", self.cam_from_world_q, (m, 4)),
                                   ("cam_from_world_tvec", self.cam_from_world_t, (m, 3))):
            if array.shape != shape:
                bad(f"{name} has shape {array.shape}, expected {shape}")
        for name, array in (("xyz", self.xyz), ("cam_from_world_qvec", self.cam_from_world_q),
                            ("cam_from_world_tvec", self.cam_from_world_t),
                            ("obs_align_error", self.obs_align_error)):
            if not np.all(np.isfinite(array)):
                bad(f"{name} holds non-finite values")
        if np.any(np.linalg.norm(self.cam_from_world_q, axis=1) < 1e-9):
            bad("an image pose has a zero quaternion")
        if len(self.cameras) != m:
            bad(f"{len(self.cameras)} cameras for {m} images")
        offsets("track_offsets", self.track_offsets, n, len(self.track_image))
        offsets("obs_offsets", self.obs_offsets, m, len(self.obs_point))
        for name, index, size in (("track_image", self.track_image, m),
                                  ("obs_point", self.obs_point, n),
                                  ("obs_keypoint", self.obs_keypoint, np.iinfo(np.int64).max)):
            if len(index) and (index.min() < 0 or index.max() >= size):
                bad(f"{name} holds indices outside [0, {size})")
        if len(self.obs_keypoint) != len(self.obs_point) or \
                len(self.obs_align_error) != len(self.obs_point):
            bad("the observation arrays differ in length")
        for name in self.image_names:
            check_image_name(name, path)
        return self


def load_inputs(feature_path: Path, map_path: Path | SceneMap) -> tuple[Provenance, SceneMap]:
    """The features file's provenance and the map, refused unless made from that file."""
    smap = map_path if isinstance(map_path, SceneMap) else SceneMap.load(map_path)
    if smap.provenance is None:
        raise DgclocError("the map has no provenance record (build it with `dgcloc map`)")
    features = features_provenance(feature_path)
    where = map_path if not isinstance(map_path, SceneMap) else Path(MAP)
    require_input(smap.provenance, where, "features", features, Path(feature_path))
    return features, smap


def mutual_nearest_neighbours(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Index pairs (i, j) where a[i] and b[j] are each other's nearest neighbour."""
    if len(a) == 0 or len(b) == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    _, a_to_b = cKDTree(b).query(a)
    _, b_to_a = cKDTree(a).query(b)
    i = np.flatnonzero(b_to_a[a_to_b] == np.arange(len(a)))
    return i.astype(np.int64), a_to_b[i].astype(np.int64)


def align_to_keypoints(
    keypoints: np.ndarray, camera: Camera, cam_from_world: Rigid3d, xyz: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Tie an image's 3D points to its own keypoints (spec §1.2): project them with its camera
    and pose (z > 0 kept), mutual nearest neighbour without threshold.

    Returns keypoint indices, point indices (into ``xyz``) and their distance in pixels.
    """
    points_cam = cam_from_world.transform(xyz)
    valid = np.flatnonzero(points_cam[:, 2] > 0)
    projected = camera.project(points_cam[valid])
    keypoints = np.asarray(keypoints, np.float64)
    kp_idx, j = mutual_nearest_neighbours(keypoints, projected)
    error = np.linalg.norm(keypoints[kp_idx] - projected[j], axis=1)
    return kp_idx, valid[j], error


def build_map(
    rec: pycolmap.Reconstruction,
    feature_path: Path,
    exclude: Iterable[str] = (),
    progress: bool = True,
    max_align_px: float | None = None,
) -> SceneMap:
    """Build the descriptor-free map from a model and the db images' extracted keypoints.

    ``exclude`` removes images (e.g. held-out queries) before anything is built.
    ``max_align_px`` drops keypoint-point pairs further apart than this; the reference
    uses no threshold (None), so a point may be tied to a keypoint a few pixels away when
    the model was built from other features.
    """
    exclude = set(exclude)
    images = sorted((im for im in rec.images.values() if im.has_pose), key=lambda im: im.name)
    unknown = exclude - {im.name for im in images}
    if unknown:
        raise DgclocError(f"cannot exclude {sorted(unknown)}: not registered in the model")
    if len(exclude) == len(images):
        raise DgclocError("no registered database image left in the model")
    image_index = {im.image_id: i for i, im in enumerate(images)}
    point_ids = np.array(sorted(rec.points3D.keys()), dtype=np.int64)
    point_index = {pid: i for i, pid in enumerate(point_ids)}

    track_lengths, track_image = [], []
    for pid in point_ids:
        imgs = sorted({image_index[e.image_id] for e in rec.points3D[pid].track.elements
                       if e.image_id in image_index})
        track_lengths.append(len(imgs))
        track_image.extend(imgs)

    xyz = np.array([rec.points3D[p].xyz for p in point_ids], dtype=np.float64)
    rgb = np.array([rec.points3D[p].color for p in point_ids], dtype=np.uint8)

    cameras, qvecs, tvecs, obs_counts, obs_kp, obs_pt, obs_err = [], [], [], [], [], [], []
    for im in track(images, description="map", disable=not progress):
        camera = Camera.from_pycolmap(rec.cameras[im.camera_id])
        cam_from_world = Rigid3d.from_pycolmap(im.cam_from_world())
        observed = np.array(
            sorted({point_index[p.point3D_id] for p in im.points2D if p.has_point3D()}),
            dtype=np.int64,
        )
        if im.name in exclude:  # removed below; its keypoints are not needed
            observed = observed[:0]
            keypoints = np.zeros((0, 2), np.float32)
        else:
            keypoints = read_features(feature_path, im.name, with_descriptors=False).keypoints
        kp_idx, obs_idx, error = align_to_keypoints(
            keypoints, camera, cam_from_world, xyz[observed])
        if max_align_px is not None:
            close = error <= max_align_px
            kp_idx, obs_idx, error = kp_idx[close], obs_idx[close], error[close]
        cameras.append(camera)
        qvecs.append(cam_from_world.quat_wxyz)
        tvecs.append(cam_from_world.translation)
        obs_counts.append(len(kp_idx))
        obs_kp.append(kp_idx)
        obs_pt.append(observed[obs_idx])
        obs_err.append(error.astype(np.float32))

    scene_map = SceneMap(
        point_ids=point_ids,
        xyz=xyz,
        rgb=rgb,
        track_offsets=_csr(np.array(track_lengths)),
        track_image=np.array(track_image, dtype=np.int64),
        image_names=[im.name for im in images],
        cameras=cameras,
        cam_from_world_q=np.array(qvecs),
        cam_from_world_t=np.array(tvecs),
        obs_offsets=_csr(np.array(obs_counts)),
        obs_keypoint=np.concatenate(obs_kp),
        obs_point=np.concatenate(obs_pt),
        obs_align_error=np.concatenate(obs_err),
        n_model_observations=int(sum(track_lengths)),
    )
    if exclude:
        # As if the model had been built without them: points need two remaining views.
        return scene_map.without_images(exclude, min_track_length=2)
    return scene_map


def map_of_model(rec: pycolmap.Reconstruction, feature_path: Path, exclude: Iterable[str],
                 work_dir: Path, progress: bool = True,
                 max_align_px: float | None = None) -> SceneMap:
    """The map of a model on these features. SIFT keypoints are tied to the model's own points
    (COLMAP's SIFT); for other keypoints (XFeat) the model is first re-triangulated on them
    (:mod:`dgcloc.retriangulate`, written to ``work_dir/model-<detector>``), since only a
    fifth of its observations would find a keypoint to tie to."""
    from .features import detector_of

    detector = detector_of(features_provenance(feature_path).settings)
    if detector == "sift":
        return build_map(rec, feature_path, exclude, progress, max_align_px)
    from .retriangulate import retriangulate_model

    retriangulated = retriangulate_model(rec, feature_path, detector, sorted(set(exclude)),
                                         Path(work_dir) / f"model-{detector}", progress=progress)
    scene_map = build_map(retriangulated, feature_path, (), progress, max_align_px)
    scene_map.detector = detector
    return scene_map


def model_digest(model_dir: Path) -> str:
    """Content digest of a COLMAP model's files (cameras, images, points3D; binary or text)."""
    model_dir = Path(model_dir)
    files = [model_dir / f"{stem}.{ext}" for stem in ("cameras", "images", "points3D")
             for ext in ("bin", "txt") if (model_dir / f"{stem}.{ext}").is_file()]
    return file_digest(*files)


def map_settings(model_dir: Path, exclude: Iterable[str] = (),
                 max_align_px: float | None = None) -> dict:
    """What a map built from a COLMAP model depends on, besides its features file."""
    return {"model": model_digest(model_dir), "holdout": sorted(set(exclude)),
            "max_align_px": max_align_px, "map_version": MAP_VERSION}


def main(
    model_dir: Path,
    feature_path: Path,
    map_path: Path,
    exclude: Iterable[str] = (),
    progress: bool = True,
    max_align_px: float | None = None,
) -> SceneMap:
    """Build and save the map of a COLMAP model; ``exclude`` = held-out images."""
    check_output(map_path, [feature_path])
    exclude = sorted(set(exclude))
    if max_align_px is not None:
        check_number("--max-align-px", max_align_px, POSITIVE)
    rec = read_model(model_dir)
    features = features_provenance(feature_path)
    scene_map = map_of_model(rec, feature_path, exclude, Path(map_path).parent, progress,
                             max_align_px)
    check_not_empty(scene_map, model_dir, exclude)
    scene_map.provenance = map_provenance(map_settings(model_dir, exclude, max_align_px),
                                          features)
    scene_map.save(map_path)
    return scene_map


def map_provenance(settings: dict, features: Provenance) -> Provenance:
    """A map's provenance: what it is built from and, on learned keypoints, how the model is
    re-triangulated on them (so a change there rebuilds the map; SIFT maps keep theirs)."""
    from .features import detector_of

    settings = dict(settings)
    if detector_of(features.settings) != "sift":
        from .retriangulate import retriangulation_settings

        settings["retriangulation"] = retriangulation_settings()
    return Provenance.create("map", settings, {"features": features.fingerprint})


def check_not_empty(scene_map: SceneMap, model_dir: Path, exclude: Iterable[str]) -> None:
    """A map without points would localize nothing: refuse it instead of saving it."""
    if scene_map.num_points == 0 or len(scene_map.obs_point) == 0:
        held = f" after holding out {len(list(exclude))} image(s)" if exclude else ""
        raise DgclocError(f"the map would have no 3D points tied to keypoints{held}; "
                          "nothing was written", model_dir)
