"""Every fused or closed-form kernel of the model against a plain, obviously correct reference.

The kernels rewrite the reference's computations for speed (packed sets, fused weights, sums
instead of edge tensors, matrix-vector products instead of elementwise passes). Each reference
below is the textbook form, one set or group at a time, so the kernels are checked on random
inputs and edge cases without ``../shared``.
"""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F
from torch import Tensor

from dgcloc.model.edgeconv import EdgeConv, edge_block
from dgcloc.model.encoders import PointResNet, run_together
from dgcloc.model.graph import NeighbourGraph, knn_graph
from dgcloc.model.kmeans import kmeans
from dgcloc.model.linear_attention import LoFTRLayer, linear_attention
from dgcloc.model.segments import CHUNK, Segments, instance_norm
from dgcloc.model.sinkhorn import augment_cost, log_sinkhorn, pairwise_l2

EPS = 1e-5
SLOPE = 0.2
# Set sizes: uniform and ragged layouts; sets with at most k points, a single point, none.
RAGGED = [37, 0, 1, 4, 12, 25]
UNIFORM = [20, 20, 20]


@pytest.fixture(autouse=True)
def _seeded() -> None:
    torch.manual_seed(0)


def _norm(x: Tensor) -> Tensor:
    """InstanceNorm without affine parameters over dim 0 (biased variance), of one set."""
    return (x - x.mean(0)) / torch.sqrt(x.var(0, unbiased=False) + EPS)


def _sets(x: Tensor, segs: Segments) -> list[tuple[int, Tensor]]:
    return [(s, part) for s, part in zip(segs.starts, segs.split(x), strict=True) if len(part)]


# --------------------------------------------------------------------------- instance norm


@pytest.mark.parametrize("lengths", [RAGGED, UNIFORM, [50]], ids=["ragged", "uniform", "one"])
def test_instance_norm_matches_torch_per_set(lengths: list[int]) -> None:
    segs = Segments(lengths)
    x = torch.randn(segs.total, 16) * 3 + 1
    got = instance_norm(x, segs, EPS)
    assert got.shape == x.shape
    for start, part in _sets(x, segs):
        rows = got[start : start + len(part)]
        if len(part) == 1:  # torch's InstanceNorm refuses one element; it normalises to 0
            assert torch.equal(rows, torch.zeros_like(rows))
        else:
            want = F.instance_norm(part.t()[None], eps=EPS)[0].t()
            torch.testing.assert_close(rows, want, rtol=1e-5, atol=1e-5)


# --------------------------------------------------------------------------- kNN graph + EdgeConv


def _graph(lengths: list[int], k: int = 10) -> tuple[Tensor, NeighbourGraph]:
    segs = Segments(lengths)
    coords = torch.rand(segs.total, 2)
    return coords, knn_graph(coords, segs, k, 1e-12)


def test_knn_graph_is_the_brute_force_neighbourhood() -> None:
    """k = min(10, n − 1) nearest other points per set; a single point is its own neighbour."""
    coords, graph = _graph(RAGGED)
    for start, part in _sets(coords, graph.segs):
        n = len(part)
        k = min(10, n - 1) if n > 1 else 1
        dist = torch.cdist(part, part).fill_diagonal_(float("inf") if n > 1 else 0.0)
        want = dist.argsort(1)[:, :k]
        for i in range(n):
            assert int(graph.k[start + i]) == k
            assert set(graph.local[start + i, :k].tolist()) == set(want[i].tolist())


def _edge_block_reference(x: Tensor, weight: Tensor, graph: NeighbourGraph) -> Tensor:
    """DGCNN's layer, one set at a time: the (n, k, 2C) edge tensor [x_i ‖ x_j − x_i], a 1x1
    conv, InstanceNorm2d over the n × k grid, LeakyReLU, max over the k neighbours."""
    out = torch.zeros(x.shape[0], weight.shape[0])
    for start, part in _sets(x, graph.segs):
        n = len(part)
        k = int(graph.k[start])
        nbr = graph.local[start : start + n, :k]
        centre = part[:, None, :].expand(-1, k, -1)
        edges = torch.cat([centre, part[nbr] - centre], dim=-1) @ weight.t()
        grid = _norm(edges.reshape(n * k, -1)).view(n, k, -1)
        out[start : start + n] = F.leaky_relu(grid, SLOPE).amax(1)
    return out


