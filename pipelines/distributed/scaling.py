"""Throughput of the Dask engine against the serial path (docs/distributed.md, "Measured").

    python pipelines/distributed/scaling.py WORKDIR [--matchers sift-nn,dgcgnn] [--workers 1,2] \
        [--plot scaling.png]

WORKDIR is a finished run's work directory: ``features.h5``, ``map.h5``, ``pairs-query.txt``
and the query cameras (``queries.txt``, else those a ``matches-*.h5`` records). Each matcher runs
serially first (``match.main`` then ``localize.localize_all``, as ``dgcloc localize`` without
``--workers``), then on a fresh LocalCluster of each worker count
(``distributed.run_on_cluster``). Printed: the CPU, the time to start each cluster, to ship the
map, matcher and db features to its workers, the queries per second of the rest, and whether
the cluster's matches file, poses and pose log are the serial run's (timings apart); with
``--plot``, the figure of docs/performance.md (queries per second against workers, per
matcher, the serial run as the dashed line). Outputs go to a temporary folder; WORKDIR is only
read.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path

from dgcloc import localize, match, matchers
from dgcloc.distributed import ClusterConfig, cluster_client, run_on_cluster
from dgcloc.io.text import read_pairs, read_query_list
from dgcloc.layout import TOPK
from dgcloc.performance.allocator import keep_freed_memory
from dgcloc.pnp import PnPConfig
from dgcloc.scene_map import load_inputs
from dgcloc.verification import default_for


def cpu_model() -> str:
    for line in Path("/proc/cpuinfo").read_text().splitlines():
        if line.startswith("model name"):
            return line.split(":", 1)[1].strip()
    return "unknown"


def query_cameras(workdir: Path) -> dict:
    if (workdir / "queries.txt").exists():
        return read_query_list(workdir / "queries.txt")
    recorded = sorted(workdir.glob("matches-*.h5"))
    if not recorded:
        raise SystemExit(f"{workdir}: no queries.txt and no matches-*.h5 to take the cameras of")
    return localize.recorded_queries(recorded[0])


def outputs(folder: Path, results, inputs, cameras, pnp, verify) -> tuple[bytes, bytes, dict]:
    """The matches file, poses.txt and the log without its timings."""
    poses, log = localize.write_pose_outputs(folder / "poses.txt", results, pnp, cameras,
                                             inputs, verify)
    record = json.loads(log.read_text())
    for query in record["queries"]:
        del query["time_s"]
    return (folder / "matches.h5").read_bytes(), poses.read_bytes(), record


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("workdir", type=Path)
    parser.add_argument("--matchers", default="sift-nn,dgcgnn")
    parser.add_argument("--workers", default="1,2")
    parser.add_argument("--plot", type=Path, help="write the scaling figure (PNG) here")
    args = parser.parse_args()
    measured: dict[str, dict] = {}
    keep_freed_memory()  # as the dgcloc command does (its LocalCluster's workers get it too)
    cameras = query_cameras(args.workdir)
    features = args.workdir / "features.h5"
    _, smap = load_inputs(features, args.workdir / "map.h5")
    lists = match.topk_lists(read_pairs(args.workdir / "pairs-query.txt"), cameras, smap, TOPK)
    pnp = PnPConfig()
    print(f"CPU: {cpu_model()}, {os.cpu_count()} cores; OMP_NUM_THREADS="
          f"{os.environ.get('OMP_NUM_THREADS', 'unset')}; load average "
          f"{os.getloadavg()[0]:.2f} (the last minute's)")
    print(f"scene: {args.workdir.resolve()}: {len(cameras)} queries, map of "
          f"{smap.num_images} db images and {smap.num_points} points "
          f"({(args.workdir / 'map.h5').stat().st_size / 2**20:.1f} MB map.h5), top-{TOPK}")
    with tempfile.TemporaryDirectory() as tmp:
        for name in args.matchers.split(","):
            matcher = matchers.create(name)
            verify = default_for(name)
            folder = Path(tmp) / name / "serial"
            start = time.perf_counter()
            match.main(features, smap, lists, cameras, folder / "matches.h5", matcher, TOPK,
                       progress=False)
            results, inputs = localize.localize_all(features, smap, folder / "matches.h5",
                                                    cameras, pnp, False, verify)
            seconds = time.perf_counter() - start
            serial = outputs(folder, results, inputs, cameras, pnp, verify)
            print(f"{name} serial: {seconds:.1f} s, {len(cameras) / seconds:.2f} queries/s")
            measured[name] = {"serial": len(cameras) / seconds, "workers": {}}
            for workers in (int(n) for n in args.workers.split(",")):
                folder = Path(tmp) / name / f"workers{workers}"
                start = time.perf_counter()
                with cluster_client(ClusterConfig(workers=workers)) as client:
                    started = time.perf_counter() - start
                    timings: dict[str, float] = {}
                    start = time.perf_counter()
                    results, inputs = run_on_cluster(client, features, smap, matcher, lists,
                                                     cameras, folder / "matches.h5", TOPK, pnp,
                                                     verify, progress=False, timings=timings)
                    seconds = time.perf_counter() - start - timings["ship"]
                same = outputs(folder, results, inputs, cameras, pnp, verify) == serial
                measured[name]["workers"][workers] = (len(cameras) / seconds, started,
                                                      timings["ship"])
                print(f"{name} {workers} worker{'s' if workers > 1 else ''}: cluster start "
                      f"{started:.1f} s, ship {timings['ship']:.2f} s, then {seconds:.1f} s, "
                      f"{len(cameras) / seconds:.2f} queries/s; matches, poses and log "
                      f"{'identical to' if same else 'DIFFERENT from'} the serial run's")
    print(f"load average at the end: {os.getloadavg()[0]:.2f}")
    if args.plot:
        plot(measured, args.plot, f"{cpu_model()}, {os.cpu_count()} cores; "
                                  f"{len(cameras)} queries of {args.workdir.parent.name}")


def plot(measured: dict[str, dict], path: Path, where: str) -> None:
    """Queries per second against workers, one panel per matcher, the serial run dashed; each
    point labelled with the cluster's start and the map's shipping."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(measured), figsize=(5 * len(measured), 3.6), squeeze=False)
    for ax, (name, run) in zip(axes[0], measured.items(), strict=True):
        workers = sorted(run["workers"])
        rates = [run["workers"][w][0] for w in workers]
        ax.plot(workers, rates, "o-", label="Dask workers")
        ax.axhline(run["serial"], ls="--", color="grey", label="serial (no cluster)")
        for w, (rate, started, ship) in sorted(run["workers"].items()):
            ax.annotate(f"start {started:.1f} s\nship {ship:.1f} s", (w, rate),
                        textcoords="offset points", xytext=(6, -24), fontsize=8)
        ax.set(title=name, xlabel="worker processes (1 thread each)", ylabel="queries / s",
               xticks=workers, ylim=(0, 1.3 * max(rates + [run["serial"]])))
        ax.legend(fontsize=8, loc="upper left")
    fig.suptitle(where, fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    print(f"figure: {path}")


if __name__ == "__main__":  # the LocalCluster's worker processes import this file
    main()
