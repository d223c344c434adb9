"""Fast unit tests of the DGC-GNN model: ablations, permutations, tiny inputs, batching, the match
threshold, gradients, losses."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from dgcloc.model import DGCGNN, MATCH_THRESHOLD, DGCGNNConfig
from dgcloc.model.coarse_graph import SinusoidalEmbedding, centre_knn
from dgcloc.model.intermediates import record_intermediates
from dgcloc.model.losses import (
    assignment_mask,
    classifier_loss,
    ot_loss,
)
from dgcloc.model.matching import mutual_candidates


@pytest.fixture(autouse=True, scope="module")
def _one_thread() -> object:
    """These problems are tiny: one thread avoids OpenMP barrier stalls on a busy machine."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def _points(n: int, gen: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
    pts = (torch.rand(n, 2, generator=gen) - 0.5) * torch.tensor([1.2, 0.9])
    col = torch.rand(n, 3, generator=gen) * 2 - 1
    return pts, col


def _scene(n: int, m: int, seed: int = 0) -> tuple[torch.Tensor, ...]:
    gen = torch.Generator().manual_seed(seed)
    return (*_points(n, gen), *_points(m, gen))


@pytest.fixture(scope="module")
def model() -> DGCGNN:
    torch.manual_seed(0)
    return DGCGNN().eval()


def _run(model: DGCGNN, *inputs: torch.Tensor, **kw: float) -> dict:
    with torch.inference_mode():
        return model(*inputs, **kw)


def _record(model: DGCGNN, *inputs: torch.Tensor) -> dict:
    """Outputs plus the fixture-named intermediates (forward hooks)."""
    with torch.inference_mode():
        return record_intermediates(model, *inputs)


# --------------------------------------------------------------------------- configuration


def test_parameter_counts_match_spec() -> None:
    """Spec §6: 5,653,122 parameters for [s, c, s, c]; 4,996,738 with GoMatch's [s, c, s]."""
    count = lambda cfg: sum(p.numel() for p in DGCGNN(cfg).parameters())  # noqa: E731
    assert count(DGCGNNConfig()) == 5_653_122
    assert count(DGCGNNConfig(att_layers=("self", "cross", "self"))) == 4_996_738


def test_config_round_trip_and_validation() -> None:
    cfg = DGCGNNConfig.gomatch()
    assert DGCGNNConfig.from_dict(dataclasses.asdict(cfg)) == cfg
    assert DGCGNNConfig.from_dict({"att_layers": ["self", "cross"]}).att_layers == ("self", "cross")
    with pytest.raises(ValueError):
        DGCGNNConfig(global_embedding="bogus")
    with pytest.raises(ValueError):
        DGCGNNConfig(att_layers=("self", "attn"))
    with pytest.raises(ValueError):
        DGCGNNConfig.from_dict({"no_such_field": 1})


@pytest.mark.parametrize(
    "cfg",
    [
        DGCGNNConfig.gomatch(),
        DGCGNNConfig(use_color=False),
        DGCGNNConfig(global_embedding="off"),
        DGCGNNConfig(global_embedding="cluster_label"),
        DGCGNNConfig(use_angular=False),
        DGCGNNConfig(use_cluster_attention=False),
    ],
    ids=["gomatch", "no-color", "no-global", "label", "no-angular", "no-cluster-att"],
)
def test_ablations_run(cfg: DGCGNNConfig) -> None:
    torch.manual_seed(0)
    out = _run(DGCGNN(cfg).eval(), *_scene(40, 50))
    assert out["scores"].shape == (51, 41)
    assert torch.isfinite(out["scores"]).all()
    assert abs(float(out["scores"].sum()) - 1.0) < 1e-3


def _assert_same_outputs(a: dict, b: dict) -> None:
    for key, value in a.items():
        assert torch.equal(value, b[key]) if isinstance(value, torch.Tensor) else value == b[key]