@pytest.mark.parametrize("lengths", [RAGGED, UNIFORM], ids=["ragged", "uniform"])
@pytest.mark.parametrize("grad", [False, True], ids=["no-grad", "grad"])
def test_edge_block_matches_the_edge_tensor(lengths: list[int], grad: bool) -> None:
    _, graph = _graph(lengths)
    x = torch.randn(graph.segs.total, 8)
    weight = torch.randn(12, 16) / 4
    with torch.set_grad_enabled(grad):
        got = edge_block(x, weight, graph, EPS, SLOPE)
    torch.testing.assert_close(got, _edge_block_reference(x, weight, graph), rtol=1e-4, atol=1e-4)


def test_edge_block_gradients_match_the_edge_tensor() -> None:
    _, graph = _graph(RAGGED)
    x = torch.randn(graph.segs.total, 8)
    weight = torch.randn(12, 16) / 4
    upstream = torch.randn(graph.segs.total, 12)
    grads = []
    for use_kernel in (True, False):
        a, w = x.clone().requires_grad_(), weight.clone().requires_grad_()
        if use_kernel:
            out = edge_block(a, w, graph, EPS, SLOPE)
        else:
            out = _edge_block_reference(a, w, graph)
        (out * upstream).sum().backward()
        grads.append((a.grad, w.grad))
    for got, want in zip(*grads, strict=True):
        torch.testing.assert_close(got, want, rtol=1e-3, atol=1e-3)


def test_edge_conv_matches_the_plain_stack() -> None:
    """x1 = block(x), x2 = block(x1) on the same graph, then LReLU(IN(W3 [x ‖ x1 ‖ x2]))."""
    _, graph = _graph(RAGGED)
    layer = EdgeConv(8, EPS, SLOPE)
    x = torch.randn(graph.segs.total, 8)
    with torch.no_grad():
        got = layer(x, graph)
        x1 = _edge_block_reference(x, layer.conv1.weight, graph)
        x2 = _edge_block_reference(x1, layer.conv2.weight, graph)
        x3 = torch.cat([x, x1, x2], dim=1) @ layer.conv3.weight.t()
        want = torch.zeros_like(got)
        for start, part in _sets(x3, graph.segs):
            want[start : start + len(part)] = F.leaky_relu(_norm(part), SLOPE)
    torch.testing.assert_close(got, want, rtol=1e-4, atol=1e-4)


# --------------------------------------------------------------------------- encoders


def _point_resnet_reference(net: PointResNet, x: Tensor) -> Tensor:
    """One set through the unfused network, every bias included: input; per block pre → conv1 →
    IN → conv2 → IN → ReLU → + block input."""
    h = net.input(x)
    for block in net.blocks:
        y = _norm(block.conv2(_norm(block.conv1(block.pre(h)))))
        h = h + torch.relu(y)
    return h


def _randomise_biases(net: PointResNet) -> None:
    """Non-zero biases everywhere, so the test sees that the fused kernel may drop them."""
    with torch.no_grad():
        for name, param in net.named_parameters():
            if name.endswith("bias"):
                param.normal_(0, 0.5)


