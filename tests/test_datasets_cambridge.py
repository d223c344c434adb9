"""Cambridge adapter, the 1024 px → full-resolution rescaling and the NVM importer."""

import shutil

import cv2
import numpy as np
import pytest
from builders import write_nvm
from conftest import shared_path
from test_datasets import grid_model, stairs_frames, stairs_root

from dgcloc.datasets import cambridge, check, prepare_scene, write_generic_scene
from dgcloc.datasets.model_arrays import ModelArrays, scale_camera
from dgcloc.datasets.nvm import nvm_to_model, read_nvm
from dgcloc.errors import DgclocError
from dgcloc.geometry import Camera
from dgcloc.io.text import read_query_list

SEQUENCES = {"seq-02": "seq1", "seq-03": "seq2", "seq-01": "seq3", "seq-04": "seq4"}
CAM_1024 = Camera("SIMPLE_RADIAL", 1024, 768, (840.0, 512.0, 384.0, 0.02))
CAM_FULL = Camera("SIMPLE_RADIAL", 1280, 960, (1050.0, 640.0, 480.0, 0.02))


@pytest.fixture(scope="module")
def cambridge_root(tmp_path_factory):
    """Real stairs photos in the exact Cambridge + Sattler layout: full-size images
    (1280×960 here), a 1024-px model_train, empty_all (text, no points3D.txt), list_query,
    PoseNet txt files with 3 header lines, NetVLAD pairs and a full-size reconstruction.nvm."""
    src = stairs_root()
    root = tmp_path_factory.mktemp("cambridge")
    scene = root / "ShopFacade"
    names, frames = [], []
    for seq_src, seq in SEQUENCES.items():
        (scene / seq).mkdir(parents=True)
        for i in range(3):
            name = f"{seq}/frame{i + 1:05d}.png"
            image = cv2.imread(str(src / seq_src / f"frame-{i:06d}.color.jpg"))
            cv2.imwrite(str(scene / name), cv2.resize(image, (1280, 960)))
            _, depth, pose = stairs_frames(src, [f"{seq_src}/frame-{i:06d}.color.jpg"])[0]
            names.append(name)
            frames.append((name, depth, pose))
    full = grid_model(frames, CAM_1024)
    test = [n for n in names if n.startswith(("seq3", "seq4"))]
    train = [n for n in names if n not in test]
    sattler = root / cambridge.SATTLER_DIR / "ShopFacade"
    full.without_images(test).write(sattler / "model_train")
    empty = ModelArrays(**{**full.__dict__, "point_ids": np.zeros(0, np.int64),
                           "xyz": np.zeros((0, 3)), "rgb": np.zeros((0, 3), np.uint8),
                           "error": np.zeros(0), "kp_offsets": np.zeros(len(names) + 1, int),
                           "kp_xy": np.zeros((0, 2)), "kp_point": np.zeros(0, np.int64)})
    (sattler / "empty_all").mkdir()
    for fname, text in empty.to_text().items():
        if fname != "points3D.txt":
            (sattler / "empty_all" / fname).write_text(text)
    (sattler / "list_query.txt").write_text("\n".join(test) + "\n")
    poses = full.poses()
    for fname, subset in (("dataset_train.txt", train), ("dataset_test.txt", test)):
        lines = ["Visual Landmark Dataset V1", "ImageFile, Camera Position [X Y Z W P Q R]", ""]
        lines += [" ".join([n, *(f"{v:.17g}" for v in (*poses[n].origin_of_source,
                                                        *poses[n].quat_wxyz))]) for n in subset]
        (scene / fname).write_text("\n".join(lines) + "\n")
    (scene / cambridge.PAIRS_NAME).write_text(
        "\n".join(f"{q} {d}" for q in test for d in train[:4]))
    write_nvm(scene / "reconstruction.nvm", [full.rescaled({1: (1280, 960)})])
    return root, full, train, test


