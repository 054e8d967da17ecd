import functools
import math
from dataclasses import replace

import pytest
import torch
from tensordict import TensorDict

from anysafe_trl.checkpoints import CheckpointError
from anysafe_trl.modules import (
    CosineMargin,
    FailureProjector,
    OccupancyFeatures,
    ProjectorTrainingConfig,
    load_projector,
    object_occupancy_similarity,
    pair_correlation,
    position_kernel_similarity,
    similarity_margin,
    train_projector,
)
from anysafe_trl.tasks.dubins import dubins_position_similarity


def synthetic_rows(count=2000, seed=0):
    """Latents that hold the position nonlinearly, mixed with distractor dimensions."""
    generator = torch.Generator().manual_seed(seed)
    state = (torch.rand(count, 3, generator=generator) * 2 - 1) * torch.tensor([1.4, 1.4, math.pi])
    features = torch.cat(
        (torch.sin(2 * state[:, :2]), torch.cos(2 * state[:, :2]), state[:, :2] ** 2), -1
    )
    distractors = torch.randn(count, 10, generator=generator)
    return TensorDict(
        latent=torch.cat((features, distractors), -1), state=state, batch_size=[count]
    )


LABELS = {"similarity": dubins_position_similarity, "label_key": "state"}


def test_projector_architecture_and_shapes():
    projector = FailureProjector(latent_dim=16, out_dim=8, hidden=(32, 24))
    kinds = [type(layer).__name__ for layer in projector.layers]
    assert kinds == [
        "Linear",
        "LayerNorm",
        "SiLU",
        "Linear",
        "LayerNorm",
        "SiLU",
        "Linear",
        "LayerNorm",
    ]
    assert projector(torch.randn(2, 5, 16)).shape == (2, 5, 8)
    with pytest.raises(ValueError, match="sizes"):
        FailureProjector(latent_dim=0)


def test_margin_is_minus_the_cosine_and_reads_configurable_keys():
    margin = CosineMargin(torch.nn.Identity())
    assert margin(torch.tensor([1.0, 0.0]), torch.tensor([0.0, 3.0])).item() == pytest.approx(0.0)
    assert margin(torch.tensor([1.0, 0.0]), torch.tensor([-2.0, 0.0])).item() == pytest.approx(1.0)
    module = similarity_margin(torch.nn.Identity(), latent_key="z", constraint_key="c", out_key="l")
    td = module(
        TensorDict(z=torch.tensor([[1.0, 1.0]]), c=torch.tensor([[1.0, 1.0]]), batch_size=[1])
    )
    assert td["l"].item() == pytest.approx(-1.0)


def test_dubins_similarity_uses_the_plain_distance_and_clips():
    origin = torch.zeros(3)
    assert dubins_position_similarity(
        origin, torch.tensor([0.5, 0.0, 2.0])
    ).item() == pytest.approx(1 - 0.5 / math.sqrt(2))
    assert dubins_position_similarity(origin, torch.tensor([5.0, 5.0, 0.0])).item() == -1.0


def test_training_aligns_cosines_with_the_labels_on_held_out_rows(tmp_path):
    train, held_out = synthetic_rows(seed=0), synthetic_rows(seed=1)
    before = pair_correlation(FailureProjector(16), held_out, **LABELS)
    projector = train_projector(
        train,
        ProjectorTrainingConfig(steps=600, hidden=(64,)),
        tmp_path / "p.pt",
        **LABELS,
        progress=False,
    )
    after = pair_correlation(projector, held_out, **LABELS)
    assert after > 0.9 and after > before + 0.3
    reloaded = load_projector(tmp_path / "p.pt")
    torch.testing.assert_close(reloaded(held_out["latent"]), projector(held_out["latent"]))


def test_the_trained_weights_depend_on_the_seed_not_on_what_ran_before():
    rows = synthetic_rows(count=200)
    config = ProjectorTrainingConfig(steps=3, hidden=(16,), seed=4)
    trained = []
    for earlier_draws in (0, 7):
        torch.manual_seed(123)
        torch.rand(earlier_draws)  # another stage's use of the global generator
        trained.append(train_projector(rows, config, **LABELS, progress=False).state_dict())
    for name, weights in trained[0].items():
        assert torch.equal(weights, trained[1][name]), name


