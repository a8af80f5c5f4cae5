import math

import numpy as np
import pytest
import torch as th

from sb3_semdice import SEMDICE
from sb3_semdice.common.density import (
    RunningMean,
    RunningRMS,
    RunningStd,
    _k_smallest,
    _squared_knn,
    inverse_intrinsic_dimension,
    knn_distances,
    knn_log_density,
    kozachenko_leonenko_entropy,
    log_unit_ball_volume,
)
from tests.helpers import TINY


def test_knn_distances_match_brute_force():
    generator = th.Generator().manual_seed(0)
    points = th.randn(50, 3, generator=generator, dtype=th.float64)
    brute = np.sort(np.linalg.norm(points[:, None].numpy() - points[None].numpy(), axis=-1), axis=1)[:, 1:5]
    np.testing.assert_allclose(knn_distances(points, 4).numpy(), brute, atol=1e-10)
    # Chunked evaluation gives the same answer.
    np.testing.assert_allclose(knn_distances(points, 4, chunk_size=7).numpy(), brute, atol=1e-10)


@pytest.mark.parametrize(
    "columns, k",
    # numpy's partition below 3072 columns; lanes from 3072 on, with columns left over (3100), and topk
    # where a row holds fewer than two lanes of 64 k (k = 20).
    [(7, 1), (7, 6), (50, 6), (256, 1), (256, 6), (1024, 6), (2048, 6), (3072, 1), (3072, 6), (3100, 6), (3072, 20)],
)
@pytest.mark.parametrize("dtype", [th.float32, th.float64])
def test_k_smallest_is_topk(columns, k, dtype):
    # Ties and rows of inf included: the same floats as topk, in order.
    generator = th.Generator().manual_seed(columns)
    values = th.rand(20, columns, generator=generator, dtype=dtype)
    values[:, :5] = values[:, :1]
    values[3, 2:] = math.inf
    values[4] = 0.5
    expected = th.topk(values, k, dim=1, largest=False).values
    assert th.equal(_k_smallest(values.clone(), k), expected)


def test_k_smallest_keeps_topk_where_numpy_cannot_serve():
    # A matrix autograd tracks, and a dtype numpy lacks, take topk: the gradient still flows.
    values = th.rand(4, 30, generator=th.Generator().manual_seed(1), requires_grad=True)
    _k_smallest(values, 3).sum().backward()
    assert values.grad.sum() == 12
    half = th.rand(4, 30, generator=th.Generator().manual_seed(2)).to(th.bfloat16)
    assert th.equal(_k_smallest(half, 3), th.topk(half, 3, dim=1, largest=False).values)


