"""Scene adaptation (`dgcloc adapt`) on the shared Maupertuis model: samples come from the map's
database images only, the budget holds, a resumed run equals an uninterrupted one, and the
output loads as weights."""

import json
from dataclasses import asdict, replace

import pytest
import torch
from conftest import shared_path

from dgcloc import adapt, matchers
from dgcloc.errors import DgclocError
from dgcloc.model import load_matcher, read_adaptation
from dgcloc.provenance import file_digest
from dgcloc.scene_map import model_digest
from dgcloc.training.cache_format import read_samples
from dgcloc.verification import default_for

RECIPE = adapt.AdaptConfig(pairs_per_image=1, train=adapt.recipe(batch_size=1, checkpoint_every=1,
                                                                 num_threads=1))


@pytest.fixture(scope="module")
def maupertuis():
    root = shared_path("data", "real", "maupertuis_colmap_kapture")
    return root / "images", root / "reconstruction"


def test_samples_never_use_held_out_images(maupertuis, tmp_path):
    images, sfm = maupertuis
    cache, db_images = adapt.build_samples(images, sfm, tmp_path / "s.h5", RECIPE,
                                           holdout=["01.jpg"], progress=False)
    names = [s.name for s in read_samples(cache)]
    assert db_images == ["00.jpg", "02.jpg", "03.jpg"] and names
    assert not any("01.jpg" in name for name in names)
    with pytest.raises(DgclocError, match="not registered"):
        adapt.build_samples(images, sfm, tmp_path / "t.h5", RECIPE, holdout=["nope.jpg"],
                            progress=False)


def test_budget_resume_and_loading(maupertuis, tmp_path, caplog):
    images, sfm = maupertuis
    # A budget of 60 ms: the first step already spends it, so training stops there.
    timed = adapt.main(images, sfm, tmp_path / "timed.pt", adapt.AdaptConfig(
        pairs_per_image=1, minutes=0.001, train=adapt.recipe(batch_size=1)), progress=False)
    assert timed.steps == 1
    # Two steps, then the same run continued to three, against three steps in one go.
    first = adapt.main(images, sfm, tmp_path / "a.pt", replace_steps(2), progress=False)
    assert first.steps == 2
    resumed = adapt.main(images, sfm, tmp_path / "a.pt", replace_steps(3), progress=False)
    straight = adapt.main(images, sfm, tmp_path / "b.pt", replace_steps(3), progress=False)
    assert resumed.steps == straight.steps == 3
    a, b = load_matcher(tmp_path / "a.pt"), load_matcher(tmp_path / "b.pt")
    start = load_matcher(adapt.AdaptConfig().start_weights())
    for (name, pa), pb in zip(a.state_dict().items(), b.state_dict().values(), strict=True):
        assert torch.equal(pa, pb), name
    assert any(not torch.equal(pa, p0) for pa, p0 in
               zip(a.state_dict().values(), start.state_dict().values(), strict=True))
    record = json.loads((tmp_path / "a.json").read_text())
    assert record["steps"] == 3 and len(record["losses"]) == 3 and record["holdout"] == []
    assert (tmp_path / "a.md").exists() and (tmp_path / "a.png").exists()
    again = adapt.main(images, sfm, tmp_path / "a.pt", replace_steps(3), progress=False)
    assert again == resumed  # this run at this budget: kept, not redone
    with pytest.raises(DgclocError, match="already trained 3 steps"):
        adapt.main(images, sfm, tmp_path / "a.pt", replace_steps(2), progress=False)
    matcher = matchers.create("dgcgnn", weights=tmp_path / "a.pt")
    assert matcher.describe()["weights_sha256"] == file_digest(tmp_path / "a.pt")
    # The weights say which map they were adapted to; the matches then verify with the
    # adapted weights' rule, and the shipped weights' fingerprints are unchanged.
    mark = read_adaptation(tmp_path / "a.pt")
    assert mark["map"] == model_digest(sfm) and mark["steps"] == 3
    assert matcher.describe()["adapted_to_map"] == model_digest(sfm)
    assert read_adaptation(adapt.AdaptConfig().start_weights()) is None
    assert "adapted_to_map" not in matchers.create("dgcgnn").describe()
    from dgcloc.cli.localize import _adapted  # the CLI's choice of verification rule

    assert _adapted(tmp_path / "a.pt")
    assert not _adapted(adapt.AdaptConfig().start_weights())
    # Adapted on the whole map (no --holdout): a query among its images is warned about.
    from dgcloc.match import warn_if_adapted_on_queries

    assert mark["images"] == ["00.jpg", "01.jpg", "02.jpg", "03.jpg"]
    with caplog.at_level("WARNING", logger="dgcloc"):
        warn_if_adapted_on_queries(matcher, {"01.jpg": None, "new.jpg": None})
        warn_if_adapted_on_queries(matcher, {"new.jpg": None})
        warn_if_adapted_on_queries(matchers.create("dgcgnn"), {"01.jpg": None})
    assert [r.getMessage() for r in caplog.records] == [
        "the weights were adapted on a map that holds 1 query (e.g. 01.jpg): their poses do not "
        "test the adapted weights on new photos, and they verify with the strict rule of "
        "unadapted weights; adapt with --holdout"]
    # ... and those poses verify with the strict rule, in a whole run and in stage mode alike
    from dgcloc.localize import recorded_rule
    from dgcloc.match import adapted_rule_applies, provenance
    from dgcloc.provenance import Provenance

    assert not adapted_rule_applies(matcher, {"01.jpg": None, "new.jpg": None})
    assert adapted_rule_applies(matcher, {"new.jpg": None})
    assert not adapted_rule_applies(matchers.create("dgcgnn"), {"new.jpg": None})

    class _Map:
        provenance = Provenance.create("map", {}, {})

    features = Provenance.create("extract", {}, {})
    camera = adapt_camera()
    seen = provenance(features, _Map(), {"01.jpg": []}, matcher, 3, {"01.jpg": camera})
    unseen = provenance(features, _Map(), {"new.jpg": []}, matcher, 3, {"new.jpg": camera})
    assert seen.settings["adapted_on_queries"] == ["01.jpg"]
    assert "adapted_on_queries" not in unseen.settings
    assert recorded_rule(seen, features) == default_for("dgcgnn")
    assert recorded_rule(unseen, features) == default_for("dgcgnn", adapted=True)