def test_missing_keys_and_bad_checkpoints_raise(tmp_path):
    with pytest.raises(KeyError, match="state"):
        train_projector(
            TensorDict(latent=torch.zeros(4, 3), batch_size=[4]),
            ProjectorTrainingConfig(steps=1),
            **LABELS,
        )
    (tmp_path / "p.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError):
        load_projector(tmp_path / "p.pt")


def test_margin_is_symmetric_and_bounded():
    generator = torch.Generator().manual_seed(0)
    projector = FailureProjector(16, out_dim=8, hidden=(32,))
    margin = CosineMargin(projector)
    a, b = torch.randn(100, 16, generator=generator), torch.randn(100, 16, generator=generator)
    with torch.no_grad():
        forward, backward = margin(a, b), margin(b, a)
    torch.testing.assert_close(forward, backward)
    assert (forward >= -1 - 1e-6).all() and (forward <= 1 + 1e-6).all()
    with torch.no_grad():
        torch.testing.assert_close(margin(a, a), torch.full((100, 1), -1.0))


def test_kmeans_finds_separated_clusters_and_nearest_prototype_maps_to_them():
    from anysafe_trl.modules import NearestPrototype, kmeans_prototypes

    generator = torch.Generator().manual_seed(0)
    centres = torch.tensor([[0.0, 0.0], [4.0, 0.0], [0.0, 4.0]])
    points = torch.cat(
        [centre + 0.1 * torch.randn(100, 2, generator=generator) for centre in centres]
    )
    found = kmeans_prototypes(points, 3, seed=1)
    matched = torch.cdist(centres, found).amin(1)
    assert (matched < 0.1).all()
    nearest = NearestPrototype(found)
    mapped = nearest(points)
    assert torch.equal(mapped, found[torch.cdist(points, found).argmin(1)])
    with pytest.raises(ValueError, match="k"):
        kmeans_prototypes(points, 0)


def test_occupancy_similarity_is_a_cosine_kernel_in_zero_one():
    scenes = torch.rand(40, 8, generator=torch.Generator().manual_seed(0))  # 4 objects each
    gram = object_occupancy_similarity(scenes.unsqueeze(1), scenes.unsqueeze(0), bandwidth=0.05)
    assert gram.min() >= 0 and torch.allclose(gram.diagonal(), torch.ones(40))
    # Positive semi-definite: it is the cosine of feature vectors, so projected cosines can
    # fit it. The same labels shifted to [-1, 1] are not.
    assert torch.linalg.eigvalsh(gram.double()).min() > -1e-6
    assert torch.linalg.eigvalsh(2 * gram.double() - 1).min() < -1
    # The label rises as one object nears another scene's objects.
    packed = torch.tensor([0.5, 0.5, 0.55, 0.5, 0.5, 0.55, 0.55, 0.55])
    labels = [
        object_occupancy_similarity(torch.tensor([x, 0.5, 0.1, 0.1, 0.1, 0.9, 0.9, 0.1]), packed)
        for x in (0.9, 0.7, 0.6, 0.52)
    ]
    assert labels == sorted(labels) and labels[0] < 0.01 and labels[-1] > 0.3


def test_occupancy_features_are_the_feature_map_of_the_occupancy_label():
    generator = torch.Generator().manual_seed(0)
    scenes, others = (0.1 + 0.8 * torch.rand(500, 8, generator=generator) for _ in range(2))
    features = OccupancyFeatures(bandwidth=0.05)
    cosine = torch.cosine_similarity(features(scenes), features(others), dim=-1)
    label = object_occupancy_similarity(scenes, others, bandwidth=0.05)
    torch.testing.assert_close(cosine, label, atol=1e-5, rtol=0)
    # The map does not depend on the order of the objects.
    swapped = torch.cat((scenes[:, 2:4], scenes[:, :2], scenes[:, 4:]), -1)
    torch.testing.assert_close(features(swapped), features(scenes))
    with pytest.raises(ValueError, match="flattened"):
        features(torch.zeros(3))
    with pytest.raises(ValueError, match="bandwidth"):
        OccupancyFeatures(bandwidth=0.0)


def test_an_occupancy_projector_predicts_positions_and_reloads(tmp_path):
    """Latents that hold two objects' positions; the label is their occupancy similarity."""
    generator = torch.Generator().manual_seed(0)
    positions = 0.2 + 0.6 * torch.rand(3000, 4, generator=generator)
    latent = torch.cat((torch.tanh(positions), torch.randn(3000, 6, generator=generator)), -1)
    rows = TensorDict(latent=latent, label=positions, batch_size=[3000])
    train, held_out = rows[:2500], rows[2500:]
    similarity = {"similarity": object_occupancy_similarity, "label_key": "label"}
    config = ProjectorTrainingConfig(out_dim=4, hidden=(128,), steps=2000, occupancy_bandwidth=0.05)
    projector = train_projector(train, config, tmp_path / "p.pt", **similarity, progress=False)
    kinds = [type(layer).__name__ for layer in projector.layers]
    assert kinds[-1] == "Linear" and isinstance(projector.head, OccupancyFeatures)
    predicted = projector.layers(held_out["latent"])
    assert (predicted - held_out["label"]).abs().mean() < 0.02
    # Its cosines are the label of the predicted positions, exactly.
    cosine = torch.cosine_similarity(
        projector(held_out["latent"][:-1]), projector(held_out["latent"][1:]), -1
    )
    torch.testing.assert_close(
        cosine, object_occupancy_similarity(predicted[:-1], predicted[1:]), atol=1e-5, rtol=0
    )
    reloaded = load_projector(tmp_path / "p.pt")
    torch.testing.assert_close(reloaded(held_out["latent"]), projector(held_out["latent"]))
    with pytest.raises(ValueError, match="even"):
        ProjectorTrainingConfig(out_dim=5, occupancy_bandwidth=0.05)
    with pytest.raises(ValueError, match="out_dim must be their size 4"):
        train_projector(train, replace(config, out_dim=6), **similarity)
    wider = functools.partial(object_occupancy_similarity, bandwidth=0.1)
    with pytest.raises(ValueError, match="bandwidth=0.05"):
        train_projector(train, config, similarity=wider, label_key="label")


def test_row_weights_decide_which_rows_the_pairs_come_from():
    rows = synthetic_rows(count=400)
    seen = []

    def recording_similarity(state, other):
        seen.append(torch.cat((state, other)))
        return dubins_position_similarity(state, other)

    weights = torch.zeros(400)
    weights[:100] = 1.0  # only the first quarter
    config = ProjectorTrainingConfig(steps=5, hidden=(16,), batch_size=64)
    train_projector(
        rows,
        config,
        similarity=recording_similarity,
        label_key="state",
        row_weights=weights,
        progress=False,
    )
    drawn = torch.cat(seen)
    allowed = rows["state"][:100]
    assert all((allowed == state).all(-1).any() for state in drawn[:50])
    for bad in (torch.ones(3), -torch.ones(400), torch.zeros(400)):
        with pytest.raises(ValueError, match="row_weights"):
            train_projector(rows, config, **LABELS, row_weights=bad, progress=False)


def test_an_interrupted_projector_run_resumes_to_the_same_weights(tmp_path, monkeypatch):
    from anysafe_trl.resumable_training import ResumableTraining

    rows = synthetic_rows(count=300)
    config = ProjectorTrainingConfig(steps=8, hidden=(16,), batch_size=32)
    reference = train_projector(rows, config, tmp_path / "ref.pt", **LABELS, progress=False)
    original = ResumableTraining.advance

    def stop_after_five(self, **values):
        step = original(self, **values)
        if step == 5:
            raise KeyboardInterrupt
        return step

    monkeypatch.setattr(ResumableTraining, "advance", stop_after_five)
    with pytest.raises(KeyboardInterrupt):
        train_projector(
            rows, config, tmp_path / "cut.pt", **LABELS, checkpoint_every=4, progress=False
        )
    monkeypatch.undo()
    with pytest.raises(CheckpointError, match="partial"):
        load_projector(tmp_path / "cut.pt")
    resumed = train_projector(
        rows, config, tmp_path / "cut.pt", **LABELS, checkpoint_every=4, progress=False
    )
    for a, b in zip(reference.state_dict().values(), resumed.state_dict().values(), strict=True):
        assert torch.equal(a, b)
    other_rows = synthetic_rows(count=300, seed=5)
    with pytest.raises(CheckpointError, match="rows"):
        train_projector(other_rows, config, tmp_path / "cut.pt", **LABELS, progress=False)


def test_the_failure_classifier_checkpoints_and_reloads(tmp_path):
    from anysafe_trl.modules import load_failure_classifier, train_failure_classifier

    rows = synthetic_rows(count=400)
    rows["failure"] = rows["state"][:, 0] > 0.5
    trained = train_failure_classifier(
        rows, tmp_path / "c.pt", steps=30, hidden=(16,), batch_size=64, progress=False
    )
    reloaded = load_failure_classifier(tmp_path / "c.pt")
    torch.testing.assert_close(reloaded(rows["latent"]), trained(rows["latent"]))
    margins = trained(rows["latent"]).squeeze(-1)
    assert margins[rows["failure"]].mean() < margins[~rows["failure"]].mean()
    with pytest.raises(CheckpointError, match="rows"):
        train_failure_classifier(
            rows.set("failure", ~rows["failure"]), tmp_path / "c.pt", steps=30, hidden=(16,),
            batch_size=64, progress=False,
        )  # fmt: skip
    with pytest.raises(KeyError, match="failure"):
        train_failure_classifier(rows.exclude("failure"))


def test_position_kernel_is_positive_definite_where_the_papers_linear_label_is_not():
    generator = torch.Generator().manual_seed(0)
    cars = torch.cat([2 * torch.rand(60, 2, generator=generator) - 1, torch.randn(60, 1)], -1)
    kernel = position_kernel_similarity(
        cars.unsqueeze(1), cars.unsqueeze(0), bandwidth=0.35, dims=2
    )
    assert torch.allclose(kernel.diagonal(), torch.ones(60)) and kernel.min() > 0
    assert torch.linalg.eigvalsh(kernel.double()).min() > -1e-6
    linear = dubins_position_similarity(cars.unsqueeze(1), cars.unsqueeze(0))
    assert torch.linalg.eigvalsh(linear.double()).min() < -1e-3
    # Headings are not positions: only the first two entries count.
    turned = cars.clone()
    turned[:, 2] += 1.0
    assert torch.equal(
        position_kernel_similarity(cars, turned, bandwidth=0.35, dims=2), torch.ones(60)
    )
    with pytest.raises(ValueError, match="bandwidth must be > 0"):
        position_kernel_similarity(cars, cars, bandwidth=0.0)
