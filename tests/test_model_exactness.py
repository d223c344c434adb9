"""DGC-GNN against the authors' own model: every recorded intermediate of fixture cases A/B/C.

Tolerances are those of the fixture README §7 (about 10x the spread of faithful
re-implementations); discrete decisions (labels, kNN sets, candidates) must match exactly.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from dgcloc.model import load_matcher
from dgcloc.model.intermediates import record_intermediates
from dgcloc.model.sinkhorn import augment_cost, log_sinkhorn

FIXTURES = Path(__file__).resolve().parents[1].parent / "shared" / "fixtures" / "dgcgnn_reference"
CKPT = FIXTURES / "dgcgnn_reference_random.ckpt"
CASES = ("A", "B", "C")

pytestmark = pytest.mark.skipif(not CKPT.is_file(), reason="../shared fixtures not available")

EXACT = ("coarse_labels", "hier_l1_labels", "hier_l2_labels", "candidates")
SETS = ("knn_idx", "coarse_knn_idx")
TOLERANCE = {
    "enc_pos": 1e-2,
    "enc_col": 1e-2,
    "enc_desc": 1e-2,
    "norm_desc": 1e-4,
    "coarse_centers": 2e-6,
    "cluster_feat": 2e-5,
    "gcn": 3e-3,
    "concat": 3e-3,
    "init": 5e-3,
    "hier_l1_att_out": 1e-2,
    "hier_desc": 1e-2,
    "final_desc": 2e-4,
    "ot_cost": 3e-4,
    "cls_probs": 5e-4,
    "match_probs": 5e-4,
}
INPUTS = ("pts2d", "color2d", "pts3d", "color3d")
NOT_OUTPUTS = ("gt_pairs", "rows2d", "rows3d", "rows_joint", *INPUTS)


@pytest.fixture(scope="module")
def model() -> torch.nn.Module:
    return load_matcher(CKPT)


@pytest.fixture(scope="module")
def runs(model: torch.nn.Module) -> dict[str, tuple[dict, dict]]:
    results = {}
    for case in CASES:
        ref = dict(np.load(FIXTURES / f"case_{case}.npz", allow_pickle=False))
        with torch.inference_mode():
            out = record_intermediates(model, *(torch.from_numpy(ref[k]) for k in INPUTS))
        results[case] = (ref, {k: _numpy(v) for k, v in out.items()})
    return results


def _numpy(value: object) -> np.ndarray:
    return value.numpy() if isinstance(value, torch.Tensor) else np.asarray(value)


def _stored_rows(key: str, ours: np.ndarray, ref: dict) -> np.ndarray:
    """Case C stores per-point features for a row subset only (README §4)."""
    if ours.shape[0] == ref[key].shape[0]:
        return ours
    if key == "hier_l1_att_out":
        return ours[ref["rows_joint"]]
    return ours[ref["rows2d"] if key.endswith("2d") else ref["rows3d"]]


def _keys(case: str) -> list[str]:
    if not CKPT.is_file():
        return []
    names = np.load(FIXTURES / f"case_{case}.npz").files
    return [k for k in names if k not in NOT_OUTPUTS and not k.startswith("scene")]


@pytest.mark.parametrize("case,key", [(c, k) for c in CASES for k in _keys(c)])
def test_intermediate(runs: dict, case: str, key: str) -> None:
    ref, out = runs[case]
    expected = ref[key]
    assert key in out, f"model does not report {key}"
    ours = out[key]
    if key.startswith(EXACT):
        np.testing.assert_array_equal(ours, expected)
    elif key.startswith(SETS):
        assert ours.shape == expected.shape
        assert all(set(a) == set(b) for a, b in zip(ours, expected, strict=True))
    elif key == "sinkhorn_iters":
        # Same stopping rule (‖Δu‖₂ < 1e-6). C never converges in the reference: its error sits
        # at the float32 noise floor of its update formula, so any count from 7 to 20 is right.
        assert int(ours) == int(expected) if case != "C" else 7 <= int(ours) <= 20
    elif key == "scores":
        assert np.abs(ours - expected).max() <= 2e-6
        assert np.abs(np.log(ours) - np.log(expected)).max() <= 2e-3
    else:
        ours = _stored_rows(key, ours, ref)
        tol = next(v for k, v in TOLERANCE.items() if key.startswith(k))
        assert ours.shape == expected.shape
        assert np.abs(ours - expected).max() <= tol


@pytest.mark.parametrize("case", ["A", "B"])
def test_sinkhorn_stage(model: torch.nn.Module, case: str) -> None:
    """Sinkhorn alone on the reference cost reproduces the reference plan and iteration count."""
    ref = np.load(FIXTURES / f"case_{case}.npz")
    cost = torch.from_numpy(ref["ot_cost"])[None]
    rows = torch.tensor([cost.shape[1]])
    with torch.inference_mode():
        log_p, iters = log_sinkhorn(
            augment_cost(cost, rows, model.bin_cost), rows, cost.shape[2], 0.1, 20, 1e-6
        )
    assert int(iters[0]) == int(ref["sinkhorn_iters"])
    assert np.abs(log_p[0].exp().numpy() - ref["scores"]).max() <= 2e-6
    assert np.abs(log_p[0].numpy() - np.log(ref["scores"])).max() <= 2e-3


@pytest.mark.parametrize("case", ["A", "B"])
def test_classifier_stage(model: torch.nn.Module, case: str) -> None:
    """The classifier alone on the reference descriptors and candidates."""
    from dgcloc.model.segments import Segments

    ref = np.load(FIXTURES / f"case_{case}.npz")
    cand = torch.from_numpy(ref["candidates"])
    f2 = torch.from_numpy(ref["final_desc2d"])[cand[:, 1]]
    f3 = torch.from_numpy(ref["final_desc3d"])[cand[:, 0]]
    with torch.inference_mode():
        logits = model.classifier(torch.cat([f2, f3], 1), Segments([len(cand)]))
    assert np.abs(torch.sigmoid(logits).numpy() - ref["cls_probs"]).max() <= 5e-4


@pytest.mark.parametrize("case", ["A", "B"])
def test_global_graph_stage(model: torch.nn.Module, case: str) -> None:
    """The coarse GCN alone on the reference cluster features and centres."""
    ref = np.load(FIXTURES / f"case_{case}.npz")
    for side in ("2d", "3d"):
        feats = torch.from_numpy(ref[f"cluster_feat{side}"])[None]
        centres = torch.from_numpy(ref[f"coarse_centers{side}"])[None]
        with torch.inference_mode():
            glob, knn = model.global_graph(feats, centres)
        assert np.abs(glob[0].numpy() - ref[f"gcn{side}"]).max() <= 3e-3
        assert all(
            set(a) == set(b)
            for a, b in zip(knn[0].numpy(), ref[f"coarse_knn_idx{side}"], strict=True)
        )


@pytest.mark.parametrize("case", ["A", "B"])
def test_hierarchical_stage(model: torch.nn.Module, case: str) -> None:
    """Cluster attention alone on the reference output of the initial layers."""
    from dgcloc.model.segments import Segments

    ref = np.load(FIXTURES / f"case_{case}.npz")
    joint = torch.cat(
        [torch.from_numpy(ref["init3_cross_desc2d"]), torch.from_numpy(ref["init3_cross_desc3d"])]
    )
    with torch.inference_mode():
        out = model.hierarchical(joint, Segments([joint.shape[0]]))
    np.testing.assert_array_equal(out.level1_labels.numpy(), ref["hier_l1_labels"])
    np.testing.assert_array_equal(out.level2_labels.numpy(), ref["hier_l2_labels"])
    assert np.abs(out.level1_out.numpy() - ref["hier_l1_att_out"]).max() <= 1e-2
    hier = np.concatenate([ref["hier_desc2d"], ref["hier_desc3d"]])
    assert np.abs(out.features.numpy() - hier).max() <= 1e-2
