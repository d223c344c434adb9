"""Matching benchmark on a real SfM scene: the Oracle bounds every matcher; the sweep runs."""

import matplotlib.image as mpimg
import numpy as np
import pytest
import torch
from conftest import shared_path

from dgcloc import evaluate_matching as em
from dgcloc.model import DGCGNN
from dgcloc.training.sfm_samples import SfmSampleConfig, SfmScene, SfmSource


@pytest.fixture(scope="module")
def samples():
    root = shared_path("data", "real", "maupertuis_colmap_kapture")
    source = SfmSource([SfmScene.from_colmap(root / "reconstruction", root / "images")],
                       SfmSampleConfig(min_partners=1, db_per_query=1))
    out = [s for i in range(len(source)) if (s := source.sample(i, 0)) is not None]
    assert out
    return out


def random_pairs(sample):
    rng = np.random.default_rng(0)
    n = min(sample.num_2d, sample.num_3d)
    return np.stack([rng.permutation(sample.num_3d)[:n], rng.permutation(sample.num_2d)[:n]], 1)


def test_oracle_bounds_every_matcher(samples, tmp_path):
    torch.manual_seed(0)
    results = [
        em.evaluate("Oracle", samples, em.oracle),
        em.evaluate("random", samples, random_pairs),
        em.evaluate("untrained", samples, em.dgcgnn(DGCGNN().eval())),
    ]
    oracle = results[0]
    assert oracle.auc[10] > 50 and oracle.precision > 50
    for other in results[1:]:
        for t in em.AUC_THRESHOLDS:
            assert oracle.auc[t] >= other.auc[t]
    record = em.write_results(tmp_path, results)
    assert record["results"][0]["name"] == "Oracle"
    assert "| Oracle |" in (tmp_path / "matching.md").read_text()


def test_outlier_sweep_runs_and_plots(samples, tmp_path):
    sweep = em.outlier_sweep(samples, {"Oracle": em.oracle, "random": random_pairs},
                             rates=(1.0, 0.5, 0.0))
    assert set(sweep["Oracle"]) == {1.0, 0.5, 0.0}
    # Removing outliers never changes the Oracle's (GT-only) matches, so its AUC holds.
    assert sweep["Oracle"][0.0].auc[10] == pytest.approx(sweep["Oracle"][1.0].auc[10], abs=15)
    em.write_results(tmp_path, [sweep["Oracle"][1.0]], sweep)
    img = mpimg.imread(tmp_path / "outlier_sweep.png")
    assert img.shape[:2] == (400, 600) and img.std() > 0.01


def test_query_groups():
    names = ["s:q1:a", "s:q1:b", "s:q2:a", "s:q1:c", "t:q1:a"]
    assert em.query_groups(names, 1) == [[0], [1], [2], [3], [4]]
    assert em.query_groups(names, 2) == [[0, 1], [2], [4]]
    assert em.query_groups(names, 10) == [[0, 1, 3], [2], [4]]
    with pytest.raises(ValueError):
        em.query_groups(names, 0)


@pytest.fixture(scope="module")
def samples_k10():
    root = shared_path("data", "real", "maupertuis_colmap_kapture")
    source = SfmSource([SfmScene.from_colmap(root / "reconstruction", root / "images")],
                       SfmSampleConfig(min_partners=1, db_per_query=10))
    return [s for i in range(len(source)) if (s := source.sample(i, 0)) is not None]


def test_k10_merges_the_matches_of_a_querys_db_images(samples_k10):
    """At k = 10 a query is localized once from all its db images' matches: a matcher that
    finds the GT matches of only the *last* db image of each query gives exactly the poses of
    that image alone (same PnP input, same seed); the reprojection error then uses the GT of
    all the query's db images."""
    groups = em.query_groups([s.name for s in samples_k10], 10)
    assert len(groups) < len(samples_k10) and max(map(len, groups)) > 1
    last = {samples_k10[g[-1]].name for g in groups}

    def last_only(sample):
        return sample.gt_pairs if sample.name in last else np.zeros((0, 2), np.int64)

    merged = em.evaluate("last only", samples_k10, last_only, groups=groups)
    alone = em.evaluate("last alone", [samples_k10[g[-1]] for g in groups], em.oracle)
    assert merged.n_samples == len(groups) and merged.k == max(map(len, groups))
    assert merged.rotation_quantiles == alone.rotation_quantiles
    assert merged.translation_quantiles == alone.translation_quantiles
    assert merged.auc[10] == pytest.approx(alone.auc[10], abs=2)
    oracle = em.evaluate("Oracle", samples_k10, em.oracle, groups=groups)
    assert oracle.auc[10] >= merged.auc[10] and oracle.mean_matches > merged.mean_matches
    for other in (em.evaluate("random", samples_k10, random_pairs, groups=groups),):
        for t in em.AUC_THRESHOLDS:
            assert oracle.auc[t] >= other.auc[t]
    assert f"| {oracle.k} | {len(groups)} |" in em.markdown_table([oracle])
