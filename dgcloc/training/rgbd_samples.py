"""Training samples from RGB-D frames (7-Scenes, ScanNet): 3D points from depth, not SfM.

As GoMatch/DGC-GNN prepare 7-Scenes (spec §5.2) and the paper describes ScanNet (§5.5):
every db frame's SIFT keypoints are back-projected with its depth and GT pose, so each frame
owns fresh 3D points that sit exactly on its keypoints (no alignment step, no shared tracks).

* Colour pixel → depth pixel by the homography Kd·Kc⁻¹ (both cameras assumed to share the
  centre; exact for ScanNet's registered depth, an approximation for 7-Scenes). The depth is
  read at the *nearest* depth pixel (the reference truncates), mm → m.
* Invalid depth: 0 and 65535 (7-Scenes' "no reading"; the reference keeps it as 65.5 m), and
  anything beyond ``max_depth`` (10 m).
* Back-projection ``X_c = d · Kc⁻¹[u, v, 1]``, which is the same point as ``d · Kd⁻¹[u_d, v_d, 1]``
  with the homography, so reprojecting with Kc returns the keypoint exactly. 3D colour = the
  db colour image at the keypoint.
* Pairs: frames whose depth overlap lies in [min, max] (:func:`depth_overlap`: the fraction
  of a's depth samples that land inside b's image with a depth consistent with b's own
  depth map — a frustum test with occlusion), picked as for MegaDepth (:func:`select_pairs`).
  Optional pose pre-filtering (centre distance, viewing angle) keeps large sequences cheap.
* 7-Scenes colour camera: PINHOLE 640×480, f = 525, principal point (310, 234) as GoMatch's
  preprocessing hard-codes it (spec §5.2); kapture's sensors and hloc use (320, 240), see
  :data:`HLOC_7SCENES_COLOR`. Depth camera f = 585, (320, 240). Poses are camera→world 4×4
  and are inverted. No gravity alignment: it rotates the world frame only, which changes no
  bearing and no GT pair.
"""

from __future__ import annotations

import re
from dataclasses import asdict, dataclass, field
from pathlib import Path

import cv2
import numpy as np

from ..errors import DgclocError
from ..features import ExtractConfig, extract_sift, read_image_rgb
from ..geometry import Camera, Rigid3d
from ..io.features import Features
from .samples import MatchingSample, bearings_in_frame, ground_truth_pairs, maybe_control_outliers
from .sfm_samples import TRAIN_EXTRACT, select_pairs

SEVEN_SCENES_COLOR = Camera("PINHOLE", 640, 480, (525.0, 525.0, 310.0, 234.0))
HLOC_7SCENES_COLOR = Camera("PINHOLE", 640, 480, (525.0, 525.0, 320.0, 240.0))
SEVEN_SCENES_DEPTH = Camera("PINHOLE", 640, 480, (585.0, 585.0, 320.0, 240.0))
INVALID_DEPTH = (0, 65535)


@dataclass(frozen=True)
class RgbdFrame:
    """A colour image with its depth map, GT pose and the two cameras."""

    name: str
    color_path: Path
    depth_path: Path
    cam_from_world: Rigid3d
    color_camera: Camera
    depth_camera: Camera
    depth_scale: float = 0.001  # stored unit → metres
    scene: str = ""  # frames of different scenes share no world frame and never pair


def read_depth(frame: RgbdFrame, max_depth: float = 10.0) -> np.ndarray:
    """Depth in metres (float32), 0 where invalid (0, 65535 or beyond ``max_depth``)."""
    raw = cv2.imread(str(frame.depth_path), cv2.IMREAD_UNCHANGED)
    if raw is None or raw.ndim != 2 or raw.dtype != np.uint16:
        raise DgclocError("cannot read depth map (need a 16-bit single-channel PNG)",
                          frame.depth_path)
    cam = frame.depth_camera
    if raw.shape != (cam.height, cam.width):
        raise DgclocError(f"depth map is {raw.shape[1]}x{raw.shape[0]}, its camera "
                          f"{cam.width}x{cam.height}", frame.depth_path)
    depth = raw.astype(np.float32) * np.float32(frame.depth_scale)
    depth[np.isin(raw, INVALID_DEPTH) | (depth > max_depth)] = 0.0
    return depth


def _pose_matrix(path: Path) -> np.ndarray:
    """A 4×4 camera→world text matrix (may hold ScanNet's -inf for invalid frames)."""
    try:
        m = np.loadtxt(path, dtype=np.float64)
    except (OSError, ValueError) as err:
        raise DgclocError(f"cannot parse pose ({err})", path) from None
    if m.shape != (4, 4):
        raise DgclocError(f"pose must be a 4x4 matrix, got shape {m.shape}", path)
    return m


