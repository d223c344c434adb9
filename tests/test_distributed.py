"""The Dask engine (dgcloc.distributed) on a real two-process LocalCluster: the serial run's
matches file, poses and pose log bit for bit (timings apart), also when a worker dies mid-run;
the serial run's errors; the one-line error without the extra."""

import json
import os
import subprocess
import sys
from dataclasses import dataclass, replace
from pathlib import Path

import cloudpickle
import numpy as np
import pytest
from conftest import shared_path

from dgcloc import distributed, features, localize, match, matchers, scene_map
from dgcloc.distributed import ClusterConfig, cluster_client, match_and_localize, run_on_cluster
from dgcloc.errors import DgclocError
from dgcloc.geometry import Camera
from dgcloc.io.colmap import holdout_queries
from dgcloc.io.matches import read_all_matches
from dgcloc.pnp import PnPConfig
from dgcloc.scene_map import SceneMap
from dgcloc.verification import VerifyConfig

NAMES = ["00.jpg", "01.jpg", "02.jpg", "03.jpg"]
PNP = PnPConfig()
# Every estimated pose is kept, so poses.txt is not empty (these four photos' poses are weak).
EVERY_POSE = VerifyConfig(enabled=False)
TOPK = 10


@dataclass
class Scene:
    features: Path
    smap: SceneMap
    cameras: dict[str, Camera]
    lists: dict[str, list[str]]


@pytest.fixture(scope="module")
def scene(tmp_path_factory) -> Scene:
    """The four Maupertuis photos, each a query against the other three."""
    root = shared_path("data", "real", "maupertuis_colmap_kapture")
    work = tmp_path_factory.mktemp("scene")
    feature_path = features.main(root / "images", work / "features.h5", NAMES, progress=False)
    smap = scene_map.main(root / "reconstruction", feature_path, work / "map.h5",
                          progress=False)
    cameras, _ = holdout_queries(root / "reconstruction", NAMES)
    return Scene(feature_path, smap, cameras, {q: [d for d in NAMES if d != q] for q in NAMES})


@pytest.fixture(scope="module")
def client():
    with cluster_client(ClusterConfig(workers=2)) as c:
        yield c


def written(folder: Path, results, inputs, cameras) -> tuple[bytes, dict]:
    """poses.txt and its log as written, the log without its timings."""
    poses, log = localize.write_pose_outputs(folder / "poses.txt", results, PNP, cameras,
                                             inputs, EVERY_POSE)
    record = json.loads(log.read_text())
    for query in record["queries"]:
        del query["time_s"]
    return poses.read_bytes(), record


def serial_run(scene: Scene, matcher, folder: Path) -> tuple[bytes, bytes, dict]:
    """match.main, then localize_all: the matches file, poses.txt and the log."""
    matches = folder / "matches.h5"
    match.main(scene.features, scene.smap, scene.lists, scene.cameras, matches, matcher, TOPK,
               progress=False)
    results, inputs = localize.localize_all(scene.features, scene.smap, matches, scene.cameras,
                                            PNP, False, EVERY_POSE)
    return (matches.read_bytes(), *written(folder, results, inputs, scene.cameras))


def cluster_run(client, scene: Scene, matcher, folder: Path,
                reuse_matches: bool = False) -> tuple[bytes, bytes, dict]:
    matches = folder / "matches.h5"
    results, inputs = run_on_cluster(client, scene.features, scene.smap, matcher, scene.lists,
                                     scene.cameras, matches, TOPK, PNP, EVERY_POSE,
                                     reuse_matches, progress=False)
    assert [r.name for r in results] == NAMES
    return (matches.read_bytes(), *written(folder / f"reuse{reuse_matches}", results, inputs,
                                           scene.cameras))


@pytest.mark.slow
@pytest.mark.parametrize("name", ["sift-nn", "dgcgnn"])
def test_the_cluster_gives_the_serial_run_bit_for_bit(scene, client, tmp_path, name):
    """Workers run torch and numpy's BLAS with one thread where the client has two: sift-nn's
    descriptor products round differently per BLAS thread count, so the tasks compute them with
    the client's; DGC-GNN's forward gives the same bits with 1, 2 or 8 torch threads."""
    matcher = matchers.create(name)
    serial = serial_run(scene, matcher, tmp_path / "serial")
    made = cluster_run(client, scene, matcher, tmp_path / "cluster")
    assert made[0] == serial[0]  # the matches file
    assert made[1] == serial[1] and serial[1]  # poses.txt, not empty
    assert made[2] == serial[2]  # the log, timings apart
    # A fresh matches file: the workers only localize it, to the same poses.
    assert cluster_run(client, scene, matcher, tmp_path / "cluster", reuse_matches=True) == made


class DiesOnce:
    """A matcher whose worker process dies the first time it matches ``victim`` (a marker file
    says it did): a worker lost mid-run. Pickled by value, so workers need not import tests."""

    def __init__(self, inner, victim: str, marker: Path):
        self.inner, self.victim, self.marker = inner, victim, marker
        self.name, self.needs_descriptors = inner.name, inner.needs_descriptors

    def describe(self) -> dict:
        return self.inner.describe()

    def match(self, query, database):
        if query.name == self.victim and not self.marker.exists():
            self.marker.touch()
            os._exit(1)
        return self.inner.match(query, database)