def adapt_camera():
    from dgcloc.geometry import Camera

    return Camera("SIMPLE_PINHOLE", 640, 480, (500.0, 320.0, 240.0))


def replace_steps(steps):
    return replace(RECIPE, steps=steps)


def test_recipe_ranges():
    with pytest.raises(DgclocError, match="outlier_rate"):
        adapt.recipe(outlier_rate=(0.9, 0.5))
    with pytest.raises(DgclocError, match="sets max_steps itself"):
        adapt.recipe(max_steps=3)
    with pytest.raises(DgclocError, match="--pairs-per-image"):
        adapt.AdaptConfig(pairs_per_image=11)
    with pytest.raises(DgclocError, match="--minutes"):
        adapt.AdaptConfig(minutes=0)


def test_recipe_identity_is_what_it_was_before_the_recipe_moved_into_trainconfig():
    """Adapted weights cached under the run's identity stay found: the default recipe's
    identity is the one AdaptConfig's own fields gave, and a changed trainer field enters it."""
    assert adapt.AdaptConfig().identity() == {
        "lr": 3e-4, "batch_size": 8, "outlier_rate": (0.5, 1.0), "loss": "balanced",
        "freeze": [], "pairs_per_image": 3, "seed": 0}
    assert adapt.AdaptConfig(train=adapt.recipe(num_threads=1)).identity() == \
        adapt.AdaptConfig().identity()
    assert adapt.AdaptConfig(train=adapt.recipe(npts=(50, 512))).identity()["npts"] == (50, 512)


