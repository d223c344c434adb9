"""Scale-out: match and localize the queries on a Dask cluster, one task per query.

A query's matching (:func:`dgcloc.match.match_query`), PnP and verification
(:func:`dgcloc.localize.localize_query`) are one task. What every query needs (the map, the
matcher with its weights, the db features of a descriptor matcher) goes to each worker once;
the client reads each query's features and sends them with its task, so the workers need no
shared disk. The tasks are pure (PnP, RANSAC and DGC-GNN's subsampling are seeded per call), so
a query rescheduled after a worker died gives the same answer, and the run gives the serial
run's matches and poses bit for bit (docs/distributed.md). Dask is the optional extra
``dgcloc[distributed]``, imported only when a cluster is asked for.
"""

from __future__ import annotations

import functools
import logging
import time
import uuid
from collections.abc import Iterator, Mapping
from contextlib import ExitStack, contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from rich.console import Console
from rich.progress import Progress

from .errors import DgclocError
from .geometry import Camera
from .io.atomic import check_output
from .io.features import Features
from .io.matches import QueryMatches
from .localize import localize_query, query_inputs, read_matches_of
from .match import (
    check_detector,
    database_features,
    match_query,
    provenance,
    query_features,
    warn_if_adapted_on_queries,
    write_matches,
)
from .matchers.base import Matcher
from .options import COUNT, check_number
from .performance.allocator import KEEP_BYTES
from .pnp import PnPConfig, PoseResult
from .provenance import read_h5_file
from .scene_map import SceneMap, load_inputs
from .verification import VerifyConfig

if TYPE_CHECKING:
    import distributed
    import threadpoolctl

NO_DASK = "--workers and --scheduler need Dask: pip install 'dgcloc[distributed]'"
CONNECT_TIMEOUT = "30s"  # for a scheduler that does not answer
# The environment of the worker processes a LocalCluster starts (they are dgcloc's own):
WORKER_ENVIRON = {
    # OpenBLAS's idle threads spin for 2**28 cycles (its default, 28) before they sleep: with
    # the client's BLAS threads in each of several workers on the same cores (blas_threads),
    # that spinning took a third of a sift-nn run; 2**4 cycles make them sleep at once.
    "OPENBLAS_THREAD_TIMEOUT": 4,
    # the glibc setting the dgcloc command gives itself (performance.allocator), which Dask's
    # own MALLOC_TRIM_THRESHOLD_ would undo: DGC-GNN's forward 15-25 % faster
    "MALLOC_MMAP_THRESHOLD_": KEEP_BYTES,
    "MALLOC_TRIM_THRESHOLD_": KEEP_BYTES,
}
# Tasks in flight per worker thread: one running, one waiting, so a worker never idles while
# the client reads the next query's features; the client never holds many queries' features.
IN_FLIGHT_PER_THREAD = 2


@dataclass(frozen=True)
class ClusterConfig:
    """Where the queries run: a LocalCluster of ``workers`` processes (one thread each), or
    the running scheduler at ``scheduler``; neither (or one worker) is the serial path."""

    workers: int | None = None
    scheduler: str | None = None  # tcp://host:8786

    def __post_init__(self) -> None:
        if self.workers is not None and self.scheduler is not None:
            raise DgclocError("give --workers or --scheduler, not both")
        if self.workers is not None:
            check_number("--workers", self.workers, COUNT)
        if self.scheduler is not None and not self.scheduler.strip():
            raise DgclocError("--scheduler takes the address of a Dask scheduler, such as "
                              "tcp://host:8786")

    @property
    def distributed(self) -> bool:
        return self.scheduler is not None or (self.workers or 1) > 1


def require_dask():
    """The ``distributed`` module, or the one-line error that names the extra (which also
    brings threadpoolctl, for :func:`blas_threads`)."""
    try:
        import distributed
        import threadpoolctl  # noqa: F401
    except ImportError:
        raise DgclocError(NO_DASK) from None
    return distributed


@contextmanager
def cluster_client(conf: ClusterConfig,
                   console: Console | None = None) -> Iterator[distributed.Client]:
    """A client of the cluster ``conf`` names, once at least one worker is there; closed on
    exit, Ctrl-C included, with the LocalCluster it started."""
    dist = require_dask()
    console = console or Console()
    with ExitStack() as stack:
        if conf.scheduler is not None:
            try:
                client = stack.enter_context(dist.Client(conf.scheduler,
                                                         timeout=CONNECT_TIMEOUT))
            except (OSError, ValueError) as err:  # refused, timed out, not an address
                raise DgclocError(f"cannot reach the Dask scheduler at {conf.scheduler}: "
                                  f"{err}") from None
            where = f"scheduler {conf.scheduler}"
        elif conf.workers is not None:
            import dask

            with dask.config.set({f"distributed.nanny.pre-spawn-environ.{name}": value
                                  for name, value in WORKER_ENVIRON.items()}):
                cluster = stack.enter_context(dist.LocalCluster(
                    n_workers=conf.workers, threads_per_worker=1, processes=True,
                    # any free port: two runs on one machine never compete for Dask's 8787
                    dashboard_address=":0", silence_logs=logging.ERROR))
            client = stack.enter_context(dist.Client(cluster))
            where = "local processes"
        else:
            raise ValueError("this ClusterConfig names no cluster (the serial path)")
        if not client.scheduler_info()["workers"]:
            console.print(f"waiting for a Dask worker to join the {where}")
            client.wait_for_workers(1)
        threads = sum(client.nthreads().values())
        console.print(f"Dask: {threads} worker thread{'s' if threads > 1 else ''} ({where})")
        yield client