def _finite_pose(path: Path) -> np.ndarray:
    m = _pose_matrix(path)
    if not np.isfinite(m).all():
        raise DgclocError("pose is not finite", path)
    return m


def _cam_from_world(m: np.ndarray) -> Rigid3d:
    """Invert a camera→world matrix; its rotation is first projected onto SO(3) (7-Scenes'
    are orthonormal only to ~1e-4, and Rᵀ must be the inverse)."""
    u, _, vt = np.linalg.svd(m[:3, :3])
    rot = u @ np.diag([1.0, 1.0, np.linalg.det(u @ vt)]) @ vt
    return Rigid3d(rot, m[:3, 3]).inverse()


def read_7scenes(
    root: Path,
    sequences: list[str] | None = None,
    color_camera: Camera = SEVEN_SCENES_COLOR,
    depth_camera: Camera = SEVEN_SCENES_DEPTH,
) -> list[RgbdFrame]:
    """Frames of one 7-Scenes scene: ``<root>/seq-XX/frame-XXXXXX.{color.png|jpg, depth.png,
    pose.txt}``; names are ``seq-XX/frame-XXXXXX.color.<ext>`` as in hloc's pair files."""
    root = Path(root)
    if not root.is_dir():
        raise DgclocError("7-Scenes scene folder not found", root)
    frames = []
    for pose in sorted(root.glob("seq-*/frame-*.pose.txt")):
        if sequences is not None and pose.parent.name not in sequences:
            continue
        stem = pose.name[: -len(".pose.txt")]
        color = next((c for c in (pose.with_name(f"{stem}.color.{e}") for e in ("png", "jpg"))
                      if c.is_file()), None)
        if color is None:
            raise DgclocError("no colour image beside this pose", pose)
        frames.append(RgbdFrame(
            name=color.relative_to(root).as_posix(), color_path=color,
            depth_path=pose.with_name(f"{stem}.depth.png"),
            cam_from_world=_cam_from_world(_finite_pose(pose)),
            color_camera=color_camera, depth_camera=depth_camera, scene=root.name))
    if not frames:
        raise DgclocError("no seq-*/frame-*.pose.txt frames here", root)
    return frames


def _intrinsic_camera(path: Path, width: int, height: int) -> Camera:
    try:
        k = np.loadtxt(path, dtype=np.float64)
    except (OSError, ValueError) as err:
        raise DgclocError(f"cannot read intrinsics ({err})", path) from None
    if k.shape not in ((3, 3), (4, 4)):
        raise DgclocError(f"intrinsics must be 3x3 or 4x4, got {k.shape}", path)
    return Camera("PINHOLE", width, height, (k[0, 0], k[1, 1], k[0, 2], k[1, 2]))


def read_scannet(scene_dir: Path, stride: int = 1) -> list[RgbdFrame]:
    """Frames of a ScanNet scene as the SensReader exports it: ``color/<i>.jpg``,
    ``depth/<i>.png`` (mm), ``pose/<i>.txt`` (camera→world), ``intrinsic/intrinsic_{color,
    depth}.txt``. Frames with non-finite poses (ScanNet's -inf) are skipped; every
    ``stride``-th frame is kept."""
    scene_dir = Path(scene_dir)
    poses = sorted((scene_dir / "pose").glob("*.txt"),
                   key=lambda p: (int(re.sub(r"\D", "", p.stem) or 0), p.stem))
    if not poses:
        raise DgclocError("no pose/*.txt (not a ScanNet export)", scene_dir)
    first = read_image_rgb(scene_dir / "color" / f"{poses[0].stem}.jpg")
    depth0 = cv2.imread(str(scene_dir / "depth" / f"{poses[0].stem}.png"), cv2.IMREAD_UNCHANGED)
    if depth0 is None:
        raise DgclocError("cannot read depth map", scene_dir / "depth" / f"{poses[0].stem}.png")
    intr = scene_dir / "intrinsic"
    color_cam = _intrinsic_camera(intr / "intrinsic_color.txt", first.shape[1], first.shape[0])
    depth_cam = _intrinsic_camera(intr / "intrinsic_depth.txt", depth0.shape[1], depth0.shape[0])
    frames = []
    for pose in poses[::stride]:
        m = _pose_matrix(pose)
        if not np.isfinite(m).all():
            continue
        frames.append(RgbdFrame(
            name=f"{scene_dir.name}/color/{pose.stem}.jpg",
            color_path=scene_dir / "color" / f"{pose.stem}.jpg",
            depth_path=scene_dir / "depth" / f"{pose.stem}.png",
            cam_from_world=_cam_from_world(m), color_camera=color_cam, depth_camera=depth_cam,
            scene=scene_dir.name))
    return frames


