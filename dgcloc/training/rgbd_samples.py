"""Training samples from RGB-D frames (7-Scenes, ScanNet): 3D points from depth, not SfM.

As GoMatch/DGC-GNN prepare 7-Scenes (spec §5.2) and the paper describes ScanNet (§5.5):
every db frame's SIFT keypoints are back-projected with its depth and GT pose, so each frame
owns fresh 3D points that sit exactly on its keypoints (no alignment step, no shared tracks).

The frames, poses, depth maps, calibration, pixel convention and back-projection are those
of the benchmark's depth route (:mod:`dgcloc.datasets.rgbd`, read by
:func:`dgcloc.datasets.sevenscenes.scene_frames`), so a db keypoint gets the same 3D point
here as in a 7Scenes depth map: colour → depth pixel by K_d·K_c⁻¹, depth at the truncated
pixel, 0 / 65535 / > 10 m invalid, ``X_c = d · K_c⁻¹[u, v, 1]``; 3D colour = the db colour
image at the keypoint. 7-Scenes colour camera: f = 525, principal point (310, 234) in the
keypoint convention as GoMatch's preprocessing hard-codes it, i.e. COLMAP PINHOLE
``525 525 310.5 234.5``; kapture's sensors and hloc use the image centre
(:data:`~dgcloc.datasets.rgbd.CENTRED_7SCENES`).

Pairs: frames whose depth overlap lies in [min, max] (:func:`depth_overlap`: the fraction of
a's depth samples that land inside b's depth image with a depth consistent with b's own depth
map — a frustum test with occlusion), picked as for MegaDepth
(:class:`~dgcloc.training.pair_selection.PairSelection`). Optional pose pre-filtering (centre
distance, viewing angle) keeps large sequences cheap. No gravity alignment: it rotates the
world frame only, which changes no bearing and no GT pair.
"""

from __future__ import annotations

import re
from dataclasses import asdict, dataclass, field
from pathlib import Path

import cv2
import numpy as np

from ..datasets.rgbd import (
    RGBDCalibration,
    RGBDFrame,
    backproject,
    backproject_keypoints,
    depth_in_metres,
    lookup,
    project,
    read_depth,
    read_pose,
)
from ..errors import DgclocError
from ..features import ExtractConfig, extract_sift, read_image_rgb
from ..io.features import Features
from .pair_selection import PairSelection
from .samples import (
    MatchingSample,
    bearings_in_frame,
    config_record,
    ground_truth_pairs,
    maybe_control_outliers,
)
from .sfm_samples import TRAIN_EXTRACT


def frame_depth(frame: RGBDFrame) -> np.ndarray:
    """The frame's depth map in metres, 0 where invalid (its calibration's rules)."""
    return depth_in_metres(read_depth(frame.depth_path, frame.calibration), frame.calibration)


def _intrinsics(path: Path) -> tuple[tuple[float, float], tuple[float, float]]:
    """(fx, fy), (cx, cy) of a ScanNet 3×3 / 4×4 intrinsic matrix."""
    try:
        k = np.loadtxt(path, dtype=np.float64)
    except (OSError, ValueError) as err:
        raise DgclocError(f"cannot read intrinsics ({err})", path) from None
    if k.shape not in ((3, 3), (4, 4)):
        raise DgclocError(f"intrinsics must be 3x3 or 4x4, got {k.shape}", path)
    return (k[0, 0], k[1, 1]), (k[0, 2], k[1, 2])


def read_scannet(scene_dir: Path, stride: int = 1) -> list[RGBDFrame]:
    """Frames of a ScanNet scene as the SensReader exports it: ``color/<i>.jpg``,
    ``depth/<i>.png`` (mm), ``pose/<i>.txt`` (camera→world), ``intrinsic/intrinsic_{color,
    depth}.txt`` (keypoint convention, :mod:`dgcloc.datasets.rgbd`). Frames with non-finite
    poses (ScanNet's -inf) are skipped; every ``stride``-th frame is kept."""
    scene_dir = Path(scene_dir)
    poses = sorted((scene_dir / "pose").glob("*.txt"),
                   key=lambda p: (int(re.sub(r"\D", "", p.stem) or 0), p.stem))
    if not poses:
        raise DgclocError("no pose/*.txt (not a ScanNet export)", scene_dir)
    height, width = read_image_rgb(scene_dir / "color" / f"{poses[0].stem}.jpg").shape[:2]
    depth0 = cv2.imread(str(scene_dir / "depth" / f"{poses[0].stem}.png"), cv2.IMREAD_UNCHANGED)
    if depth0 is None:
        raise DgclocError("cannot read depth map", scene_dir / "depth" / f"{poses[0].stem}.png")
    depth_height, depth_width = depth0.shape[:2]
    intr = scene_dir / "intrinsic"
    color_focal, color_pp = _intrinsics(intr / "intrinsic_color.txt")
    depth_focal, depth_pp = _intrinsics(intr / "intrinsic_depth.txt")
    calibration = RGBDCalibration(color_focal, color_pp, depth_focal, depth_pp, width, height,
                                  depth_width, depth_height)
    frames = []
    for path in poses[::stride]:
        pose = read_pose(path)
        if pose is None:
            continue
        name = f"{scene_dir.name}/color/{path.stem}.jpg"
        frames.append(RGBDFrame(name, scene_dir / "color" / f"{path.stem}.jpg",
                                scene_dir / "depth" / f"{path.stem}.png", pose, calibration,
                                scene_dir.name))
    return frames