@functools.cache
def blas() -> threadpoolctl.ThreadpoolController:
    """numpy's BLAS in this process (looked up once: it does not change)."""
    import threadpoolctl

    return threadpoolctl.ThreadpoolController()


def blas_threads() -> int:
    """The threads numpy's BLAS runs with here. Its float32 products (sift-nn's and xfeat-nn's
    descriptor similarities) round differently with each thread count: 1, 2 and 3 threads give
    three different last bits (docs/distributed.md), so a worker computes with the client's."""
    return max((lib.num_threads for lib in blas().select(user_api="blas").lib_controllers),
               default=1)


@functools.cache
def environment() -> dict[str, str | None]:
    """The versions a query's answer depends on: a worker with others could give other
    matches or poses than the serial run."""
    from importlib import metadata

    import cv2
    import numpy
    import pycolmap

    from . import __version__

    try:
        torch = metadata.version("torch")  # read from its metadata: no import of torch
    except metadata.PackageNotFoundError:
        torch = None
    return {"dgcloc": __version__, "numpy": numpy.__version__, "opencv": cv2.__version__,
            "pycolmap": pycolmap.__version__, "torch": torch}


def query_task(
    name: str,
    features: Features,
    camera: Camera,
    db_names: list[str],
    matches: QueryMatches | None,
    pnp: PnPConfig,
    verify: VerifyConfig,
    expected: dict[str, str | None],
    threads: int,
    smap: SceneMap,
    matcher: Matcher | None = None,
    db_features: dict[str, Features] | None = None,
) -> tuple[QueryMatches | None, PoseResult]:
    """One query on a worker: matched (unless its ``matches`` are given), then localized,
    with numpy's BLAS on the client's ``threads``. Pure: the same inputs give the same answer
    on any worker, on any attempt."""
    found = environment()
    if found != expected:
        package = next(k for k in expected if found.get(k) != expected[k])
        raise DgclocError(f"a Dask worker runs {package} {found.get(package)}, this client "
                          f"{expected[package]}: install the same environment on every "
                          "worker, or its answers could differ from the serial run's")
    made = None
    with blas().limit(limits=threads, user_api="blas"):
        if matches is None:
            matches = made = match_query(matcher, name, features, camera, smap, db_names,
                                         db_features)
        return made, localize_query(name, matches, features, camera, smap, pnp, verify)