@pytest.mark.parametrize("lengths", [RAGGED, UNIFORM], ids=["ragged", "uniform"])
def test_fused_encoders_match_the_unfused_networks(lengths: list[int]) -> None:
    """The fused pre·conv1 weight, the dropped biases and two networks run as one batched
    network give each network's own output on each set. The tolerance is float32 rounding of
    the fused weight, amplified by the instance norms of a 2-D input (≤ 5e-4 on values up to
    8); a wrong layer order, a lost bias that mattered or a missing ReLU is off by O(1)."""
    segs = Segments(lengths)
    nets = [PointResNet(2, 32, 3, EPS), PointResNet(3, 32, 3, EPS)]
    for net in nets:
        _randomise_biases(net)
    inputs = [torch.rand(segs.total, 2) - 0.5, torch.rand(segs.total, 3) * 2 - 1]
    with torch.no_grad():
        together = run_together(nets, inputs, segs)
        alone = [net(inp, segs) for net, inp in zip(nets, inputs, strict=True)]
        for net, inp, got, got_alone in zip(nets, inputs, together, alone, strict=True):
            assert got.shape == (segs.total, 32)
            for start, part in _sets(inp, segs):
                want = _point_resnet_reference(net, part)
                rows = slice(start, start + len(part))
                torch.testing.assert_close(got[rows], want, rtol=1e-3, atol=2e-3)
                torch.testing.assert_close(got_alone[rows], want, rtol=1e-3, atol=2e-3)


# --------------------------------------------------------------------------- linear attention


def _phi(x: Tensor) -> Tensor:
    return F.elu(x) + 1


def _linear_attention_reference(
    q: Tensor, k: Tensor, v: Tensor, q_groups: Tensor, kv_groups: Tensor, num_groups: int
) -> Tensor:
    """Per group, the explicit (L, S) weights φ(q_l)·φ(k_s): Σ_s w_ls v_s / (Σ_s w_ls + 1e-6)."""
    out = torch.zeros(q.shape[0], q.shape[1], v.shape[2])
    for group in range(num_groups):
        rows, keys = q_groups == group, kv_groups == group
        weights = torch.einsum("lhd,shd->lhs", _phi(q[rows]), _phi(k[keys]))
        num = torch.einsum("lhs,she->lhe", weights, v[keys])
        out[rows] = num / (weights.sum(-1, keepdim=True) + 1e-6)
    return out


def _qkv(rows_q: int, rows_kv: int) -> tuple[Tensor, Tensor, Tensor]:
    return torch.randn(rows_q, 4, 8), torch.randn(rows_kv, 4, 8), torch.randn(rows_kv, 4, 6)


def test_linear_attention_over_all_rows() -> None:
    q, k, v = _qkv(70, 90)
    got = linear_attention(q, k, v, 1e-6)
    want = _linear_attention_reference(q, k, v, torch.zeros(70, dtype=torch.long),
                                       torch.zeros(90, dtype=torch.long), 1)
    torch.testing.assert_close(got, want, rtol=1e-4, atol=1e-5)


def test_grouped_linear_attention_matches_the_dense_weights() -> None:
    """Shuffled group ids; a group longer than two chunks, empty groups, a group of one row, a
    group with queries but no keys (its output is 0) and one with keys but no queries."""
    q_sizes = [3 * CHUNK + 5, 0, 1, 17, 9, 0]
    kv_sizes = [2 * CHUNK - 1, 0, 1, 0, 30, 12]
    q_groups = torch.repeat_interleave(torch.arange(6), torch.tensor(q_sizes))
    kv_groups = torch.repeat_interleave(torch.arange(6), torch.tensor(kv_sizes))
    q_groups = q_groups[torch.randperm(len(q_groups))]
    kv_groups = kv_groups[torch.randperm(len(kv_groups))]
    q, k, v = _qkv(len(q_groups), len(kv_groups))
    got = linear_attention(q, k, v, 1e-6, q_groups, kv_groups, 6)
    want = _linear_attention_reference(q, k, v, q_groups, kv_groups, 6)
    torch.testing.assert_close(got, want, rtol=1e-4, atol=1e-5)
    assert torch.equal(got[q_groups == 3], torch.zeros_like(got[q_groups == 3]))


def test_grouped_self_attention_matches_the_dense_weights() -> None:
    """The same group tensor for queries and keys (the hierarchical case) shares the chunks."""
    groups = torch.randint(0, 5, (300,))
    q, k, v = _qkv(300, 300)
    got = linear_attention(q, k, v, 1e-6, groups, groups, 5)
    torch.testing.assert_close(
        got, _linear_attention_reference(q, k, v, groups, groups, 5), rtol=1e-4, atol=1e-5
    )


