"""The stage modules' ``main`` defaults and the default locations, on hand-built inputs."""

import json
import os

import pytest
from builders import make_features, toy_map, write_features_file

from dgcloc import layout, localize, match, pairs
from dgcloc.errors import DgclocError
from dgcloc.geometry import Camera
from dgcloc.io.text import read_pairs, write_query_list

CAMERA = Camera("PINHOLE", 120, 90, (50.0, 50.0, 60.0, 45.0))  # make_features' image size


@pytest.fixture
def stage_files(tmp_path, rng):
    features = write_features_file(tmp_path / "features.h5",
                                   {n: make_features(rng, 20) for n in "abc"})
    toy_map().save(tmp_path / "map.h5")
    return features, tmp_path / "map.h5"


def test_pairs_main_picks_given_retrieval_or_covisibility(stage_files, tmp_path):
    features, map_path = stage_files
    out = tmp_path / "pairs.txt"
    covis = pairs.main(out, map_path, topk=1)
    assert set(covis) == {"a", "b", "c"} and all(len(d) == 1 for d in covis.values())
    assert read_pairs(out) == covis
    retrieved = pairs.main(out, map_path, features, ["a"], topk=5)
    assert sorted(retrieved["a"]) == ["b", "c"]  # never the query itself
    given = pairs.main(out, map_path, queries=["a"], given={"a": ["c"], "b": ["a"]})
    assert given == {"a": ["c"]} == read_pairs(out)
    with pytest.raises(DgclocError, match="no pairs for query 'b'"):
        pairs.main(out, map_path, queries=["b"], given={"a": ["c"]})


def test_localize_main_takes_the_cameras_the_matches_were_made_with(stage_files, tmp_path):
    features, map_path = stage_files
    matches = tmp_path / "matches-sift-nn.h5"
    match.main(features, map_path, {"a": ["b", "c"]}, {"a": CAMERA}, matches, "sift-nn", 2,
               progress=False)
    assert localize.recorded_queries(matches) == {"a": CAMERA}
    poses = layout.poses_for_matches(matches, tmp_path)
    out = localize.main(features, map_path, matches, poses, progress=False)
    assert out.poses == tmp_path / "poses-sift-nn.txt" and out.log == layout.log_for(poses)
    record = json.loads(out.log.read_text())["queries"]
    assert [q["name"] for q in record] == ["a"] and record[0]["camera"]["width"] == 120
    other = tmp_path / "queries.txt"
    write_query_list(other, {"a": Camera("PINHOLE", 120, 90, (51.0, 50.0, 60.0, 45.0))})
    with pytest.raises(DgclocError, match="matched with another camera"):
        localize.main(features, map_path, matches, poses, other, progress=False)


def test_default_locations(tmp_path, monkeypatch):
    monkeypatch.delenv(layout.DATA_ENV, raising=False)
    assert layout.data_root("7scenes") == layout.DATA_DIR / "7scenes"
    monkeypatch.setenv(layout.DATA_ENV, str(tmp_path))
    assert layout.data_root("cambridge") == tmp_path / "cambridge"
    assert layout.data_root("cambridge", tmp_path / "mine") == tmp_path / "mine"
    assert layout.outputs_dir("7scenes", "chess") == layout.OUTPUTS_DIR / "7scenes" / "chess"
    assert layout.dataset_of("Chess") == "7scenes"
    assert layout.dataset_of("kingscollege") == "cambridge"
    with pytest.raises(DgclocError, match="unknown scene 'atlantis'; scenes: 7scenes: chess"):
        layout.dataset_of("atlantis")
    assert layout.report_dir_for(tmp_path / "poses-dgcgnn.txt") == tmp_path / "report-dgcgnn"
    assert layout.log_for(tmp_path / "poses.txt") == tmp_path / "poses_log.json"
    assert layout.newest(tmp_path, layout.MATCHES_GLOB) is None
    for age, name in ((2, "matches-old.h5"), (1, "matches-new.h5")):
        (tmp_path / name).write_bytes(b"")
        os.utime(tmp_path / name, (1e9 - age, 1e9 - age))
    assert layout.newest(tmp_path, layout.MATCHES_GLOB) == tmp_path / "matches-new.h5"