def test_cambridge_route_rescales_model_queries_and_observations(cambridge_root, tmp_path):
    root, full, train, test = cambridge_root
    inputs = prepare_scene("cambridge", "shop", root, tmp_path)
    assert inputs.name == "ShopFacade" and inputs.images == root / "ShopFacade"
    assert inputs.sfm == tmp_path / "model_train_fullres"
    model = ModelArrays.read(inputs.sfm)
    train_1024 = full.without_images(test)
    assert model.image_names == train == inputs.db_names
    assert list(model.cameras.values()) == [CAM_FULL]  # f, cx, cy × 1.25; k unchanged
    np.testing.assert_allclose(model.kp_xy, train_1024.kp_xy * 1.25)
    np.testing.assert_array_equal(model.point_ids, train_1024.point_ids)
    np.testing.assert_allclose(model.xyz, train_1024.xyz)
    assert np.nanmax(model.reprojection_errors()) < 1e-6  # rescaled 2D = projection at full size
    assert inputs.queries == {n: CAM_FULL for n in test}
    poses = full.poses()
    for name in test:
        np.testing.assert_allclose(inputs.gt[name].rotation, poses[name].rotation, atol=1e-12)
        np.testing.assert_allclose(inputs.gt[name].translation, poses[name].translation,
                                   atol=1e-9)
    assert inputs.pairs == {q: train[:4] for q in test}
    assert inputs.protocol.pnp == "hloc" and "empty_all" in inputs.protocol.gt
    generic = write_generic_scene(inputs, tmp_path / "generic")
    assert read_query_list(generic.queries) == inputs.queries
    assert "--pairs" in generic.command

    given = prepare_scene("cambridge", "ShopFacade", root, tmp_path / "given",
                          size=(1280, 960), pairs_path=None)
    assert given.queries == inputs.queries and given.pairs is None


def test_posenet_ground_truth_reader(cambridge_root, tmp_path):
    root, _, _, test = cambridge_root
    sattler = prepare_scene("cambridge", "ShopFacade", root, tmp_path / "a")
    posenet = prepare_scene("cambridge", "ShopFacade", root, tmp_path / "b", gt="posenet")
    for name in test:
        np.testing.assert_allclose(posenet.gt[name].rotation, sattler.gt[name].rotation,
                                   atol=1e-12)
        np.testing.assert_allclose(posenet.gt[name].translation, sattler.gt[name].translation,
                                   atol=1e-9)
    bad = tmp_path / "dataset_test.txt"
    bad.write_text("h1\nh2\nh3\nseq1/frame00001.png 1 2 3 1 0 0\n")
    with pytest.raises(DgclocError, match="line 4: expected 'ImageFile X Y Z W P Q R'"):
        cambridge.read_posenet_poses(bad)
    bad.write_text("h1\nh2\n")
    with pytest.raises(DgclocError, match="3 header lines"):
        cambridge.read_posenet_poses(bad)
    bad.write_text("h1\nh2\nh3\nseq1/frame00001.png 1 2 3 0 0 0 0\n")
    with pytest.raises(DgclocError, match="line 4: invalid pose"):
        cambridge.read_posenet_poses(bad)
    bad.write_text("h1\nh2\nh3\nseq1/frame00001.png 1 2 3 1 0 0 0\n")
    pose = cambridge.read_posenet_poses(bad)["seq1/frame00001.png"]
    np.testing.assert_allclose(pose.translation, [-1, -2, -3])


def test_reconstruction_nvm_round_trip_and_as_reference(cambridge_root, tmp_path):
    root, full, train, test = cambridge_root
    scene = root / "ShopFacade"
    (nvm,) = read_nvm(scene / "reconstruction.nvm")
    np.testing.assert_allclose(nvm.radial, -0.02)
    model = nvm_to_model(nvm, image_dir=scene)  # sizes from the image headers
    assert set(model.cameras.values()) == {CAM_FULL}
    assert np.nanmax(model.reprojection_errors()) < 1e-6
    reference = full.rescaled({1: (1280, 960)})
    np.testing.assert_allclose(model.kp_xy, reference.kp_xy, atol=1e-9)
    for name, pose in reference.poses().items():
        np.testing.assert_allclose(model.poses()[name].rotation, pose.rotation, atol=1e-12)
    out = nvm_to_model(nvm, image_sizes={n: (1280, 960) for n in nvm.names}).write(
        tmp_path / "nvm_model")
    assert ModelArrays.read(out).image_names == full.image_names
    inputs = prepare_scene("cambridge", "ShopFacade", root, tmp_path, reference="nvm")
    assert inputs.db_names == train
    assert any("reconstruction.nvm" in note for note in inputs.notes)
    # NVM names with another extension resolve to the images on disk.
    text = (scene / "reconstruction.nvm").read_text().replace(".png", ".jpg")
    (tmp_path / "jpg.nvm").write_text(text)
    assert nvm_to_model(read_nvm(tmp_path / "jpg.nvm")[0], image_dir=scene).image_names == \
        full.image_names