def match_and_localize(
    client: distributed.Client,
    feature_path: Path,
    smap: SceneMap,
    matcher: Matcher,
    lists: Mapping[str, list[str]],
    queries: Mapping[str, Camera],
    pnp: PnPConfig,
    verify: VerifyConfig,
    matches: Mapping[str, QueryMatches] | None = None,
    progress: bool = True,
    *,
    matches_path: Path | None = None,
    timings: dict[str, float] | None = None,
) -> tuple[dict[str, QueryMatches], list[PoseResult]]:
    """Every query matched and localized on the cluster, as ``match.main`` then
    ``localize.localize_all`` would: the matches and the poses in the order of ``queries``,
    and the same checks and errors (the first in that order, whatever order tasks end in).

    With ``matches`` (read from a fresh matches file, ``matches_path``: errors name it and
    the query cameras it records are checked) the workers only localize. ``timings`` gets the
    seconds spent shipping the map, the matcher and the db features to the workers (``ship``).
    """
    dist = require_dask()
    feature_path = Path(feature_path)
    names = list(queries)
    matched_cameras = None
    if matches is not None and matches_path is not None:
        matched_cameras = read_h5_file(matches_path, "match").settings.get("queries", {})
    shared = [smap] if matches is not None else [
        smap, matcher, database_features(feature_path, lists, matcher)]
    start = time.perf_counter()
    # every worker gets one copy; a worker that joins or restarts fetches it from a peer
    shared = client.scatter(shared, broadcast=True, hash=False)
    if timings is not None:
        timings["ship"] = time.perf_counter() - start
    expected, threads, run = environment(), blas_threads(), uuid.uuid4().hex[:8]

    def submit(index: int) -> distributed.Future:
        """The task of query ``index``, its inputs read and checked here, in serial order."""
        name = names[index]
        if matches is None:
            features = query_features(feature_path, name, queries[name], matcher,
                                      with_descriptors=matcher.needs_descriptors)
            given = None
        else:
            given, features = query_inputs(name, queries[name], matches, matched_cameras,
                                           feature_path, matches_path)
        db_names = list(lists[name]) if matches is None else []  # localizing: matches' own
        return client.submit(query_task, name, features, queries[name], db_names, given, pnp,
                             verify, expected, threads, *shared, key=f"dgcloc-{run}-{index}")

    done: dict[int, tuple[QueryMatches | None, PoseResult]] = {}
    failure: tuple[int, BaseException] | None = None  # the first failed query, in serial order
    in_flight: dict[distributed.Future, int] = {}
    completed = dist.as_completed()
    upcoming = iter(range(len(names)))
    description = f"match + localize ({matcher.name})" if matches is None else "localize"
    try:
        with Progress(disable=not progress) as bar:
            task = bar.add_task(description, total=len(names))
            while True:
                window = IN_FLIGHT_PER_THREAD * max(1, sum(client.nthreads().values()))
                while failure is None and len(in_flight) < window:
                    index = next(upcoming, None)
                    if index is None:
                        break
                    try:
                        future = submit(index)
                    except DgclocError as err:
                        failure = (index, err)
                        break
                    in_flight[future] = index
                    completed.add(future)
                if not in_flight:
                    break
                future = next(completed)
                index = in_flight.pop(future, None)
                if index is None:  # cancelled below, after a failure
                    continue
                if future.status == "finished":
                    if index in done:
                        raise RuntimeError(f"query {names[index]!r} came back twice")
                    done[index] = future.result()
                    bar.advance(task)
                elif failure is None or index < failure[0]:
                    failure = (index, task_error(dist, future, names[index]))
                if failure is not None:  # the later queries' answers are not needed
                    later = [f for f, i in in_flight.items() if i > failure[0]]
                    client.cancel(later)
                    for f in later:
                        del in_flight[f]
    finally:
        client.cancel(list(in_flight) + shared)
    if failure is not None:
        raise failure[1]
    missing = [names[i] for i in range(len(names)) if i not in done]
    if missing:
        raise RuntimeError(f"no answer came back for {missing}")
    if matches is None:
        ordered = {names[i]: done[i][0] for i in range(len(names))}
    else:
        ordered = {name: matches[name] for name in names}
    return ordered, [done[i][1] for i in range(len(names))]


def task_error(dist, future: distributed.Future, name: str) -> BaseException:
    """The exception of a failed task; a query whose every worker died, as one line."""
    if future.status == "cancelled":
        return DgclocError(f"query {name!r}: the Dask scheduler dropped its task (restarted?)")
    err = future.exception()
    if isinstance(err, dist.KilledWorker):
        return DgclocError(f"query {name!r}: every Dask worker that ran it died (out of "
                           "memory? see the workers' logs)")
    return err.with_traceback(future.traceback())


def run_on_cluster(
    client: distributed.Client,
    feature_path: Path,
    smap: SceneMap,
    matcher: Matcher,
    lists: Mapping[str, list[str]],
    queries: Mapping[str, Camera],
    matches_path: Path,
    topk: int,
    pnp: PnPConfig,
    verify: VerifyConfig,
    reuse_matches: bool = False,
    progress: bool = True,
    timings: dict[str, float] | None = None,
) -> tuple[list[PoseResult], dict[str, str]]:
    """``match.main`` (unless ``reuse_matches``: the matches file is fresh) then
    ``localize.localize_all``, on the cluster: the same matches file, byte for byte, and the
    same poses and input fingerprints, for ``localize.write_pose_outputs``."""
    feature_path = Path(feature_path)
    if not reuse_matches:  # match.main's checks, in its order
        check_output(matches_path, [feature_path])
        warn_if_adapted_on_queries(matcher, queries)
    features_prov, smap = load_inputs(feature_path, smap)
    if reuse_matches:
        matches_prov, given = read_matches_of(matches_path, feature_path, features_prov, smap,
                                              smap)
        _, results = match_and_localize(client, feature_path, smap, matcher, lists, queries,
                                        pnp, verify, given, progress, matches_path=matches_path,
                                        timings=timings)
    else:
        check_detector(matcher, features_prov.settings, feature_path)
        matches_prov = provenance(features_prov, smap, lists, matcher, topk, queries)
        made, results = match_and_localize(client, feature_path, smap, matcher, lists, queries,
                                           pnp, verify, progress=progress, timings=timings)
        write_matches(matches_path, matches_prov, made)
    return results, {"features": features_prov.fingerprint, "map": smap.provenance.fingerprint,
                     "matches": matches_prov.fingerprint}