def _depth_samples(frame: RgbdFrame, depth: np.ndarray, stride: int) -> np.ndarray:
    """World points of a regular grid of valid depth pixels."""
    cam = frame.depth_camera
    v, u = np.mgrid[stride // 2: cam.height: stride, stride // 2: cam.width: stride]
    d = depth[v, u].ravel()
    keep = d > 0
    pix = np.stack([u.ravel(), v.ravel()], axis=1)[keep].astype(np.float64)
    rays = np.c_[cam.bearings(pix), np.ones(keep.sum())]
    return frame.cam_from_world.inverse().transform(rays * d[keep, None])


def depth_overlap(
    frames: list[RgbdFrame],
    candidates: np.ndarray,
    stride: int = 16,
    lookup_stride: int = 4,
    tolerance: float = 0.1,
    max_depth: float = 10.0,
) -> np.ndarray:
    """``ov[a, b]`` = fraction of a's depth samples (every ``stride``-th pixel) seen by b:
    projected inside b's depth image, in front, with |z − depth_b| < ``tolerance``·depth_b
    (an occlusion test against b's depth map, read every ``lookup_stride``-th pixel so long
    sequences fit in memory). Only ``candidates`` (F, F) pairs are evaluated; others get -1.
    """
    n = len(frames)
    overlap = np.full((n, n), -1.0)
    samples, coarse = [], []
    h = lookup_stride // 2
    for f in frames:
        depth = read_depth(f, max_depth)
        samples.append(_depth_samples(f, depth, stride))
        coarse.append(depth[h::lookup_stride, h::lookup_stride])
    for a in range(n):
        if not len(samples[a]):
            continue
        for b in np.flatnonzero(candidates[a]):
            cam = frames[b].depth_camera
            pts = frames[b].cam_from_world.transform(samples[a])
            pts = pts[pts[:, 2] > 1e-6]
            pix = np.rint(cam.project(pts)).astype(np.int64)
            inside = (pix[:, 0] >= 0) & (pix[:, 0] < cam.width) & (pix[:, 1] >= 0) & (
                pix[:, 1] < cam.height)
            cb = coarse[b]
            rows = np.minimum(pix[inside, 1] // lookup_stride, cb.shape[0] - 1)
            cols = np.minimum(pix[inside, 0] // lookup_stride, cb.shape[1] - 1)
            db = cb[rows, cols]
            z = pts[inside, 2]
            seen = (db > 0) & (np.abs(z - db) < tolerance * db)
            overlap[a, b] = seen.sum() / len(samples[a])
    return overlap


def pose_candidates(
    frames: list[RgbdFrame], max_distance: float | None, max_angle_deg: float | None
) -> np.ndarray:
    """(F, F) bool: pairs of the same scene whose camera centres and optical axes are
    close enough (no limit where None)."""
    scene = np.array([f.scene for f in frames])
    ok = scene[:, None] == scene[None]
    centers = np.array([f.cam_from_world.origin_of_source for f in frames])
    axes = np.array([f.cam_from_world.rotation[2] for f in frames])  # viewing direction
    if max_distance is not None:
        ok &= np.linalg.norm(centers[:, None] - centers[None], axis=2) <= max_distance
    if max_angle_deg is not None:
        ok &= axes @ axes.T >= np.cos(np.radians(max_angle_deg))
    np.fill_diagonal(ok, False)
    return ok


@dataclass(frozen=True)
class RgbdSampleConfig:
    """Pair selection and sample construction for RGB-D frames."""

    min_overlap: float = 0.35
    max_overlap: float = 1.0
    min_partners: int = 1
    max_partners: int = 10
    db_per_query: int = 1
    max_queries: int = 500
    pair_seed: int = 0
    max_distance: float | None = None  # m, pose pre-filter before the depth overlap
    max_angle_deg: float | None = None
    overlap_stride: int = 16
    max_depth: float = 10.0
    gt_threshold: float = 0.001
    min_points3d: int = 10
    outlier_rate: tuple[float, float] | None = None
    npts: tuple[int, int] = (100, 1024)
    extract: ExtractConfig = field(default_factory=lambda: TRAIN_EXTRACT)


class RgbdSource:
    """(query, db) frame pairs of RGB-D scenes as an indexable sample source; frames pair
    only within their scene."""

    def __init__(self, frames: list[RgbdFrame], config: RgbdSampleConfig | None = None,
                 pairs: list[tuple[int, int]] | None = None, name: str = "rgbd"):
        self.frames = list(frames)
        self.config = c = config or RgbdSampleConfig()
        self.name = name
        self._features: dict[int, Features] = {}
        if pairs is None:
            cand = pose_candidates(self.frames, c.max_distance, c.max_angle_deg)
            self.overlap = depth_overlap(self.frames, cand, c.overlap_stride,
                                         max_depth=c.max_depth)
            pairs = select_pairs(self.overlap, c.min_overlap, c.max_overlap, c.min_partners,
                                 c.max_partners, c.db_per_query, c.max_queries, c.pair_seed)
        self.pairs = list(pairs)

    @classmethod
    def from_pairs_file(cls, frames: list[RgbdFrame], path: Path,
                        config: RgbdSampleConfig | None = None) -> RgbdSource:
        """Pairs from a retrieval file, ``query db`` per line (e.g. DenseVLAD top-10)."""
        path = Path(path)
        index = {f.name: i for i, f in enumerate(frames)}
        pairs = []
        for lineno, line in enumerate(path.read_text().splitlines(), 1):
            parts = line.split()
            if not parts:
                continue
            if len(parts) != 2 or parts[0] not in index or parts[1] not in index:
                raise DgclocError(f"line {lineno}: expected two known frame names", path)
            pairs.append((index[parts[0]], index[parts[1]]))
        return cls(frames, config, pairs, name=path.stem)

    def __len__(self) -> int:
        return len(self.pairs)

    def describe(self) -> dict:
        config = asdict(self.config)
        config["extract"] = asdict(self.config.extract)
        folders = sorted({f.color_path.parent.resolve().as_posix() for f in self.frames})
        return {"kind": "rgbd", "name": self.name, "frames": len(self.frames),
                "folders": folders, "pairs": len(self.pairs), "config": config}

    def features(self, i: int) -> Features:
        if i not in self._features:
            frame = self.frames[i]
            image = read_image_rgb(frame.color_path)
            cam = frame.color_camera
            if image.shape[:2] != (cam.height, cam.width):
                raise DgclocError(f"image is {image.shape[1]}x{image.shape[0]}, its camera "
                                  f"{cam.width}x{cam.height}", frame.color_path)
            self._features[i] = extract_sift(image, self.config.extract)
        return self._features[i]

    def back_project(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        """(keypoint indices with valid depth, their world points) of frame ``i``."""
        frame, keypoints = self.frames[i], self.features(i).keypoints
        bearings = frame.color_camera.bearings(keypoints)
        rays = np.c_[bearings, np.ones(len(bearings))]
        pix = np.rint(frame.depth_camera.project(rays)).astype(np.int64).reshape(-1, 2)
        cam = frame.depth_camera
        inside = np.flatnonzero((pix[:, 0] >= 0) & (pix[:, 0] < cam.width) & (pix[:, 1] >= 0)
                                & (pix[:, 1] < cam.height))
        depth = read_depth(frame, self.config.max_depth)  # not kept: sequences are long
        d = depth[pix[inside, 1], pix[inside, 0]].astype(np.float64)
        keep = inside[d > 0]
        points_cam = rays[keep] * d[d > 0, None]
        return keep, frame.cam_from_world.inverse().transform(points_cam)

    def sample(self, index: int, seed: int = 0) -> MatchingSample | None:
        """Pair ``index``; None with too few valid-depth db points or when outlier control
        (``item_rng(seed, index)``) drops it."""
        q, d = self.pairs[index]
        qf, df = self.frames[q], self.frames[d]
        qfeat = self.features(q)
        kp, xyz = self.back_project(d)
        if len(kp) < self.config.min_points3d:
            return None
        bearings3d, _ = bearings_in_frame(df.cam_from_world, xyz)
        sample = MatchingSample(
            name=f"{qf.scene or self.name}:{qf.name}:{df.name}",
            keypoints2d=qfeat.keypoints,
            bearings2d=qf.color_camera.bearings(qfeat.keypoints),
            colors2d=qfeat.colors,
            bearings3d=bearings3d,
            colors3d=self.features(d).colors[kp],
            xyz3d=xyz,
            gt_pairs=ground_truth_pairs(qfeat.keypoints, qf.color_camera, qf.cam_from_world, xyz,
                                        self.config.gt_threshold),
            query_cam_from_world=qf.cam_from_world,
            db_cam_from_world=df.cam_from_world,
            query_camera=qf.color_camera,
        )
        c = self.config
        return maybe_control_outliers(sample, c.outlier_rate, c.npts, seed, index)