@pytest.mark.parametrize("use_color", [True, False])
def test_use_color_decides_whether_colours_matter(use_color: bool) -> None:
    """Without the colour encoder, shuffled or fresh colours change no output bit; with it, the
    plan moves."""
    torch.manual_seed(0)
    model = DGCGNN(DGCGNNConfig(use_color=use_color)).eval()
    pts2d, col2d, pts3d, col3d = _scene(40, 50)
    ref = _run(model, pts2d, col2d, pts3d, col3d)
    gen = torch.Generator().manual_seed(1)
    shuffled = (col2d[torch.randperm(40, generator=gen)], col3d[torch.randperm(50, generator=gen)])
    fresh = (_points(40, gen)[1], _points(50, gen)[1])
    for new2d, new3d in (shuffled, fresh):
        out = _run(model, pts2d, new2d, pts3d, new3d)
        if use_color:
            assert (out["scores"] - ref["scores"]).abs().max() > 1e-5
        else:
            _assert_same_outputs(out, ref)


def test_gomatch_preset_has_no_order_dependence() -> None:
    """GoMatch-like: no colour, no k-means (no global graph, no cluster attention) and no L2
    normalisation, so any permutation of either side, seed rows included, permutes the outputs
    (here with other colours, too)."""
    torch.manual_seed(0)
    model = DGCGNN(DGCGNNConfig.gomatch()).eval()
    n, m = 60, 70
    pts2d, col2d, pts3d, col3d = _scene(n, m, seed=2)
    ref = _record(model, pts2d, col2d, pts3d, col3d)
    assert not any(k.startswith(("coarse", "hier")) for k in ref)
    assert torch.equal(ref["norm_desc2d"], ref["enc_desc2d"])
    gen = torch.Generator().manual_seed(3)
    p2, p3 = torch.randperm(n, generator=gen), torch.randperm(m, generator=gen)
    out = _run(model, pts2d[p2], -col2d[p2], pts3d[p3], col3d[p3].flip(1))
    torch.testing.assert_close(
        out["scores"][:m, :n], ref["scores"][p3][:, p2], rtol=1e-4, atol=1e-7
    )
    ours = _probs_by_pair(out, p3, p2)
    theirs = _probs_by_pair(ref, torch.arange(m), torch.arange(n))
    assert ours.keys() == theirs.keys()
    for pair, prob in theirs.items():
        assert ours[pair] == pytest.approx(prob, abs=1e-5)


def test_without_global_embedding_the_features_are_local_only() -> None:
    torch.manual_seed(0)
    cfg = DGCGNNConfig(global_embedding="off")
    out = _record(DGCGNN(cfg).eval(), *_scene(40, 50))
    assert not any(k.startswith(("coarse", "gcn", "cluster_feat")) for k in out)
    assert torch.equal(out["concat2d"], out["norm_desc2d"])
    assert out["final_desc3d"].shape == (50, cfg.feature_dim)


def test_cluster_label_embedding_is_the_encoded_coarse_label() -> None:
    """The "G.Label" ablation: the global half of each point is the sinusoid of its label."""
    torch.manual_seed(0)
    cfg = DGCGNNConfig(global_embedding="cluster_label")
    out = _record(DGCGNN(cfg).eval(), *_scene(40, 50))
    embed = SinusoidalEmbedding(cfg.pe_dim)
    for side in ("2d", "3d"):
        local, glob = out[f"concat{side}"].split([cfg.feature_dim, cfg.pe_dim], dim=1)
        assert torch.equal(local, out[f"norm_desc{side}"])
        assert torch.equal(glob, embed(out[f"coarse_labels{side}"]))
    assert "gcn2d" not in out