def test_aachen_nvm_matches_its_bundler_twin():
    sample = shared_path("data", "real", "aachen_kapture_sample")
    models = read_nvm(sample / "3D-models" / "aachen_cvpr2018_db.nvm")
    assert len(models) == 1
    (nvm,) = models
    assert nvm.names == ["db/1045.jpg", "db/4446.jpg", "db/1135.jpg"]
    assert len(nvm.xyz) == 5 and len(nvm.obs_point) == 27
    np.testing.assert_array_equal(nvm.rgb[0], [64, 57, 51])
    parts = read_nvm(sample / "3D-models" / "aachen_two_parts.nvm")
    assert [(len(m.names), len(m.xyz)) for m in parts] == [(2, 3), (1, 2)]

    model = nvm_to_model(nvm, image_dir=sample / "images_upright")
    sizes = [(c.width, c.height) for c in model.cameras.values()]
    assert sizes == [(1600, 1067), (1200, 1600), (1600, 1067)]
    assert model.cameras[1].params == (1084.59, 800.0, 533.5, -0.0810989)

    # The Bundler file holds the same cameras in a y/z-flipped world (R_b = D R D,
    # t_b = D t) and the same measurements with y pointing up.
    bundler = (sample / "3D-models" / "aachen_cvpr2018_db.out").read_text().split("\n")[2:]
    flip = np.diag([1.0, -1.0, -1.0])
    for i in range(3):
        block = np.array(" ".join(bundler[5 * i:5 * i + 5]).split(), dtype=float)
        assert block[0] == pytest.approx(nvm.focal[i])
        pose = model.cam_from_world(i)
        np.testing.assert_allclose(flip @ pose.rotation @ flip, block[3:12].reshape(3, 3),
                                   atol=1e-6)
        np.testing.assert_allclose(flip @ pose.translation, block[12:15], rtol=1e-6,
                                   atol=1e-4)
    views = [line for line in bundler[15:] if line.strip()][2::3]
    bundler_xy = np.concatenate([np.array(v.split()[1:], float).reshape(-1, 4)[:, 2:]
                                 for v in views])
    np.testing.assert_allclose(nvm.obs_xy, bundler_xy * [1, -1], atol=1e-4)
    centre = np.array(sizes, float)[model.keypoint_image()] / 2
    order = np.lexsort((np.arange(len(nvm.obs_image)), nvm.obs_image))
    np.testing.assert_allclose(model.kp_xy - centre, nvm.obs_xy[order])
    # The excerpt's 5 points were cut out of the full model and no longer fit its 3 cameras
    # (several lie behind them), so its reprojection error is not a test here.
    assert np.isnan(model.reprojection_errors()).any()


