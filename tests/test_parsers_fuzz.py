"""Fuzzing the text readers: any file parses to valid content or is refused with a
DgclocError (one line, naming the file), never another exception; and what dgcloc
writes reads back unchanged."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pycolmap
import pytest
from hypothesis import event, given, settings
from hypothesis import strategies as st

from dgcloc.errors import DgclocError
from dgcloc.geometry import Camera, Rigid3d
from dgcloc.io.text import (
    check_image_name,
    read_image_list,
    read_pairs,
    read_poses,
    read_query_list,
    write_pairs,
    write_poses,
    write_query_list,
)

FUZZ = settings(max_examples=200, deadline=None)
READERS = [read_query_list, read_pairs, read_poses, read_image_list]
MODELS = [m for m in pycolmap.CameraModelId.__members__ if m != "INVALID"]

PLAUSIBLE = ["q.jpg", "db/1.jpg", "seq-01/frame-000000.color.png", "PINHOLE", "SIMPLE_RADIAL",
             "OPENCV", "640", "480", "500.5", "320", "1", "0.7071", "-0.012", "1e-3"]
HOSTILE = ["nan", "NaN", "-nan", "inf", "-inf", "Infinity", "-0", "0", "0.0", "1e400", "-1e400",
           "1e-400", str(10**30), str(-(10**30)), "9" * 5000, "1_000", "0x10", "+5", "١٢٣",
           "..", "../q.jpg", "a/../b", ".", "./q.jpg", "a//b", "db/", "/abs.jpg", "//server/x",
           "C:x.jpg", "C:\\x.jpg", "a\\b", "#", "#q.jpg", "é.jpg", "東京/写真.jpg", "😀",
           "\x00", "q\x1b[2J", "\ufeff", "\u200b", "\x7f", "INVALID", "pinhole", "__class__"]
token = st.one_of(
    st.sampled_from(PLAUSIBLE + HOSTILE),
    st.integers(-(10**20), 10**20).map(str),
    st.floats().map(repr),
    st.text(max_size=6),
)
separator = st.sampled_from([" ", "  ", "\t", " \t "])
clean_name = st.one_of(st.integers(0, 999).map("db/{}.jpg".format),
                       st.sampled_from(["q.jpg", "seq-01/frame-000000.color.png", "東京/写真.jpg"]))
clean_number = st.one_of(st.floats(0.1, 2000).map(repr), st.integers(1, 4000).map(str))


@st.composite
def format_tokens(draw, reader) -> list[str]:
    """The fields of one line of ``reader``'s format: all plausible, or now and then hostile."""
    hostile = draw(st.booleans())
    name = st.one_of(clean_name, clean_name, token) if hostile else clean_name
    number = st.one_of(clean_number, clean_number, token) if hostile else clean_number
    size = st.integers(1, 4000).map(str)
    size = st.one_of(size, size, token) if hostile else size
    if reader is read_pairs:
        return [draw(name), draw(name)]
    if reader is read_image_list:
        return [draw(name)]
    if reader is read_poses:
        return [draw(name), *draw(st.lists(number, min_size=7, max_size=7))]
    model = draw(st.one_of(st.sampled_from(MODELS), token) if hostile else st.sampled_from(MODELS))
    n = draw(st.integers(0, 16))
    if model in MODELS:
        n = pycolmap.Camera.create_from_model_id(
            1, pycolmap.CameraModelId.__members__[model], 1.0, 1, 1).params.size
        n += draw(st.sampled_from([0, 0, 0, -1, 1])) if hostile else 0
    params = draw(st.lists(number, min_size=max(n, 0), max_size=max(n, 0)))
    return [draw(name), model, draw(size), draw(size), *params]


@st.composite
def token_line(draw, reader) -> str:
    kind = draw(st.sampled_from(["format", "format", "format", "tokens", "empty", "comment"]))
    if kind == "empty":
        return draw(st.sampled_from(["", " ", "\t", "\r"]))
    if kind == "comment":
        return "#" + draw(st.text(max_size=20).map(lambda t: t.replace("\n", " ")))
    fields = format_tokens(reader) if kind == "format" else st.lists(token, max_size=20)
    return draw(separator).join(draw(fields))


def token_file(reader) -> st.SearchStrategy[str]:
    return st.lists(token_line(reader), max_size=8).flatmap(
        lambda lines: st.sampled_from(["\n", "\r\n"]).map(lambda end: end.join(lines)))