def _depth_samples(frame: RGBDFrame, depth: np.ndarray, stride: int) -> np.ndarray:
    """World points of a regular grid of valid depth pixels (their centres)."""
    calib = frame.calibration
    v, u = np.mgrid[stride // 2: calib.depth_height: stride, stride // 2: calib.depth_width:
                    stride]
    d = depth[v, u].ravel()
    keep = d > 0
    pixels = np.stack([u.ravel(), v.ravel()], axis=1)[keep]
    return frame.cam_from_world.inverse().transform(backproject(pixels, d[keep], calib.k_depth))


def depth_overlap(
    frames: list[RGBDFrame],
    candidates: np.ndarray,
    stride: int = 16,
    lookup_stride: int = 4,
    tolerance: float = 0.1,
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
        depth = frame_depth(f)
        samples.append(_depth_samples(f, depth, stride))
        coarse.append(depth[h::lookup_stride, h::lookup_stride])
    for a in range(n):
        if not len(samples[a]):
            continue
        for b in np.flatnonzero(candidates[a]):
            pts = frames[b].cam_from_world.transform(samples[a])
            pts = pts[pts[:, 2] > 1e-6]
            # The coarse map's cell (r, c) covers depth pixels [s·r, s·(r+1)) × [s·c, s·(c+1)).
            db, inside = lookup(coarse[b], project(pts, frames[b].calibration.k_depth)
                                / lookup_stride)
            z = pts[:, 2]
            seen = inside & (db > 0) & (np.abs(z - db) < tolerance * db)
            overlap[a, b] = seen.sum() / len(samples[a])
    return overlap


def pose_candidates(
    frames: list[RGBDFrame], max_distance: float | None, max_angle_deg: float | None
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
class RgbdSampleConfig(PairSelection):
    """Pair selection (any one partner suffices) and sample construction for RGB-D frames;
    depth validity comes from each frame's calibration."""

    min_partners: int = 1
    max_distance: float | None = None  # m, pose pre-filter before the depth overlap
    max_angle_deg: float | None = None
    overlap_stride: int = 16
    gt_threshold: float = 0.001
    min_points3d: int = 10
    outlier_rate: tuple[float, float] | None = None
    npts: tuple[int, int] = (100, 1024)
    extract: ExtractConfig = field(default_factory=lambda: TRAIN_EXTRACT)


class RgbdSource:
    """(query, db) frame pairs of RGB-D scenes as an indexable sample source; frames pair
    only within their scene."""

    def __init__(self, frames: list[RGBDFrame], config: RgbdSampleConfig | None = None,
                 pairs: list[tuple[int, int]] | None = None, name: str = "rgbd"):
        self.frames = list(frames)
        self.config = c = config or RgbdSampleConfig()
        self.name = name
        self._features: dict[int, Features] = {}
        if pairs is None:
            cand = pose_candidates(self.frames, c.max_distance, c.max_angle_deg)
            self.overlap = depth_overlap(self.frames, cand, c.overlap_stride)
            pairs = c.select(self.overlap)
        self.pairs = list(pairs)

    @classmethod
    def from_pairs_file(cls, frames: list[RGBDFrame], path: Path,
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
        folders = sorted({f.color_path.parent.resolve().as_posix() for f in self.frames})
        calibrations = [asdict(c) for c in dict.fromkeys(f.calibration for f in self.frames)]
        return {"kind": "rgbd", "name": self.name, "frames": len(self.frames),
                "folders": folders, "pairs": len(self.pairs), "config": config_record(self.config),
                "calibrations": calibrations}

    def features(self, i: int) -> Features:
        if i not in self._features:
            frame = self.frames[i]
            image = read_image_rgb(frame.color_path)
            calib = frame.calibration
            if image.shape[:2] != (calib.height, calib.width):
                raise DgclocError(f"image is {image.shape[1]}x{image.shape[0]}, its camera "
                                  f"{calib.width}x{calib.height}", frame.color_path)
            self._features[i] = extract_sift(image, self.config.extract)
        return self._features[i]

    def back_project(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        """(keypoint indices with valid depth, their world points) of frame ``i``."""
        frame = self.frames[i]
        depth = read_depth(frame.depth_path, frame.calibration)  # not kept: sequences are long
        points = backproject_keypoints(self.features(i).keypoints, depth,
                                       frame.cam_from_world.inverse(), frame.calibration)
        return points.keypoint_index, points.xyz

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
        camera = qf.calibration.color_camera()
        sample = MatchingSample(
            name=f"{qf.scene or self.name}:{qf.name}:{df.name}",
            keypoints2d=qfeat.keypoints,
            bearings2d=camera.bearings(qfeat.keypoints),
            colors2d=qfeat.colors,
            bearings3d=bearings3d,
            colors3d=self.features(d).colors[kp],
            xyz3d=xyz,
            gt_pairs=ground_truth_pairs(qfeat.keypoints, camera, qf.cam_from_world, xyz,
                                        self.config.gt_threshold),
            query_cam_from_world=qf.cam_from_world,
            db_cam_from_world=df.cam_from_world,
            query_camera=camera,
        )
        c = self.config
        return maybe_control_outliers(sample, c.outlier_rate, c.npts, seed, index)