@pytest.mark.parametrize("use_angular", [True, False])
def test_use_angular_decides_whether_centre_angles_matter(use_angular: bool) -> None:
    """Moving the cluster centres without changing their kNN graph changes only the angular
    term: the coarse graph's output moves with it on, and stays bit-identical with it off."""
    torch.manual_seed(0)
    graph = DGCGNN(DGCGNNConfig(use_angular=use_angular)).eval().global_graph
    gen = torch.Generator().manual_seed(4)
    feats = torch.randn(1, 10, 128, generator=gen)
    centres = torch.rand(1, 10, 2, generator=gen)
    moved = centres + 1e-3 * torch.randn(1, 10, 2, generator=gen)
    assert torch.equal(centre_knn(centres, 4, 1e-12), centre_knn(moved, 4, 1e-12))
    with torch.inference_mode():
        (ref, _), (out, _) = graph(feats, centres), graph(feats, moved)
    if use_angular:
        assert (out - ref).abs().max() > 1e-6
    else:
        assert torch.equal(out, ref)


@pytest.mark.parametrize("use_cluster_attention", [True, False])
def test_use_cluster_attention_decides_whether_features_change_after_the_initial_layers(
    use_cluster_attention: bool,
) -> None:
    torch.manual_seed(0)
    model = DGCGNN(DGCGNNConfig(use_cluster_attention=use_cluster_attention)).eval()
    out = _record(model, *_scene(60, 70))
    last = f"init{len(model.cfg.att_layers) - 1}_cross_desc"
    assert ("hier_l1_labels" in out) == use_cluster_attention
    for side in ("2d", "3d"):
        plain = torch.nn.functional.normalize(out[last + side], dim=1)
        unchanged = torch.allclose(out[f"final_desc{side}"], plain)
        assert unchanged == (not use_cluster_attention)


# --------------------------------------------------------------------------- permutations


def _last_seed_rows(out: dict, n: int) -> tuple[int, int]:
    """Largest 2D and 3D row index that seeds a k-means (coarse: rows < 10; hierarchical level 1:
    joint rows < 4; level 2: the first two rows of every group with more than 20 members)."""
    l1, l2 = out["hier_l1_labels"].numpy(), out["hier_l2_labels"].numpy()
    last2d, last3d = 9, 9
    for group in np.unique(l1):
        members = np.flatnonzero(l1 == group)
        if l2[members[0]] < 0:
            continue
        for row in members[:2]:
            if row < n:
                last2d = max(last2d, int(row))
            else:
                last3d = max(last3d, int(row) - n)
    return last2d, last3d


def test_permutation_equivariance_with_fixed_seeds(model: DGCGNN) -> None:
    """Permuting rows *after* every k-means seed permutes all outputs accordingly.

    Seeds are the first 10 rows per side (coarse), the first 4 joint rows (hierarchical level 1)
    and each group's first two rows (level 2). Rows after the last seed of a side can be shuffled
    freely: no seed changes, and all other operations are symmetric set functions. Equality
    holds up to float summation order.
    """
    n, m = 150, 140
    pts2d, col2d, pts3d, col3d = _scene(n, m, seed=3)
    ref = _record(model, pts2d, col2d, pts3d, col3d)
    last2d, last3d = _last_seed_rows(ref, n)
    assert last2d < n - 20 and last3d < m - 20
    gen = torch.Generator().manual_seed(1)
    p2 = torch.cat(
        [torch.arange(last2d + 1), last2d + 1 + torch.randperm(n - last2d - 1, generator=gen)]
    )
    p3 = torch.cat(
        [torch.arange(last3d + 1), last3d + 1 + torch.randperm(m - last3d - 1, generator=gen)]
    )
    out = _record(model, pts2d[p2], col2d[p2], pts3d[p3], col3d[p3])

    assert torch.equal(out["coarse_labels2d"], ref["coarse_labels2d"][p2])
    assert torch.equal(out["coarse_labels3d"], ref["coarse_labels3d"][p3])
    assert torch.equal(out["hier_l1_labels"], ref["hier_l1_labels"][torch.cat([p2, n + p3])])
    torch.testing.assert_close(
        out["scores"][:m, :n], ref["scores"][p3][:, p2], rtol=1e-4, atol=1e-7
    )
    ours = _probs_by_pair(out, p3, p2)
    theirs = _probs_by_pair(ref, torch.arange(m), torch.arange(n))
    assert ours.keys() == theirs.keys()
    for pair, prob in theirs.items():
        assert ours[pair] == pytest.approx(prob, abs=1e-5)