@pytest.mark.parametrize("rows", [40, 300])
def test_search_among_distinct_points_matches_the_masked_search(rows):
    # The CPU searches once per distinct point and masks only that point's copies; a GPU masks the
    # copies in the whole matrix by comparing keys. Both must give every row the same neighbours.
    generator = th.Generator().manual_seed(rows)
    pool = th.randn(rows // 2, 3, generator=generator)
    points = pool[th.randint(rows // 2, (rows,), generator=generator)]
    points = th.cat([points, pool[:1].repeat(5, 1)])  # one point with many copies
    distances = knn_distances(points, 6, exclude_duplicates=True)
    centred = points - points.mean(dim=0)
    masked = _squared_knn(centred, None, 6, chunk_size=64, exclude_duplicates=True).clamp_min(0).sqrt()
    th.testing.assert_close(distances, masked)
    np.testing.assert_allclose(
        knn_distances(points, 6, exclude_duplicates=True, chunk_size=7).numpy(), distances.numpy()
    )


def test_points_with_fewer_distinct_others_than_k_get_the_largest_distance():
    points = th.tensor([[0.0], [0.0], [0.0], [1.0], [3.0]])
    # The three copies of 0 have two other points, at 1 and 3, and need k=3: the third is the largest distance found.
    expected = th.tensor([[1.0, 3.0, 3.0]] * 3 + [[1.0, 1.0, 1.0], [2.0, 3.0, 3.0]])
    np.testing.assert_allclose(knn_distances(points, 3, exclude_duplicates=True).numpy(), expected.numpy())


def test_knn_distances_to_a_reference_set_keep_the_nearest():
    points = th.tensor([[0.0], [10.0]])
    reference = th.tensor([[1.0], [3.0], [9.5]])
    np.testing.assert_allclose(knn_distances(points, 2, reference=reference).numpy(), [[1.0, 3.0], [0.5, 7.0]])


def test_knn_distances_need_enough_points():
    with pytest.raises(ValueError, match="at least 7 points"):
        knn_distances(th.zeros(6, 2), 6)


@pytest.mark.parametrize("dim", [1, 2, 5])
def test_knn_log_density_tracks_a_gaussian_up_to_a_constant(dim):
    generator = th.Generator().manual_seed(dim)
    points = th.randn(6000, dim, generator=generator, dtype=th.float64)
    estimate = knn_log_density(knn_distances(points, 6).mean(dim=1), dim, shift=0.0)
    true = -0.5 * (points**2).sum(dim=1)
    # In the well-sampled region the estimate is the true log-density plus a constant: slope 1.
    inner = (points**2).sum(dim=1) < 2 * dim
    slope = np.polyfit(true[inner].numpy(), estimate[inner].numpy(), 1)[0]
    assert slope == pytest.approx(1.0, abs=0.15)


def test_log_unit_ball_volume_closed_forms():
    assert log_unit_ball_volume(1) == pytest.approx(math.log(2))
    assert log_unit_ball_volume(2) == pytest.approx(math.log(math.pi))
    assert log_unit_ball_volume(3) == pytest.approx(math.log(4 / 3 * math.pi))


@pytest.mark.parametrize("dim", [1, 3, 8])
def test_kozachenko_leonenko_entropy_of_a_gaussian(dim):
    generator = th.Generator().manual_seed(10 + dim)
    gaussian = 2.0 * th.randn(6000, dim, generator=generator)
    true = 0.5 * dim * (1 + math.log(2 * math.pi)) + dim * math.log(2.0)
    assert kozachenko_leonenko_entropy(gaussian, k=4) == pytest.approx(true, abs=0.1 + 0.02 * dim)


@pytest.mark.parametrize("dim", [1, 2, 3])
def test_kozachenko_leonenko_entropy_of_a_uniform(dim):
    # Bounded supports bias k-NN estimates upwards as the dimension grows (boundary effect),
    # so uniforms are checked in low dimensions only.
    generator = th.Generator().manual_seed(20 + dim)
    uniform = 3.0 * th.rand(6000, dim, generator=generator)
    assert kozachenko_leonenko_entropy(uniform, k=4) == pytest.approx(dim * math.log(3.0), abs=0.12)


def test_running_rms_matches_numpy():
    rms = RunningRMS()
    values = [th.rand(17) * 3, th.rand(5), th.rand(40) * 0.1]
    for batch in values:
        rms.update(batch)
    expected = np.sqrt(np.mean(np.concatenate([v.numpy() for v in values]) ** 2))
    assert float(rms.rms) == pytest.approx(expected, rel=1e-5)
    assert {"mean", "count"} <= set(rms.state_dict())


def test_running_rms_stays_positive_on_duplicate_points():
    rms = RunningRMS()
    rms.update(th.zeros(8))
    assert float(rms.rms) > 0
    points = th.zeros(8, 3)
    log_density = knn_log_density(knn_distances(points, 2).mean(dim=1), 3, scale=rms.rms)
    assert th.isfinite(log_density).all()


def test_running_std_matches_numpy_over_batches():
    std = RunningStd(3)
    generator = th.Generator().manual_seed(0)
    data = th.randn(1000, 3, generator=generator) * th.tensor([1.0, 50.0, 0.01]) + th.tensor([2.0, -7.0, 0.5])
    for batch in data.split(137):
        std.update(batch)
    np.testing.assert_allclose(std.std.numpy(), data.numpy().std(axis=0), rtol=1e-4)
    np.testing.assert_allclose(std.mean.numpy(), data.numpy().mean(axis=0), rtol=1e-4, atol=1e-5)
    assert {"mean", "var", "count"} <= set(std.state_dict())


def test_running_std_is_floored_on_constant_dimensions():
    std = RunningStd(2)
    std.update(th.tensor([[1.0, 3.0], [2.0, 3.0]]))
    assert float(std.std[1]) > 0
    assert th.isfinite(th.tensor([[1.0, 3.0]]) / std.std).all()


@pytest.mark.parametrize("dim", [2, 5])
def test_intrinsic_dimension_of_a_flat_manifold_in_more_coordinates(dim):
    generator = th.Generator().manual_seed(dim)
    embedded = th.zeros(3000, 12)
    embedded[:, :dim] = th.rand(3000, dim, generator=generator)
    estimate = 1.0 / float(inverse_intrinsic_dimension(knn_distances(embedded, 10)))
    assert estimate == pytest.approx(dim, rel=0.15)


def test_intrinsic_dimension_needs_two_neighbours():
    with pytest.raises(ValueError, match="at least 2 neighbours"):
        inverse_intrinsic_dimension(th.ones(5, 1))


def test_running_mean_matches_numpy():
    running = RunningMean()
    values = [th.rand(17) * 3, th.rand(5) - 2, th.rand(40)]
    for batch in values:
        running.update(batch)
    assert float(running.mean) == pytest.approx(float(th.cat(values).mean()), rel=1e-5)


# SEMDICE's k-NN density options: the per-dimension standardisation and the density exponent.


@pytest.mark.parametrize("knn_standardize", [True, False])
def test_knn_standardize_makes_the_density_blind_to_each_dimension_scale(knn_standardize):
    observations = th.as_tensor(np.random.default_rng(0).normal(size=(256, 3)), dtype=th.float32)
    stretched = observations * th.tensor([1.0, 100.0, 0.01])
    log_densities = []
    for batch in (observations, stretched):
        model = SEMDICE("MlpPolicy", "Pendulum-v1", knn_standardize=knn_standardize, **TINY)
        log_densities.append(model._log_density(batch).log_density)
    if knn_standardize:
        th.testing.assert_close(log_densities[0], log_densities[1], atol=1e-3, rtol=1e-4)
    else:
        assert not th.allclose(log_densities[0], log_densities[1], atol=0.1)


@pytest.mark.parametrize(("knn_dim", "expected"), [("observation", 3.0), (2, 2.0)])
def test_knn_dim_sets_the_density_exponent(knn_dim, expected):
    observations = th.as_tensor(np.random.default_rng(0).normal(size=(256, 3)), dtype=th.float32)
    model = SEMDICE("MlpPolicy", "Pendulum-v1", knn_dim=knn_dim, **TINY)
    log_density, dim, _ = model._log_density(observations)
    assert float(dim) == expected
    reference = SEMDICE("MlpPolicy", "Pendulum-v1", knn_dim=1, **TINY)._log_density(observations).log_density
    th.testing.assert_close(log_density, expected * reference)


def test_knn_dim_intrinsic_finds_a_plane_in_three_dimensions(tmp_path):
    generator = np.random.default_rng(0)
    plane = np.zeros((256, 3))
    plane[:, :2] = generator.uniform(-1, 1, size=(256, 2))
    model = SEMDICE("MlpPolicy", "Pendulum-v1", knn_dim="intrinsic", **TINY)
    dim = model._log_density(th.as_tensor(plane, dtype=th.float32)).dim
    assert 1.6 < float(dim) < 2.4
    model.learn(100)
    assert "train/density_dim" in model.logger.name_to_value
    model.save(tmp_path / "semdice.zip")
    loaded = SEMDICE.load(tmp_path / "semdice.zip", device="cpu")
    th.testing.assert_close(loaded.policy.inverse_intrinsic_dim.mean, model.policy.inverse_intrinsic_dim.mean)


def test_knn_standardize_learns_and_is_saved(tmp_path):
    model = SEMDICE("MlpPolicy", "Pendulum-v1", knn_standardize=True, **TINY).learn(128)
    assert float(model.policy.observation_std.count) == (128 - 64) * 32
    model.save(tmp_path / "semdice.zip")
    loaded = SEMDICE.load(tmp_path / "semdice.zip", device="cpu")
    assert loaded.knn_standardize
    th.testing.assert_close(loaded.policy.observation_std.std, model.policy.observation_std.std)
