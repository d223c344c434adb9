"""CPU benchmark of the DGC-GNN matcher: per-stage times, peak memory, bf16 vs fp32 agreement.

Every (size, dtype) configuration runs in a fresh subprocess so that its peak-RSS delta
(``ru_maxrss`` after the runs minus before the first forward) is its own. Total times are the
median of plain timed forwards; stage times come from a second, profiled set of forwards
(``torch.profiler`` ranges set by the model, inclusive, so profiler overhead is included and
the k-means column is also contained in "global graph" and "cluster attention").

Inputs are the fixture case C (N = M = 1024) when ``../shared`` is present, subsampled for the
smaller sizes, else synthetic bearings; weights are the fixture checkpoint or a seeded random
init (speed does not depend on the weight values).

    dgcloc bench --output docs/bench.json
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import subprocess
import sys
import time
from contextlib import AbstractContextManager
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ..model import DGCGNN, load_matcher
from .allocator import keep_freed_memory

FIXTURES = Path(__file__).resolve().parents[3] / "shared" / "fixtures" / "dgcgnn_reference"
STAGES = (
    "encoders",
    "kmeans",
    "global_graph",
    "init_layers",
    "cluster_attention",
    "sinkhorn",
    "classifier",
)
REFERENCE_MS = 3500.0  # authors' code, N = M = 1024, same machine class (fixture README)
MATMUL_OPS = ("aten::mm", "aten::bmm", "aten::addmm", "aten::baddbmm")
# GEMM shapes (rows, inner, out) that dominate a forward at N = M = 1024: the ceiling of what
# this machine's BLAS sustains on the model's own products.
GEMM_SHAPES = ((2048, 256, 256), (2048, 256, 512), (2048, 512, 512), (2048, 1024, 256))


def _model() -> DGCGNN:
    ckpt = FIXTURES / "dgcgnn_reference_random.ckpt"
    if ckpt.is_file():
        return load_matcher(ckpt)
    torch.manual_seed(0)
    return DGCGNN().eval()


def _inputs(size: int) -> tuple[torch.Tensor, ...]:
    """pts2d, color2d, pts3d, color3d with N = M = size; 2D rows sorted as the loader does."""
    case = FIXTURES / "case_C.npz"
    rng = np.random.default_rng(size)
    if case.is_file():
        data = np.load(case, allow_pickle=False)
        arrays = [data[k] for k in ("pts2d", "color2d", "pts3d", "color3d")]
    else:
        scale = np.array([1.2, 0.9])
        arrays = [
            (rng.random((1024, 2)) - 0.5) * scale,
            rng.random((1024, 3)) * 2 - 1,
            (rng.random((1024, 2)) - 0.5) * scale,
            rng.random((1024, 3)) * 2 - 1,
        ]
    keep2 = np.sort(rng.permutation(len(arrays[0]))[:size])  # sorted input stays sorted
    keep3 = rng.permutation(len(arrays[2]))[:size]
    picked = (arrays[0][keep2], arrays[1][keep2], arrays[2][keep3], arrays[3][keep3])
    return tuple(torch.from_numpy(np.ascontiguousarray(a, dtype=np.float32)) for a in picked)


def _precision(dtype: str) -> AbstractContextManager:
    if dtype == "bfloat16":
        return torch.autocast("cpu", dtype=torch.bfloat16)
    if dtype == "float32":
        return torch.autocast("cpu", enabled=False)
    raise ValueError(f"unknown dtype {dtype!r} (float32 or bfloat16)")


def matmul_gflop(model: DGCGNN, inputs: tuple[torch.Tensor, ...]) -> float:
    """Matmul GFLOP of one forward (torch's FlopCounterMode; counted in float32, the same
    products run under bf16 autocast)."""
    from torch.utils.flop_counter import FlopCounterMode

    with torch.inference_mode(), FlopCounterMode(display=False) as counter:
        model(*inputs)
    return counter.get_total_flops() / 1e9


def gemm_gflops(dtype: str, repeats: int = 20) -> float:
    """Best sustained GEMM rate (GFLOP/s) over :data:`GEMM_SHAPES` in ``dtype``."""
    torch_dtype = torch.bfloat16 if dtype == "bfloat16" else torch.float32
    best = 0.0
    for rows, inner, out in GEMM_SHAPES:
        a = torch.randn(rows, inner).to(torch_dtype)
        b = torch.randn(inner, out).to(torch_dtype)
        for _ in range(3):
            a @ b
        start = time.perf_counter()
        for _ in range(repeats):
            a @ b
        seconds = (time.perf_counter() - start) / repeats
        best = max(best, 2 * rows * inner * out / seconds / 1e9)
    return best


def _cpu_busy_seconds() -> float:
    """CPU seconds used by the whole machine so far (to spot other processes during a run)."""
    with open("/proc/stat") as f:
        fields = [int(v) for v in f.readline().split()[1:8]]
    return (sum(fields) - fields[3] - fields[4]) / os.sysconf("SC_CLK_TCK")


def _own_cpu_seconds() -> float:
    usage = resource.getrusage(resource.RUSAGE_SELF)
    return usage.ru_utime + usage.ru_stime


def _measure(
    size: int, dtype: str, runs: int, warmup: int, threads: int, tune_allocator: bool = True
) -> dict[str, Any]:
    """One configuration, in the current process (the worker side of :func:`run_benchmark`)."""
    torch.set_num_threads(threads)
    if tune_allocator:
        keep_freed_memory()
    model = _model()
    inputs = _inputs(size)
    gflop = matmul_gflop(model, inputs)
    with torch.inference_mode(), _precision(dtype):
        rss_before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        for _ in range(warmup):
            model(*inputs)
        times = []
        busy0, own0 = _cpu_busy_seconds(), _own_cpu_seconds()
        for _ in range(runs):
            start = time.perf_counter()
            model(*inputs)
            times.append(time.perf_counter() - start)
        foreign = (_cpu_busy_seconds() - busy0) - (_own_cpu_seconds() - own0)
        rss_after = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        with torch.profiler.profile(activities=[torch.profiler.ProfilerActivity.CPU]) as prof:
            for _ in range(runs):
                model(*inputs)
    stages_ms = {}
    for stage in STAGES:
        spans = [e.cpu_time_total for e in prof.events() if e.name == f"dgcgnn.{stage}"]
        # A stage runs once per forward, k-means three times: sum the calls of each forward.
        per_forward = np.array(spans[: runs * (len(spans) // runs)]).reshape(runs, -1).sum(1)
        stages_ms[stage] = float(np.median(per_forward)) / 1e3
    matmul_ms = sum(e.self_cpu_time_total for e in prof.key_averages() if e.key in MATMUL_OPS)
    matmul_ms /= 1e3 * runs
    gemm_rate = gemm_gflops(dtype)
    ms = np.array(times) * 1e3
    return {
        "size": size,
        "dtype": dtype,
        "threads": threads,
        "tuned_allocator": tune_allocator,
        "runs": runs,
        "median_ms": float(np.median(ms)),
        "min_ms": float(ms.min()),
        "p90_ms": float(np.percentile(ms, 90)),
        "stages_ms": stages_ms,
        "matmul_gflop": gflop,
        "matmul_ms": matmul_ms,
        "gemm_gflops": gemm_rate,
        "matmul_floor_ms": 1e3 * gflop / gemm_rate,
        "peak_extra_mib": (rss_after - rss_before) / 1024.0,
        "foreign_cpu_fraction": max(foreign, 0.0) / (threads * float(ms.sum()) / 1e3),
    }


def agreement(threads: int = 2, weights: Path | None = None) -> dict[str, dict[str, float]]:
    """bf16-autocast vs fp32 on the fixture cases: identical candidates and selected matches
    (Jaccard overlap of the pair sets) and the largest plan difference.

    ``weights`` replaces the fixture's random weights, whose decisions are all near-ties.
    """
    torch.set_num_threads(threads)
    model = load_matcher(weights) if weights else _model()
    result = {}
    for case in ("A", "B", "C"):
        path = FIXTURES / f"case_{case}.npz"
        if not path.is_file():
            continue
        data = np.load(path, allow_pickle=False)
        inputs = [torch.from_numpy(data[k]) for k in ("pts2d", "color2d", "pts3d", "color3d")]
        outs = {}
        for dtype in ("float32", "bfloat16"):
            with torch.inference_mode(), _precision(dtype):
                outs[dtype] = model(*inputs)
        a, b = outs["float32"], outs["bfloat16"]
        result[case] = {
            "candidates_jaccard": _jaccard(a["candidates"], b["candidates"]),
            "matches_jaccard": _jaccard(a["matches"], b["matches"]),
            "matches_fp32": len(a["matches"]),
            "matches_bf16": len(b["matches"]),
            "max_abs_scores_diff": float((a["scores"] - b["scores"]).abs().max()),
        }
    return result


def _jaccard(x: torch.Tensor, y: torch.Tensor) -> float:
    sx, sy = {tuple(p) for p in x.tolist()}, {tuple(p) for p in y.tolist()}
    return len(sx & sy) / len(sx | sy) if sx | sy else 1.0


def run_benchmark(
    sizes: tuple[int, ...] = (256, 512, 1024),
    runs: int = 20,
    warmup: int = 3,
    dtypes: tuple[str, ...] = ("float32", "bfloat16"),
    threads: int = 2,
    tune_allocator: bool = True,
    agreement_weights: Path | None = None,
) -> dict[str, Any]:
    """Benchmark every (size, dtype) in its own subprocess; returns machine info and results.

    ``tune_allocator`` makes the workers opt in to :func:`.allocator.keep_freed_memory`, as the
    ``dgcloc`` command does.
    """
    results = []
    for size in sizes:
        for dtype in dtypes:
            args = json.dumps([size, dtype, runs, warmup, threads, tune_allocator])
            proc = subprocess.run(
                [sys.executable, "-m", "dgcloc.performance.bench", "--worker", args],
                capture_output=True,
                text=True,
                check=True,
            )
            line = next(x for x in proc.stdout.splitlines()[::-1] if x.startswith("{"))
            results.append(json.loads(line))
    return {
        "machine": _machine(threads),
        "results": results,
        "agreement": agreement(threads),
        **(
            {"agreement_trained": agreement(threads, agreement_weights)}
            if agreement_weights
            else {}
        ),
        "reference_ms_1024": REFERENCE_MS,
    }


def _machine(threads: int) -> dict[str, Any]:
    cpu = platform.processor() or platform.machine()
    flags = ""
    if Path("/proc/cpuinfo").is_file():
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name") and cpu in ("", "x86_64"):
                cpu = line.split(":", 1)[1].strip()
            if line.startswith("flags"):
                flags = line
                break
    isa = [f for f in ("avx512f", "avx512_bf16", "amx_bf16", "amx_tile") if f in flags.split()]
    return {
        "cpu": cpu,
        "cores": os.cpu_count(),
        "threads": threads,
        "isa": isa,
        "torch": torch.__version__,
        "python": platform.python_version(),
    }


def format_table(results: dict[str, Any]) -> str:
    """Markdown table: one row per (size, dtype), stage medians and totals in ms."""
    head = [
        "N=M",
        "dtype",
        *STAGES,
        "total (median)",
        "min",
        "vs ref",
        "GFLOP",
        "matmul ms",
        "GEMM GFLOP/s",
        "matmul floor ms",
        "peak MiB",
        "busy",
    ]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in results["results"]:
        stages = [f"{r['stages_ms'][s]:.1f}" for s in STAGES]
        ratio = results["reference_ms_1024"] / r["median_ms"] if r["size"] == 1024 else None
        lines.append(
            "| "
            + " | ".join(
                [
                    str(r["size"]),
                    r["dtype"],
                    *stages,
                    f"**{r['median_ms']:.1f}**",
                    f"{r['min_ms']:.1f}",
                    f"{ratio:.1f}x" if ratio else "",
                    f"{r['matmul_gflop']:.1f}",
                    f"{r['matmul_ms']:.1f}",
                    f"{r['gemm_gflops']:.0f}",
                    f"{r['matmul_floor_ms']:.1f}",
                    f"{r['peak_extra_mib']:.0f}",
                    f"{100 * r['foreign_cpu_fraction']:.0f}%",
                ]
            )
            + " |"
        )
    for key, label in (("agreement", "fixture weights"), ("agreement_trained", "given weights")):
        for case, a in results.get(key, {}).items():
            lines.append(
                f"\nbf16 vs fp32 ({label}), case {case}: candidates "
                f"{100 * a['candidates_jaccard']:.1f}% identical, selected matches "
                f"{100 * a['matches_jaccard']:.1f}% identical "
                f"({a['matches_fp32']} fp32 / {a['matches_bf16']} bf16), "
                f"max |ΔP| {a['max_abs_scores_diff']:.2e}"
            )
    return "\n".join(lines)


def main(out_json: Path | None = None, **kwargs: Any) -> dict[str, Any]:
    """Run the benchmark, print the table and optionally write the JSON results."""
    results = run_benchmark(**kwargs)
    print(format_table(results))
    if out_json is not None:
        Path(out_json).write_text(json.dumps(results, indent=2))
    return results


if __name__ == "__main__":  # the worker side only; users run `dgcloc bench`
    parser = argparse.ArgumentParser(description="one configuration of `dgcloc bench`")
    parser.add_argument("--worker", required=True)
    print(json.dumps(_measure(*json.loads(parser.parse_args().worker))))
