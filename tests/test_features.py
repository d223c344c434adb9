import cv2
import numpy as np
import pytest

from dgcloc import features
from dgcloc.errors import DgclocError
from dgcloc.features import MAX_MEGAPIXELS, read_image_rgb
from dgcloc.io.features import list_h5_names, read_features


def blob_image(centres, size=(160, 120), sigma=3.0):
    """Dark Gaussian blobs on white; pixel (row r, col c) has its centre at (x=c, y=r)."""
    w, h = size
    cols, rows = np.meshgrid(np.arange(w), np.arange(h))
    img = np.zeros((h, w))
    for x0, y0 in centres:
        img += np.exp(-((cols - x0) ** 2 + (rows - y0) ** 2) / (2 * sigma**2))
    return (255 * (1 - np.clip(img, 0, 1))).astype(np.uint8)


def test_keypoint_pixel_convention_is_hloc():
    """(0, 0) is the centre of the top-left pixel: a blob centred at (x0, y0) is found there."""
    centres = [(40.3, 25.7), (110.0, 80.5)]
    gray = blob_image(centres)
    feats = features.extract_sift(np.repeat(gray[..., None], 3, axis=2), features.ExtractConfig())
    for x0, y0 in centres:
        d = np.linalg.norm(feats.keypoints - [x0, y0], axis=1)
        assert d.min() < 0.1


def test_colour_is_nearest_pixel_rgb():
    img = np.zeros((10, 10, 3), np.uint8)
    img[2, 7] = (200, 10, 30)  # row 2, column 7 -> x = 7, y = 2
    kps = np.array([[7.2, 1.8], [6.6, 2.4]], np.float32)
    np.testing.assert_array_equal(features.sample_colors(img, kps), [[200, 10, 30]] * 2)


def test_extract_file_dedup_order_and_cap(tmp_path):
    # A real photo from the bundled demo set.
    src = features.list_images(_demo_dir())[0]
    conf = features.ExtractConfig(max_keypoints=300)
    f = features.extract_image(_demo_dir() / src, conf)
    assert len(f) == 300
    assert len(np.unique(f.keypoints, axis=0)) == len(f)  # de-duplicated
    order = np.lexsort((f.keypoints[:, 1], f.keypoints[:, 0]))
    np.testing.assert_array_equal(order, np.arange(len(f)))  # lexicographic (x, y)
    assert f.descriptors.shape == (300, 128) and f.colors.dtype == np.uint8
    # The kept keypoints are the strongest ones.
    full = features.extract_image(_demo_dir() / src, features.ExtractConfig(max_keypoints=10**6))
    assert f.scores.min() >= np.sort(full.scores)[-300] - 1e-9
    # RGB, not BGR: colours equal the image sampled in RGB order.
    rgb = cv2.cvtColor(cv2.imread(str(_demo_dir() / src)), cv2.COLOR_BGR2RGB)
    np.testing.assert_array_equal(f.colors, features.sample_colors(rgb, f.keypoints))


def _demo_dir():
    from dgcloc.demo import DEMO_IMAGES

    return DEMO_IMAGES


def test_main_skips_existing_unless_overwrite(tmp_path):
    images = tmp_path / "images"
    images.mkdir()
    for name in ("a.png", "sub/b.png"):
        (images / name).parent.mkdir(exist_ok=True, parents=True)
        cv2.imwrite(str(images / name), blob_image([(40, 30), (100, 70), (70, 90)]))
    out = tmp_path / "features.h5"
    features.main(images, out, progress=False)
    assert list_h5_names(out) == ["a.png", "sub/b.png"]
    before = out.stat().st_mtime_ns
    features.main(images, out, progress=False)
    assert out.stat().st_mtime_ns == before  # nothing to do
    features.main(images, out, progress=False, overwrite=True,
                  conf=features.ExtractConfig(keep_descriptors=False))
    assert read_features(out, "a.png").descriptors is None


@pytest.mark.parametrize(
    "make, msg",
    [
        (lambda p: None, "image not found"),
        (lambda p: p.write_bytes(b""), "cannot read image"),
        (lambda p: p.write_bytes(b"\x89PNG\r\n\x1a\n garbage"), "cannot read image"),
        (lambda p: cv2.imwrite(str(p), np.full((50, 60), 128, np.uint8)), "no keypoints"),
    ],
    ids=["missing", "empty", "truncated", "no-keypoints"],
)
def test_bad_images_fail_clearly_and_leave_no_output(tmp_path, make, msg):
    images = tmp_path / "images"
    images.mkdir()
    cv2.imwrite(str(images / "good.png"), blob_image([(40, 30), (100, 70)]))
    make(images / "bad.png")
    out = tmp_path / "features.h5"
    with pytest.raises(DgclocError, match=msg) as err:
        features.main(images, out, names=["good.png", "bad.png"], progress=False)
    assert "bad.png" in str(err.value)
    assert not out.exists() and not list(tmp_path.glob(".features.h5.*"))