@pytest.fixture(scope="module")
def input_path(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("fuzz") / "input.txt"


def _check_name(name: object) -> None:
    assert isinstance(name, str) and check_image_name(name) == name


def _check_valid(reader, result) -> None:
    """What a reader returns is usable as is: safe names, finite values, proper rotations."""
    if reader is read_image_list:
        assert result and len(set(result)) == len(result)
        for name in result:
            _check_name(name)
        return
    assert isinstance(result, dict)
    for name, value in result.items():
        _check_name(name)
        if reader is read_pairs:
            assert value and len(set(value)) == len(value)
            for db in value:
                _check_name(db)
        elif reader is read_query_list:
            assert isinstance(value, Camera) and np.all(np.isfinite(value.params))
            assert value.width > 0 and value.height > 0
            assert all(value.params[i] > 0 for i in value.to_pycolmap().focal_length_idxs())
        else:
            assert isinstance(value, Rigid3d) and np.all(np.isfinite(value.translation))
            np.testing.assert_allclose(value.rotation @ value.rotation.T, np.eye(3), atol=1e-9)
            assert np.linalg.det(value.rotation) > 0
    if reader is read_query_list:
        assert result


def _read_or_refuse(reader, path: Path) -> None:
    try:
        result = reader(path)
    except DgclocError as err:
        message = str(err)
        assert message.startswith(f"{path}: ") and "\n" not in message
        assert "Traceback" not in message and "invalid literal" not in message
        event("refused")
        return
    event("parsed, empty" if not result else "parsed")
    _check_valid(reader, result)


@pytest.mark.parametrize("reader", READERS)
@FUZZ
@given(data=st.data())
def test_token_files_parse_or_are_refused(input_path, reader, data):
    input_path.write_text(data.draw(token_file(reader)), encoding="utf-8")
    _read_or_refuse(reader, input_path)


@pytest.mark.parametrize("reader", READERS)
@FUZZ
@given(data=st.one_of(st.binary(max_size=200), st.text(max_size=200).map(str.encode)))
def test_arbitrary_bytes_parse_or_are_refused(input_path, reader, data):
    input_path.write_bytes(data)
    _read_or_refuse(reader, input_path)


@FUZZ
@given(name=st.one_of(st.text(max_size=20), st.lists(st.sampled_from(PLAUSIBLE + HOSTILE),
                                                     max_size=4).map("/".join)))
def test_image_name_check_is_safe_for_any_text(name):
    try:
        checked = check_image_name(name, "list.txt")
    except DgclocError as err:
        assert str(err).startswith("list.txt: ") and "\n" not in str(err)
        return
    parts = checked.split("/")
    assert checked == name and not checked.startswith("/") and "\\" not in checked
    assert ".." not in parts and "." not in parts and "" not in parts
    assert not any(c.isspace() for c in checked)


# Valid content, to check the round trips.
component = st.text(
    st.characters(codec="utf-8", exclude_categories=("Cc", "Cs", "Z"),
                  exclude_characters="/\\"),
    min_size=1, max_size=8,
).filter(lambda c: c not in (".", ".."))
image_name = (st.lists(component, min_size=1, max_size=3).map("/".join)
              .filter(lambda n: not n.startswith("#") and n[1:2] != ":"))
finite = st.floats(-1e6, 1e6, allow_nan=False)


@st.composite
def camera(draw) -> Camera:
    model = draw(st.sampled_from(MODELS))
    reference = pycolmap.Camera.create_from_model_id(
        1, pycolmap.CameraModelId.__members__[model], 1.0, 1, 1)
    focal = set(reference.focal_length_idxs())
    names = [n.strip() for n in reference.params_info.split(",")]
    width, height = draw(st.integers(1, 10000)), draw(st.integers(1, 10000))
    side = max(width, height)
    bounds = {"cx": (0, width), "cy": (0, height)}  # the principal point lies in the image
    params = [draw(st.floats(0.02 * side, 50 * side) if i in focal  # inside the plausible range
                   else st.floats(*bounds[n]) if n in bounds else finite)
              for i, n in enumerate(names)]
    try:
        return Camera(model, width, height, params)
    except ValueError:  # a distortion that folds the image is refused: the same without it
        distortion = range(len(focal) + 2, len(params))
        return Camera(model, width, height,
                      [0.0 if i in distortion else p for i, p in enumerate(params)])


@st.composite
def pose(draw) -> Rigid3d:
    quat = draw(st.lists(st.floats(-1, 1), min_size=4, max_size=4)
                .filter(lambda q: np.linalg.norm(q) > 1e-3))
    return Rigid3d.from_quat_wxyz(quat, draw(st.lists(finite, min_size=3, max_size=3)))


@FUZZ
@given(queries=st.dictionaries(image_name, camera(), min_size=1, max_size=5))
def test_query_list_round_trip(input_path, queries):
    write_query_list(input_path, queries)
    assert read_query_list(input_path) == queries


@FUZZ
@given(retrieval=st.dictionaries(
    image_name, st.lists(image_name, min_size=1, max_size=5, unique=True), max_size=5))
def test_pairs_round_trip(input_path, retrieval):
    write_pairs(input_path, retrieval)
    assert read_pairs(input_path) == retrieval


@FUZZ
@given(poses=st.dictionaries(image_name, pose(), max_size=5))
def test_poses_round_trip(input_path, poses):
    write_poses(input_path, poses)
    back = read_poses(input_path)
    assert list(back) == list(poses)
    for name, expected in poses.items():
        np.testing.assert_allclose(back[name].rotation, expected.rotation, atol=1e-10)
        np.testing.assert_allclose(back[name].translation, expected.translation,
                                   rtol=1e-11, atol=1e-11)