@pytest.mark.parametrize("same_source", [True, False], ids=["self", "cross"])
def test_loftr_layer_matches_the_plain_layer(same_source: bool) -> None:
    """Stacked projection weights and the split first MLP layer against the textbook layer:
    x + LN2(W2 ReLU(W1 [x ‖ LN1(merge(LinAtt(q(x), k(s), v(s))))]))."""
    layer = LoFTRLayer(32, 4, 1e-6)
    x = torch.randn(80, 32)
    source = x if same_source else torch.randn(50, 32)
    x_groups = torch.randint(0, 3, (80,))
    s_groups = x_groups if same_source else torch.randint(0, 3, (50,))
    with torch.no_grad():
        got = layer(x, source, x_groups, s_groups, 3)
        heads = (4, 8)
        q = layer.q_proj(x).view(-1, *heads)
        k, v = layer.k_proj(source).view(-1, *heads), layer.v_proj(source).view(-1, *heads)
        message = _linear_attention_reference(q, k, v, x_groups, s_groups, 3).reshape(80, 32)
        message = layer.norm1(layer.merge(message))
        want = x + layer.norm2(layer.mlp(torch.cat([x, message], dim=1)))
    torch.testing.assert_close(got, want, rtol=1e-4, atol=1e-4)


# --------------------------------------------------------------------------- Sinkhorn


def _sinkhorn_reference(
    cost: Tensor, eps: float, iters: int, tol: float
) -> tuple[Tensor, int]:
    """One sample's (M+1, N+1) augmented cost, float64, one log-sum-exp per half-step:
    U ← log μ − LSE_n(−C/ε + V), V ← log ν − LSE_m(−C/ε + U), stop once ε‖ΔU‖₂ < tol."""
    m, n = cost.shape[0] - 1, cost.shape[1] - 1
    total = max(m + n, 1)
    mu = torch.cat([torch.ones(m), torch.tensor([float(n)])]).double() / total
    nu = torch.cat([torch.ones(n), torch.tensor([float(m)])]).double() / total
    log_mu, log_nu = torch.log(mu + 1e-8), torch.log(nu + 1e-8)
    z = -cost.double() / eps
    u, v = torch.zeros(m + 1).double(), torch.zeros(n + 1).double()
    done, err = 0, float("inf")
    while done < iters and err >= tol:
        u_new = log_mu - torch.logsumexp(z + v[None, :], dim=1)
        v = log_nu - torch.logsumexp(z + u_new[:, None], dim=0)
        err = eps * float(torch.linalg.vector_norm(u_new - u).detach())
        u = u_new
        done += 1
    return z + u[:, None] + v[None, :], done


def _augmented_reference(cost: Tensor, bin_cost: float) -> Tensor:
    """Dustbin row and column of one sample, by hand."""
    m, n = cost.shape
    out = torch.full((m + 1, n + 1), bin_cost)
    out[:m, :n] = cost
    return out


@pytest.mark.parametrize("tol", [0.0, 1e-4], ids=["all-iterations", "early-stop"])
def test_sinkhorn_matches_the_log_sum_exp_iteration(tol: float) -> None:
    """A padded batch (M_b = 40, 7, 0 and one of the longest) against each sample alone: the
    plan, its log and the iteration count (samples stop on their own)."""
    rows_list, n = [40, 7, 0, 55], 30
    rows = torch.tensor(rows_list)
    cost = torch.rand(len(rows_list), max(rows_list), n) * 2
    bin_cost = torch.tensor(1.0)
    augmented = augment_cost(cost, rows, bin_cost)
    log_p, iters = log_sinkhorn(augmented, rows, n, 0.1, 20, tol)
    for b, m in enumerate(rows_list):
        sample = _augmented_reference(cost[b, :m], 1.0)
        assert torch.equal(augmented[b, : m + 1], sample)
        want, count = _sinkhorn_reference(sample, 0.1, 20, tol)
        assert int(iters[b]) == count
        got = log_p[b, : m + 1].double()
        assert (got.exp() - want.exp()).abs().max() <= 1e-6
        assert (got - want).abs().max() <= 1e-3
        assert bool((log_p[b, m + 1 :].exp() == 0).all())  # padding rows carry no mass
    assert int(iters.max()) > 1 and (tol == 0.0) == bool((iters == 20).all())