def _probs_by_pair(out: dict, p3: torch.Tensor, p2: torch.Tensor) -> dict[tuple[int, int], float]:
    """Classifier probability per candidate, keyed by the candidate's original row indices."""
    pairs = zip(out["candidates"].tolist(), out["cls_probs"].tolist(), strict=True)
    return {(int(p3[a]), int(p2[b])): prob for (a, b), prob in pairs}


def test_permuting_seed_rows_changes_the_result(model: DGCGNN) -> None:
    """k-means seeds on the first rows, so moving those rows is *not* an equivariance."""
    n, m = 120, 120
    pts2d, col2d, pts3d, col3d = _scene(n, m, seed=4)
    ref = _run(model, pts2d, col2d, pts3d, col3d)
    flip = torch.arange(n - 1, -1, -1)
    out = _run(model, pts2d[flip], col2d[flip], pts3d, col3d)
    assert (out["scores"][:m, :n] - ref["scores"][:m, flip]).abs().max() > 1e-5


# --------------------------------------------------------------------------- degenerate inputs


@pytest.mark.parametrize("n,m", [(0, 30), (30, 0), (0, 0), (1, 1), (2, 3), (5, 12), (12, 4)])
def test_tiny_and_empty_inputs(model: DGCGNN, n: int, m: int) -> None:
    out = _run(model, *_scene(n, m, seed=5))
    assert out["scores"].shape == (m + 1, n + 1)
    assert out["match_probs"].shape == (m + 1, n + 1)
    assert out["candidates"].shape[1] == 2 and out["matches"].shape[1] == 2
    assert out["cls_probs"].shape == (len(out["candidates"]),)
    if n == 0 or m == 0:
        assert len(out["candidates"]) == 0 and len(out["matches"]) == 0
        assert (out["match_probs"] == -1).all()
    else:
        assert torch.isfinite(out["scores"]).all()
        assert len(out["candidates"]) > 0  # few mutual pairs: the union fallback kicks in


def test_mutual_candidates_fallback() -> None:
    eye = torch.eye(6)
    scores = torch.zeros(1, 7, 7)
    scores[0, :6, :6] = eye + 0.01 * torch.arange(6.0)  # 6 mutual pairs on the diagonal
    got = mutual_candidates(scores, torch.tensor([6]), 6, fallback=4)
    assert got[:, 1:].tolist() == [[i, i] for i in range(6)]
    # Three rows all prefer column 0: one mutual pair only -> union of row and column argmaxes.
    scores = torch.zeros(1, 4, 4)
    scores[0, :3, :3] = torch.tensor([[0.9, 0.1, 0.0], [0.8, 0.0, 0.1], [0.7, 0.2, 0.0]])
    got = mutual_candidates(scores, torch.tensor([3]), 3, fallback=4)
    assert got[:, 1:].tolist() == [[0, 0], [1, 0], [1, 2], [2, 0], [2, 1]]


def _mutual_reference(plan: np.ndarray, fallback: int = 4) -> list[list[int]]:
    """The reference's numpy mutual_assignment + torch.where, on a plan without dustbins."""
    rows = np.zeros(plan.shape, dtype=bool)
    rows[np.arange(plan.shape[0]), plan.argmax(1)] = True
    cols = np.zeros(plan.shape, dtype=bool)
    cols[plan.argmax(0), np.arange(plan.shape[1])] = True
    mask = rows & cols
    if mask.sum() <= fallback:
        mask = rows | cols
    return np.stack(np.nonzero(mask), 1).tolist()