def test_nvm_bad_inputs(tmp_path):
    path = tmp_path / "m.nvm"
    cam = "a.jpg 500 1 0 0 0 0 0 0 0.1 0"
    cases = {
        "PLY\n": "not an NVM_V3 file",
        "NVM_V3 FixedK 500 320 500 240 0\n\n1\n" + cam + "\n": "unsupported NVM variant",
        "NVM_V3\n\n1\na.jpg 500 1 0 0\n": "line 4: expected 'name f qw",
        "NVM_V3\n\n2\n" + cam + "\n": "ends inside the camera list",
        "NVM_V3\n\n1\n" + cam + "\n\n1\n0 0 5 1 2 3 2 0 0 1 1\n": "line 7: 11 values",
        "NVM_V3\n\n1\n" + cam + "\n\n1\n0 0 5 1 2 3 1 3 0 1 1\n": "in image 3, but the model",
        "NVM_V3\n\n1\n" + cam + "\n\n2\n0 0 5 1 2 3 1 0 0 1 1\n": "ends inside the point list",
        "NVM_V3\n\nx\n": "line 3: expected a count",
        "NVM_V3\n\n1\n" + cam + "\n\n1\n0 0 x 1 2 3 1 0 0 1 1\n": "line 7: expected numbers",
    }
    for text, message in cases.items():
        path.write_text(text)
        with pytest.raises(DgclocError, match=message):
            read_nvm(path)
    path.write_text("NVM_V3\n\n1\n" + cam + "\n\n1\n0 0 5 1 2 3 1 0 0 1 1\n\n0\n")
    (nvm,) = read_nvm(path)
    with pytest.raises(DgclocError, match="no image size for NVM image 'a.jpg'"):
        nvm_to_model(nvm)
    with pytest.raises(DgclocError, match="image 'a.jpg' of the NVM model not found"):
        nvm_to_model(nvm, image_dir=tmp_path)
    model = nvm_to_model(nvm, image_sizes={"a.jpg": (640, 480)})
    np.testing.assert_allclose(model.kp_xy, [[321, 241]])
    with pytest.raises(DgclocError, match="NVM file not found"):
        read_nvm(tmp_path / "none.nvm")


def test_model_arrays_reader_errors_and_scaling(tmp_path):
    (tmp_path / "cameras.txt").write_text("1 PINHOLE 100 80 90 91 50 40\n")
    (tmp_path / "images.txt").write_text("1 1 0 0 0 0 0 0 2 a.png\n\n")
    with pytest.raises(DgclocError, match="unknown camera id 2"):
        ModelArrays.read(tmp_path)
    (tmp_path / "images.txt").write_text("1 1 0 0 0 0 0 0 1 a.png\n10 20\n")
    with pytest.raises(DgclocError, match="triples"):
        ModelArrays.read(tmp_path)
    (tmp_path / "images.txt").write_text("1 1 0 0 0 0 0 0 1 a.png\n10 20 7\n")
    (tmp_path / "points3D.txt").write_text("8 0 0 1 1 2 3 0 1 0\n")
    with pytest.raises(DgclocError, match="missing from points3D.txt"):
        ModelArrays.read(tmp_path)
    (tmp_path / "points3D.txt").write_text("7 0 0 1 1 2 3 0 1 0\n")
    model = ModelArrays.read(tmp_path, require_points=True)
    scaled = model.rescaled({1: (200, 120)})
    assert scaled.cameras[1] == Camera("PINHOLE", 200, 120, (180, 136.5, 100, 60))
    np.testing.assert_allclose(scaled.kp_xy, [[20, 30]])
    assert scale_camera(Camera("SIMPLE_PINHOLE", 100, 80, (90, 50, 40)), 50, 40) == \
        Camera("SIMPLE_PINHOLE", 50, 40, (45, 25, 20))
    with pytest.raises(DgclocError, match="no COLMAP model here"):
        ModelArrays.read(tmp_path / "..")


def test_cambridge_data_check(cambridge_root, tmp_path):
    root, _, _, _ = cambridge_root
    statuses = check.check_dataset("cambridge", root, ["ShopFacade"])
    assert not check.missing(statuses, "sfm")
    assert all(s.present for s in statuses)
    copy = tmp_path / "copy"
    shutil.copytree(root, copy)
    sattler = copy / cambridge.SATTLER_DIR / "ShopFacade"
    shutil.rmtree(sattler / "model_train")
    (copy / "ShopFacade" / "seq3" / "frame00002.png").unlink()
    (copy / "ShopFacade" / cambridge.PAIRS_NAME).unlink()
    statuses = check.check_dataset("cambridge", copy, ["shop"])
    missing = {s.item: s for s in check.missing(statuses, "sfm")}
    assert set(missing) == {"model_train", "list_query.txt"}
    assert "1 missing" in missing["list_query.txt"].detail
    assert "CambridgeLandmarks_Colmap_Retriangulated_1024px" in missing["model_train"].source
    pairs = next(s for s in statuses if s.item == "NetVLAD pairs")
    assert not pairs.present and pairs.optional
    table = check.format_check(statuses)
    assert "missing (optional)" in table and "MISSING" in table
    with pytest.raises(DgclocError, match="model_train"):
        prepare_scene("cambridge", "ShopFacade", copy, tmp_path / "w")