@pytest.mark.parametrize("m,n", [(0, 12), (9, 0), (0, 0), (1, 1)])
def test_sinkhorn_edge_cases(m: int, n: int) -> None:
    cost = torch.rand(1, m, n) * 2
    log_p, iters = log_sinkhorn(augment_cost(cost, torch.tensor([m]), torch.tensor(1.0)),
                                torch.tensor([m]), n, 0.1, 20, 1e-6)
    want, count = _sinkhorn_reference(_augmented_reference(cost[0], 1.0), 0.1, 20, 1e-6)
    assert log_p.shape == (1, m + 1, n + 1) and int(iters[0]) == count
    assert (log_p[0].double().exp() - want.exp()).abs().max() <= 1e-6


def test_sinkhorn_gradients_match_the_log_sum_exp_iteration() -> None:
    """The OT loss back-propagates through the kernel as through the plain iteration."""
    m, n = 25, 20
    cost = torch.rand(1, m, n) * 2
    mask = torch.rand(m + 1, n + 1) < 0.1
    grads = []
    for use_kernel in (True, False):
        c, bin_cost = cost.clone().requires_grad_(), torch.tensor(1.0, requires_grad=True)
        if use_kernel:
            rows = torch.tensor([m])
            log_p = log_sinkhorn(augment_cost(c, rows, bin_cost), rows, n, 0.1, 20, 0.0)[0][0]
        else:
            column = bin_cost.expand(m, 1)
            augmented = torch.cat([torch.cat([c[0], column], 1), bin_cost.expand(1, n + 1)])
            log_p = _sinkhorn_reference(augmented, 0.1, 20, 0.0)[0]
        (-log_p[mask].mean()).backward()
        grads.append((c.grad, bin_cost.grad))
    for got, want in zip(*grads, strict=True):
        torch.testing.assert_close(got.double(), want.double(), rtol=1e-3, atol=1e-5)


def test_pairwise_l2_is_the_euclidean_distance() -> None:
    x, y = F.normalize(torch.randn(2, 40, 16), dim=-1), F.normalize(torch.randn(2, 30, 16), dim=-1)
    torch.testing.assert_close(pairwise_l2(x, y, 1e-30), torch.cdist(x, y), rtol=1e-4, atol=1e-4)


# --------------------------------------------------------------------------- k-means


def _kmeans_reference(x: Tensor, k: int, iters: int) -> tuple[Tensor, Tensor]:
    """Lloyd on one group: seeds = first k rows (missing ones dead); NaN distances never win;
    NaN centres become −1 at the end."""
    centres = torch.full((k, x.shape[1]), float("nan"))
    centres[: min(k, len(x))] = x[:k]
    labels = torch.zeros(len(x), dtype=torch.long)
    for _ in range(iters):
        dist = ((x[:, None, :] - centres[None]) ** 2).sum(-1).nan_to_num(nan=float("inf"))
        labels = dist.argmin(1)
        centres = torch.stack([x[labels == c].mean(0) for c in range(k)])
    return labels, centres.nan_to_num(nan=-1.0)


@pytest.mark.parametrize("dim", [2, 32], ids=["direct", "matmul"])
def test_batched_kmeans_matches_lloyd_per_group(dim: int) -> None:
    """Many groups at once, shuffled ids, a group with fewer rows than k, one with none."""
    sizes = torch.tensor([150, 3, 0, 64, 40])
    groups = torch.repeat_interleave(torch.arange(5), sizes)[torch.randperm(int(sizes.sum()))]
    x = torch.randn(len(groups), dim) + torch.randn(5, dim)[groups]
    labels, centres = kmeans(x, groups, 5, 4, 10)
    for g in range(5):
        rows = (groups == g).nonzero().squeeze(1)
        want_labels, want_centres = _kmeans_reference(x[rows], 4, 10)
        assert torch.equal(labels[rows], want_labels)
        torch.testing.assert_close(centres[g], want_centres, rtol=1e-5, atol=1e-5)
