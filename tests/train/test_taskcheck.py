import numpy as np

from stereopatch.training.taskcheck import linear_probe, local_features


def _splits(n):
    idx = np.random.default_rng(0).permutation(n)
    return idx[: n // 2], idx[n // 2: 3 * n // 4], idx[3 * n // 4:]


def test_probe_finds_a_linearly_encoded_label_and_not_noise():
    rng = np.random.default_rng(1)
    n, d = 600, 10
    y = rng.integers(1, 5, n)
    X = rng.normal(size=(n, d))
    X[:, 7] += 6.0 * y  # an ordinal label in one feature: argmax of linear scores gives intervals
    assert linear_probe(X, y, _splits(n))["test_accuracy"] > 0.9
    noise = rng.normal(size=(n, d))
    assert linear_probe(noise, y, _splits(n))["test_accuracy"] < 0.5


def test_local_features_pick_the_cells_around_the_target():
    grid = (4, 5)
    F = np.arange(2 * 20 * 3, dtype=float).reshape(2, 20 * 3)
    out = local_features(F, np.array([[0, 0], [2, 3]]), grid, radius=1)
    assert out.shape == (2, 9 * 3)
    g1 = F[1].reshape(4, 5, 3)
    np.testing.assert_array_equal(out[1].reshape(3, 3, 3), g1[1:4, 2:5])
    g0 = F[0].reshape(4, 5, 3)  # edge-clamped at the corner
    np.testing.assert_array_equal(out[0].reshape(3, 3, 3)[0, 0], g0[0, 0])