def test_whole_run_adapts_before_matching(maupertuis, tmp_path):
    """`localize --adapt-minutes`: the weights are adapted to the map without the held-out
    query, cached in the work directory, and the matches are made with them."""
    from dgcloc.pipeline import RunConfig, run
    from dgcloc.provenance import read_h5_file

    images, sfm = maupertuis
    conf = RunConfig(matcher="dgcgnn", adapt_minutes=0.001, topk=3)
    out = run(tmp_path, images, sfm, holdout=["02.jpg"], conf=conf, progress=False)
    adapted = sorted(tmp_path.glob("adapted-*-0.001min.pt"))
    assert len(adapted) == 1 and "adapt" in out.timings
    record = json.loads(adapted[0].with_suffix(".json").read_text())
    assert record["holdout"] == ["02.jpg"] and record["images"] == 3
    matches = read_h5_file(tmp_path / "matches-dgcgnn.h5", "match")
    assert matches.settings["matcher"]["weights_sha256"] == file_digest(adapted[0])
    assert json.loads(out.log.read_text())["verify"] == asdict(default_for("dgcgnn", adapted=True))
    with pytest.raises(DgclocError, match="adapt DGC-GNN; they cannot be given"):
        RunConfig(matcher="sift-nn", adapt_minutes=1.0)
    with pytest.raises(DgclocError, match="cannot be given with --no-adapt"):
        RunConfig(matcher="dgcgnn", adapt=False, adapt_minutes=1.0)


def test_whole_run_adapts_large_maps_by_default_once(maupertuis, tmp_path, monkeypatch):
    """The adaptation rule (adapt.adapts_by_default): a map below the size stays zero-shot; a
    map at the size adapts once, with the adapted rule, and the next run reuses the weights;
    --no-adapt stays zero-shot on it. The Maupertuis map (3 database images) plays both sizes."""
    from dgcloc.pipeline import RunConfig, run

    images, sfm = maupertuis
    conf = RunConfig(matcher="dgcgnn", topk=3)
    assert not adapt.adapts_by_default(adapt.ADAPT_FROM_DB_IMAGES - 1)
    assert adapt.adapts_by_default(adapt.ADAPT_FROM_DB_IMAGES)

    small = run(tmp_path / "small", images, sfm, holdout=["02.jpg"], conf=conf, progress=False)
    assert "adapt" not in small.timings and not list((tmp_path / "small").glob("adapted-*"))
    assert json.loads(small.log.read_text())["verify"] == asdict(default_for("dgcgnn"))

    monkeypatch.setattr(adapt, "ADAPT_FROM_DB_IMAGES", 3)
    monkeypatch.setattr(adapt, "DEFAULT_MINUTES", 0.001)
    large = run(tmp_path / "large", images, sfm, holdout=["02.jpg"], conf=conf, progress=False)
    (weights,) = (tmp_path / "large").glob("adapted-*-0.001min.pt")
    assert "adapt" in large.timings
    assert json.loads(large.log.read_text())["verify"] == asdict(
        default_for("dgcgnn", adapted=True))
    trained = (weights.stat().st_mtime_ns, file_digest(weights))
    again = run(tmp_path / "large", images, sfm, holdout=["02.jpg"], conf=conf, progress=False)
    assert (weights.stat().st_mtime_ns, file_digest(weights)) == trained  # reused, not retrained
    assert again.timings["adapt"] < large.timings["adapt"]
    off = run(tmp_path / "off", images, sfm, holdout=["02.jpg"],
              conf=replace(conf, adapt=False), progress=False)
    assert "adapt" not in off.timings and not list((tmp_path / "off").glob("adapted-*"))


def test_a_map_without_samples_is_refused_in_one_line(maupertuis, tmp_path, monkeypatch):
    images, sfm = maupertuis
    monkeypatch.setattr("dgcloc.training.cache_format.SampleCache.__len__", lambda self: 0)
    with pytest.raises(adapt.NoSamplesError, match="no training sample"):
        adapt.main(images, sfm, tmp_path / "w.pt", replace_steps(1), progress=False)
