"""The speed benchmark and the allocator opt-in (``dgcloc.performance``).

Durations are measured, never asserted: they depend on the machine and its load.
"""

from __future__ import annotations

import pytest

from dgcloc.model import DGCGNN
from dgcloc.performance import allocator, bench


def test_benchmark_smoke() -> None:
    """The benchmark's worker and table run (tiny size, in-process) and report every field."""
    row = bench._measure(64, "bfloat16", runs=2, warmup=1, threads=1, tune_allocator=False)
    assert set(row["stages_ms"]) == set(bench.STAGES)
    assert row["size"] == 64 and row["dtype"] == "bfloat16" and not row["tuned_allocator"]
    assert row["matmul_floor_ms"] == pytest.approx(1e3 * row["matmul_gflop"] / row["gemm_gflops"])
    table = bench.format_table(
        {"results": [row], "agreement": {}, "reference_ms_1024": bench.REFERENCE_MS}
    )
    assert "bfloat16" in table and "encoders" in table


def test_matmul_flops_scale_with_points() -> None:
    """The FLOP count the benchmark's floor rests on: per-point layers dominate, so doubling
    N = M doubles it (plus the quadratic OT cost); it is independent of the weight values."""
    model = DGCGNN().eval()
    small = bench.matmul_gflop(model, bench._inputs(128))
    large = bench.matmul_gflop(model, bench._inputs(256))
    assert 1.9 < large / small < 2.3


def test_keep_freed_memory_is_idempotent() -> None:
    first = allocator.keep_freed_memory()
    assert isinstance(first, bool) and allocator.keep_freed_memory() is first