def _photo_bytes(ext: str) -> bytes:
    """A real photo from the demo set, re-encoded."""
    src = _demo_dir() / features.list_images(_demo_dir())[0]
    ok, data = cv2.imencode(ext, cv2.resize(cv2.imread(str(src)), (320, 240)))
    assert ok
    return data.tobytes()


@pytest.mark.parametrize("ext", [".jpg", ".png"])
@pytest.mark.parametrize("cut", ["half", "end"])
def test_truncated_images_are_refused(tmp_path, ext, cut):
    data = _photo_bytes(ext)
    path = tmp_path / f"photo{ext}"
    path.write_bytes(data)
    assert features.read_image_rgb(path).shape == (240, 320, 3)
    # Half the file, or only its end marker (FF D9 / the IEND chunk) missing.
    end_marker = 2 if ext == ".jpg" else 12
    path.write_bytes(data[: len(data) // 2] if cut == "half" else data[:-end_marker])
    with pytest.raises(DgclocError, match="truncated image") as err:
        features.read_image_rgb(path)
    assert str(err.value).startswith(str(path)) and "\n" not in str(err.value)


@pytest.mark.parametrize("ext", [".jpg", ".png"])
def test_bytes_after_the_end_of_an_image_are_fine(tmp_path, ext):
    path = tmp_path / f"photo{ext}"
    # Trailing bytes (even a stray start-of-image marker) do not make it truncated.
    path.write_bytes(_photo_bytes(ext) + b"\xff\xd8 trailer")
    assert features.read_image_rgb(path).shape == (240, 320, 3)


def test_read_image_decodes_like_imread():
    path = _demo_dir() / features.list_images(_demo_dir())[0]
    expected = cv2.cvtColor(cv2.imread(str(path)), cv2.COLOR_BGR2RGB)
    np.testing.assert_array_equal(features.read_image_rgb(path), expected)


@pytest.mark.parametrize("name, msg", [("../good.png", "outside the image folder"),
                                       ("/abs/good.png", "absolute path")])
def test_main_refuses_unsafe_names(tmp_path, name, msg):
    images = tmp_path / "images"
    images.mkdir()
    cv2.imwrite(str(images / "good.png"), blob_image([(40, 30), (100, 70)]))
    with pytest.raises(DgclocError, match=msg) as err:
        features.main(images, tmp_path / "features.h5", names=["good.png", name], progress=False)
    assert repr(name) in str(err.value)
    assert not (tmp_path / "features.h5").exists()


def _png_header(width: int, height: int) -> bytes:
    """A PNG of a few zero rows that declares ``width`` x ``height`` (a decompression bomb)."""
    import struct
    import zlib

    def chunk(kind: bytes, data: bytes) -> bytes:
        return (struct.pack(">I", len(data)) + kind + data
                + struct.pack(">I", zlib.crc32(kind + data)))

    rows = zlib.compress(b"".join(b"\0" + bytes(width) for _ in range(4)))
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", width, height, 8, 0,
                                                              0, 0, 0))
            + chunk(b"IDAT", rows) + chunk(b"IEND", b""))


@pytest.mark.parametrize("kind", ["png 20000", "png 60000", "jpeg 65000"])
def test_images_declaring_huge_sizes_are_refused_before_decoding(tmp_path, kind):
    """A small file may declare a huge image; it is refused from its header alone (decoding a
    20000 x 20000 PNG of zeros took 19 GB)."""
    fmt, side = kind.split()
    path = tmp_path / f"bomb.{fmt}"
    if fmt == "png":
        path.write_bytes(_png_header(int(side), int(side)))
    else:
        data = bytearray(cv2.imencode(".jpg", np.zeros((16, 16, 3), np.uint8))[1].tobytes())
        sof = data.find(b"\xff\xc0")
        data[sof + 5:sof + 9] = int(side).to_bytes(2, "big") * 2
        path.write_bytes(bytes(data))
    with pytest.raises(DgclocError, match=f"{int(side) ** 2 / 1e6:.0f} megapixels, more than "
                                          f"the {MAX_MEGAPIXELS}"):
        read_image_rgb(path)