@pytest.mark.parametrize("m,n", [(3, 2), (5, 5), (40, 30), (200, 260)])
def test_mutual_candidates_match_the_reference_rule(m: int, n: int) -> None:
    gen = torch.Generator().manual_seed(m * n)
    plans = [torch.rand(m, n, generator=gen), torch.randint(0, 3, (m, n), generator=gen).float()]
    for plan in plans:  # the second one is full of ties
        scores = torch.zeros(1, m + 1, n + 1)
        scores[0, :m, :n] = plan
        got = mutual_candidates(scores, torch.tensor([m]), n, fallback=4)
        assert got[:, 1:].tolist() == _mutual_reference(plan.numpy())
    # batched with padding: sample 0 is the last plan, sample 1 a smaller one
    small = torch.rand(2, n, generator=gen)
    batch = torch.zeros(2, m + 1, n + 1)
    batch[0, :m, :n], batch[1, :2, :n] = plan, small
    got = mutual_candidates(batch, torch.tensor([m, 2]), n, fallback=4)
    expect = [[0, *p] for p in _mutual_reference(plan.numpy())]
    expect += [[1, *p] for p in _mutual_reference(small.numpy())]
    assert got.tolist() == expect


# --------------------------------------------------------------------------- match threshold


def test_match_threshold_is_given_at_inference(model: DGCGNN) -> None:
    """``matches`` are the candidates whose probability exceeds the call's threshold; the
    default is MATCH_THRESHOLD."""
    scene = _scene(80, 90, seed=6)
    thresholds = (0.0, 0.3, MATCH_THRESHOLD, 0.7, 1.0)
    outs = {t: _run(model, *scene, match_threshold=t) for t in thresholds}
    for threshold, out in outs.items():
        keep = out["cls_probs"] > threshold
        assert torch.equal(out["matches"], out["candidates"][keep])
        assert torch.equal(out["match_scores"], out["cls_probs"][keep])
    counts = [len(out["matches"]) for out in outs.values()]
    assert counts[0] == len(outs[0.0]["candidates"]) > counts[2] > 0 and counts[-1] == 0
    assert torch.equal(_run(model, *scene)["matches"], outs[MATCH_THRESHOLD]["matches"])


# --------------------------------------------------------------------------- batching


def test_batched_equals_single(model: DGCGNN) -> None:
    n = 90
    gen = torch.Generator().manual_seed(7)
    pts2d, col2d = _points(n, gen)
    sides = [_points(m, gen) for m in (70, 130, 6, 0)]
    batch = _run_batch(model, pts2d, col2d, [p for p, _ in sides], [c for _, c in sides])
    padded = torch.zeros(len(sides), 130, 2), torch.zeros(len(sides), 130, 3)
    mask = torch.zeros(len(sides), 130, dtype=torch.bool)
    for b, (p, c) in enumerate(sides):
        padded[0][b, : len(p)], padded[1][b, : len(p)], mask[b, : len(p)] = p, c, True
    masked = _run_batch(model, pts2d, col2d, *padded, mask3d=mask)
    for (p, c), got, got_masked in zip(sides, batch, masked, strict=True):
        single = _run(model, pts2d, col2d, p, c)
        for out in (got, got_masked):
            assert torch.equal(out["candidates"], single["candidates"])
            assert out["sinkhorn_iters"] == single["sinkhorn_iters"]
            torch.testing.assert_close(out["scores"], single["scores"], rtol=1e-4, atol=1e-7)
            torch.testing.assert_close(out["cls_probs"], single["cls_probs"], rtol=0, atol=1e-5)


def _run_batch(model: DGCGNN, *args: torch.Tensor | list, **kw: torch.Tensor) -> list[dict]:
    with torch.inference_mode():
        return model.forward_batch(*args, **kw)


# --------------------------------------------------------------------------- training