@pytest.mark.slow
def test_a_worker_dying_mid_run_loses_and_repeats_no_query(scene, client, tmp_path):
    matcher = matchers.create("sift-nn")
    serial = serial_run(scene, matcher, tmp_path / "serial")
    module = sys.modules[DiesOnce.__module__]
    scheduler = client.cluster.scheduler
    allowed = scheduler.allowed_failures
    cloudpickle.register_pickle_by_value(module)
    try:
        marker = tmp_path / "died"
        made = cluster_run(client, scene, DiesOnce(matcher, NAMES[1], marker),
                           tmp_path / "cluster")
        assert marker.exists()  # the worker did die; its query was run again elsewhere
        assert made == serial  # each query once, in the serial order (cluster_run checks)
        # A query that kills every worker it runs on is, past the scheduler's allowed failures,
        # one line (the queries of the worker that died with it may fail too: the first in
        # serial order is said).
        scheduler.allowed_failures = 0
        with pytest.raises(DgclocError, match=r"^query '0\d\.jpg': every Dask worker that "
                                              r"ran it died \(out of memory\?"):
            cluster_run(client, scene, DiesOnce(matcher, NAMES[2], tmp_path / "died again"),
                        tmp_path / "killed")
    finally:
        cloudpickle.unregister_pickle_by_value(module)
        scheduler.allowed_failures = allowed


@pytest.mark.slow
def test_errors_are_the_serial_runs_and_the_first_in_serial_order(scene, client, tmp_path):
    """A worker's error on query 1 is raised, not the client's check of query 3 that fails
    first; a query extracted at another size fails as match.main fails on it."""
    client.wait_for_workers(2)  # all four queries in flight at once (two per worker thread)
    matcher = matchers.create("sift-nn")
    path = tmp_path / "matches.h5"
    match.main(scene.features, scene.smap, scene.lists, scene.cameras, path, matcher, TOPK,
               progress=False)
    given = read_all_matches(path)
    given[NAMES[1]] = replace(given[NAMES[1]], point3D_id=given[NAMES[1]].point3D_id + 10**9)
    given[NAMES[3]] = replace(given[NAMES[3]], keypoint_index=np.array([10**6]))
    with pytest.raises(DgclocError, match="matches refer to 3D points that are not in the map"):
        match_and_localize(client, scene.features, scene.smap, matcher, scene.lists,
                           scene.cameras, PNP, EVERY_POSE, given, progress=False)
    other = dict(scene.cameras)
    other[NAMES[2]] = replace(other[NAMES[2]], width=other[NAMES[2]].width + 1)
    with pytest.raises(DgclocError) as serial:
        match.main(scene.features, scene.smap, scene.lists, other, tmp_path / "m.h5", matcher,
                   TOPK, progress=False)
    with pytest.raises(DgclocError) as cluster:
        match_and_localize(client, scene.features, scene.smap, matcher, scene.lists, other, PNP,
                           EVERY_POSE, progress=False)
    assert str(cluster.value) == str(serial.value)
    assert f"query '{NAMES[2]}': the query list gives a" in str(serial.value)


def test_without_the_extra_one_line_names_it(monkeypatch):
    monkeypatch.setitem(sys.modules, "distributed", None)  # `import distributed` fails
    with pytest.raises(DgclocError, match=r"^--workers and --scheduler need Dask: pip install "
                                          r"'dgcloc\[distributed\]'$"), \
            cluster_client(ClusterConfig(workers=2)):
        pass


def test_dask_is_imported_only_for_a_cluster():
    code = ("import sys, dgcloc.distributed, dgcloc.cli; "
            "assert not {'dask', 'distributed'} & set(sys.modules), 'dask imported'")
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert run.returncode == 0, run.stderr


def test_an_unreachable_scheduler_is_one_line(monkeypatch):
    monkeypatch.setattr(distributed, "CONNECT_TIMEOUT", "1s")
    with pytest.raises(DgclocError, match="cannot reach the Dask scheduler at tcp://127.0.0.1:9"), \
            cluster_client(ClusterConfig(scheduler="tcp://127.0.0.1:9")):
        pass


def test_cluster_config_is_checked():
    with pytest.raises(DgclocError, match="give --workers or --scheduler, not both"):
        ClusterConfig(workers=2, scheduler="tcp://host:8786")
    for workers in (0, -1, 1.5):
        with pytest.raises(DgclocError, match=f"--workers must be an integer ≥ 1, got {workers}"):
            ClusterConfig(workers=workers)
    with pytest.raises(DgclocError, match="--scheduler takes the address"):
        ClusterConfig(scheduler=" ")
    assert not ClusterConfig().distributed and not ClusterConfig(workers=1).distributed
    assert ClusterConfig(workers=2).distributed
    assert ClusterConfig(scheduler="tcp://host:8786").distributed
    with pytest.raises(ValueError, match="names no cluster"), cluster_client(ClusterConfig()):
        pass


def test_a_whole_run_without_the_extra_stops_before_any_work(monkeypatch, tmp_path):
    """`dgcloc localize … --workers 2` without Dask: one line naming the extra, exit 1, and
    nothing extracted yet."""
    from typer.testing import CliRunner

    from dgcloc.cli import app

    root = shared_path("data", "real", "maupertuis_colmap_kapture")
    monkeypatch.setitem(sys.modules, "distributed", None)
    result = CliRunner().invoke(app, [
        "localize", "--images", str(root / "images"), "--sfm", str(root / "reconstruction"),
        "--holdout", "01.jpg", "--workdir", str(tmp_path / "w"), "--workers", "2"])
    assert result.exit_code == 1
    assert result.output.strip().splitlines()[-1] == (
        "error: --workers and --scheduler need Dask: pip install 'dgcloc[distributed]'")
    assert not (tmp_path / "w" / "features.h5").exists()