def _toy_problem(n: int = 48, seed: int = 11) -> tuple[tuple[torch.Tensor, ...], torch.Tensor]:
    """3D = a shuffled, slightly perturbed copy of 2/3 of the 2D points, plus outliers."""
    gen = torch.Generator().manual_seed(seed)
    pts2d, col2d = _points(n, gen)
    inl = 2 * n // 3
    take = torch.randperm(n, generator=gen)[:inl]
    out_pts, out_col = _points(n - inl, gen)
    pts3d = torch.cat([pts2d[take] + 1e-3 * torch.randn(inl, 2, generator=gen), out_pts])
    col3d = torch.cat([col2d[take], out_col])
    order = torch.randperm(n, generator=gen)
    pts3d, col3d = pts3d[order], col3d[order]
    i3d = torch.argsort(order)[:inl]
    return (pts2d, col2d, pts3d, col3d), torch.stack([i3d, take], 1)


def _labels(candidates: torch.Tensor, gt: torch.Tensor) -> torch.Tensor:
    truth = {tuple(p) for p in gt.tolist()}
    return torch.tensor([tuple(c) in truth for c in candidates.tolist()], dtype=torch.bool)


def test_gradients_reach_every_stage() -> None:
    torch.manual_seed(0)
    model = DGCGNN().train()
    inputs, gt = _toy_problem()
    out = model(*inputs)
    mask = assignment_mask(gt, *(s - 1 for s in out["log_scores"].shape))
    loss = ot_loss(out["log_scores"], mask) + classifier_loss(out["cls_logits"],
                                                              _labels(out["candidates"], gt))
    loss.backward()
    for name in (
        "pos_encoder.input.weight",
        "color_encoder.blocks.3.conv2.weight",
        "global_graph.q.weight",
        "global_graph.angle_proj.weight",
        "init_layers.0.conv1.weight",
        "init_layers.1.q_proj.weight",
        "init_layers.3.mlp.2.weight",
        "hierarchical.level1.q_proj.weight",
        "hierarchical.level2.v_proj.weight",
        "bin_cost",
        "classifier.head.weight",
    ):
        grad = model.get_parameter(name).grad
        assert grad is not None and torch.isfinite(grad).all() and grad.abs().sum() > 0, name


def test_adam_steps_reduce_the_ot_loss() -> None:
    torch.manual_seed(0)
    model = DGCGNN().train()
    inputs, gt = _toy_problem()
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    mask = assignment_mask(gt, inputs[2].shape[0], inputs[0].shape[0])
    losses = []
    for _ in range(12):
        out = model(*inputs)
        loss = ot_loss(out["log_scores"], mask)
        opt.zero_grad()
        (loss + classifier_loss(out["cls_logits"], _labels(out["candidates"], gt))).backward()
        opt.step()
        losses.append(float(loss.detach()))
    assert losses[-1] < losses[0] - 0.05, losses


# --------------------------------------------------------------------------- losses


def test_assignment_mask_and_ot_loss_by_hand() -> None:
    mask = assignment_mask(torch.tensor([[0, 1], [2, 0]]), num3d=3, num2d=2)
    expected = torch.tensor(
        [[0, 1, 0], [0, 0, 1], [1, 0, 0], [0, 0, 0]], dtype=torch.bool
    )  # 3D row 1 and no 2D column are unmatched; the corner stays 0
    assert torch.equal(mask, expected)
    log_p = torch.log(torch.arange(1.0, 13.0).view(4, 3) / 78.0)
    want = -(log_p[0, 1] + log_p[1, 2] + log_p[2, 0]) / 3
    assert float(ot_loss(log_p, mask)) == pytest.approx(float(want))


def test_classifier_loss_weights_positives() -> None:
    logits = torch.tensor([2.0, -1.0, 0.5, -3.0])
    labels = torch.tensor([True, False, False, False])
    p = torch.sigmoid(logits)
    want = -(3 * torch.log(p[0]) + torch.log(1 - p[1:]).sum()) / 4
    assert float(classifier_loss(logits, labels)) == pytest.approx(float(want), rel=1e-6)
    assert float(classifier_loss(logits, torch.zeros(4, dtype=torch.bool))) == 0.0
