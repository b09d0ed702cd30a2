"""The next-keypose probe: known answers of the ridge fit and the scores, the episode split, and
synthetic codes that determine the target (must beat chance) or are shuffled (must not)."""

from __future__ import annotations

import numpy as np
import pytest

from geomola.data.dataset import open_dataset
from geomola.eval import code_probe as cp
from geomola.eval import probe_samples as ps


def _synthetic(seed: int = 0, episodes: int = 10, per: int = 30, k: int = 8):
    """Codes (N, 2) in 0..k-1 whose two positions add up to the displacement (N, 2 arms, 3), and whose
    first position fixes the gripper change of each arm."""
    rng = np.random.default_rng(seed)
    eps = np.repeat(np.arange(episodes), per)
    codes = rng.integers(0, k, (len(eps), 2))
    table = rng.normal(0.0, 0.05, (2, k, 2, 3))
    disp = table[0, codes[:, 0]] + table[1, codes[:, 1]]
    grip_table = np.array([[0, 0], [1, 0], [2, 0], [0, 1], [0, 2], [1, 1], [0, 0], [2, 2]])[:k]
    return eps, codes, disp, grip_table[codes[:, 0]]


def test_gripper_change_classes_known_answers():
    now = np.array([[1.0, 0.0], [1.0, 0.0], [0.9, 0.1]])
    target = np.array([[0.0, 1.0], [1.0, 0.0], [0.2, 0.7]])
    assert cp.gripper_change_classes(now, target).tolist() == [[1, 2], [0, 0], [1, 2]]


def test_episode_folds_never_share_an_episode():
    eps = np.repeat([3, 5, 8, 11, 12, 20, 21], [4, 1, 6, 2, 3, 5, 2])
    folds = cp.episode_folds(eps, seed=4)
    assert len(folds) == 5  # min(5, 7 episodes)
    np.testing.assert_array_equal(np.sum(folds, axis=0), np.ones(len(eps)))  # every sample held out once
    for test in folds:
        assert not set(eps[test]) & set(eps[~test])
        assert 1 <= len(set(eps[test])) <= 2
    assert len(cp.episode_folds(eps[:5])) == 2  # two episodes: two folds
    with pytest.raises(ValueError, match="at least 2 episodes"):
        cp.episode_folds(np.zeros(6))


def test_ridge_closed_form_known_answer():
    # x centred [-1, 1], y [0, 2]: w = sum(x (y - 1)) / (sum(x^2) + lam) = 2 / (2 + lam), b = mean(y)
    (w0, b0), (w2, b2) = cp.ridge_path(np.array([[-1.0], [1.0]]), np.array([[0.0], [2.0]]), (0.0, 2.0))
    assert w0.item() == pytest.approx(1.0) and b0.item() == pytest.approx(1.0)
    assert w2.item() == pytest.approx(0.5) and b2.item() == pytest.approx(1.0)


def test_ridge_falls_back_when_lapacks_svd_does_not_converge(monkeypatch):
    # one-hot codes with a repeated column and a constant one: rank-deficient, as the probe's features are
    rng = np.random.default_rng(0)
    x = np.eye(6)[rng.integers(0, 6, 200)]
    x = np.concatenate([x, x[:, :1], np.ones((200, 1))], axis=1)
    y = x @ rng.normal(size=(8, 2)) + 0.1 * rng.normal(size=(200, 2))
    lambdas = cp.LAMBDAS
    expected = cp.ridge_path(x, y, lambdas)

    def no_convergence(*args, **kwargs):
        raise np.linalg.LinAlgError("SVD did not converge")

    monkeypatch.setattr(np.linalg, "svd", no_convergence)
    for (w, b), (w_ref, b_ref) in zip(cp.ridge_path(x, y, lambdas), expected):
        np.testing.assert_allclose(x @ w + b, x @ w_ref + b_ref, atol=1e-8)  # the same fitted values
        np.testing.assert_allclose(w, w_ref, atol=1e-6)


def test_standardizer_drops_constant_columns_and_fills_nan_with_the_mean():
    x = np.array([[1.0, 5.0, np.nan], [3.0, 5.0, 2.0], [5.0, 5.0, 4.0]])
    std = cp.Standardizer.fit(x)
    np.testing.assert_allclose(std.mean, [3.0, 5.0, 3.0])
    z = std(x)
    np.testing.assert_allclose(z[:, 0], np.array([-2.0, 0.0, 2.0]) / np.sqrt(8 / 3))
    np.testing.assert_allclose(z[:, 1], 0.0)
    np.testing.assert_allclose(z[:, 2], [0.0, -1.0, 1.0])


def test_scores_known_answers():
    y = np.zeros((4, 1, 3))
    y[:, 0, 0] = [0.0, 0.0, 0.02, 0.02]  # mean 1 cm along x
    med, mean, r2 = cp.displacement_scores(y, np.full_like(y, 0.0) + [[[0.01, 0.0, 0.0]]])
    assert med == pytest.approx(1.0) and mean == pytest.approx(1.0) and r2 == pytest.approx(0.0)
    pred = y.copy()
    pred[3, 0, 2] = 0.04  # one sample 4 cm off: median 0, mean 1 cm
    med, mean, r2 = cp.displacement_scores(y, pred)
    assert med == 0.0 and mean == pytest.approx(1.0) and r2 == pytest.approx(1.0 - 16 / 4)
    labels = np.array([[0, 1], [0, 1], [0, 2], [1, 1]])
    acc, bal = cp.class_scores(labels, np.zeros_like(labels))  # all "none"
    # arm 0: recall none 3/3, close 0/1 -> 0.5; arm 1: "none" absent, close 0, open 0 -> 0
    assert acc == pytest.approx(3 / 8) and bal == pytest.approx(0.25)


def test_codes_that_determine_the_target_beat_chance():
    eps, codes, disp, grip = _synthetic()
    scores, folds = cp.probe({"codes": ps.code_features(codes, 8)}, disp, grip, eps)
    by = {s.input: s for s in scores}
    assert folds == 5 and list(by) == ["codes", "chance"]
    assert by["codes"].displacement_r2 > 0.99 and by["codes"].displacement_median_cm < 0.1
    assert by["codes"].gripper_accuracy == 1.0 and by["codes"].gripper_balanced_accuracy == 1.0
    assert by["chance"].displacement_r2 <= 0.0 and by["chance"].displacement_median_cm > 5.0
    assert by["chance"].gripper_balanced_accuracy == pytest.approx(1 / 3, abs=0.02)  # one class of three per arm
    assert by["codes"].features == 16 and by["chance"].features == 0 and by["chance"].lambdas == []


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_shuffled_codes_do_not_beat_chance(seed):
    eps, codes, disp, grip = _synthetic(seed)
    shuffled = np.random.default_rng(seed + 10).permutation(codes)
    by = {s.input: s for s in cp.probe({"shuffled": ps.code_features(shuffled, 8)}, disp, grip, eps)[0]}
    assert by["shuffled"].displacement_r2 <= 0.02
    assert by["shuffled"].displacement_median_cm >= 0.95 * by["chance"].displacement_median_cm
    assert by["shuffled"].gripper_accuracy <= by["chance"].gripper_accuracy + 0.03


def test_an_episode_identity_feature_cannot_leak_through_the_split():
    """Each episode has its own constant displacement: its one-hot id predicts it exactly within the
    episode, so only a split that shares episodes could score; by episode it stays at chance."""
    rng = np.random.default_rng(3)
    eps = np.repeat(np.arange(8), 20)
    disp = np.repeat(rng.normal(0.0, 0.05, (8, 1, 3)), 20, axis=0)
    grip = np.repeat(rng.integers(0, 3, (8, 1)), 20, axis=0)
    by = {s.input: s for s in cp.probe({"episode id": np.eye(8)[eps]}, disp, grip, eps)[0]}
    assert by["episode id"].displacement_r2 <= 0.02
    # split by sample instead (every sample its own group): the same input leaks and looks exact
    leaky = {s.input: s for s in cp.probe({"episode id": np.eye(8)[eps]}, disp, grip, np.arange(160))[0]}
    assert leaky["episode id"].displacement_r2 > 0.99


def test_grid_means_known_answers_and_nan_cells():
    img = np.arange(16, dtype=np.float64).reshape(1, 4, 4, 1)
    np.testing.assert_allclose(ps.grid_means(img, 2)[0, :, 0], [2.5, 4.5, 10.5, 12.5])
    img[0, :2, :2] = np.nan
    img[0, 2, 2] = np.nan
    out = ps.grid_means(img, 2)[0, :, 0]
    assert np.isnan(out[0])
    np.testing.assert_allclose(out[1:], [4.5, 10.5, (11 + 14 + 15) / 3])
    odd = np.ones((2, 5, 7, 3))  # sizes that do not divide evenly still cover every pixel
    np.testing.assert_allclose(ps.grid_means(odd, 4), 1.0)


def test_observation_features_layout():
    state = np.zeros((2, 1, 8))
    state[:, 0, :3] = [[0.1, 0.2, 0.3], [0.4, 0.5, 0.6]]
    state[:, 0, 3:7] = [[0.0, 0.0, 0.0, -1.0], [0.0, 0.0, 0.0, 1.0]]  # -q is q: one sign
    state[:, 0, 7] = [1.0, 0.0]
    rgb = np.full((2, 8, 8, 3), 255, np.uint8)
    pm = np.full((2, 8, 8, 3), 0.5, np.float32)
    x = ps.observation_features(state, [rgb], [pm])
    assert x.shape == (2, 8 + 2 * ps.GRID * ps.GRID * 3)
    np.testing.assert_allclose(x[:, 6], 1.0)
    np.testing.assert_allclose(x[:, 8 : 8 + 48], 1.0)
    np.testing.assert_allclose(x[:, 8 + 48 :], 0.5)


def test_probe_samples_of_the_synthetic_dataset(synthetic_dataset):
    ds = open_dataset(synthetic_dataset)
    episodes = list(range(len(ds)))
    codes = {e: np.arange(ds.episodes[e].length)[:, None] % 3 for e in episodes}
    s = ps.probe_samples(ds, episodes, codes)
    rec = ds.episodes[0]
    keys = sorted(rec.keyposes)
    mine = s.episodes == 0
    assert mine.sum() == keys[-1]  # dense stride 1: every frame before the last keypose
    state = np.asarray(ds.episode(0)["ee_state"], np.float64)
    f, t = s.frames[mine], s.targets[mine]
    assert t.tolist() == [next(k for k in keys if k > i) for i in f]
    np.testing.assert_allclose(s.displacement[mine], state[t, :, :3] - state[f, :, :3])
    np.testing.assert_array_equal(s.codes[mine, 0], f % 3)
    closes = (state[f, :, 7] > 0.5) & (state[t, :, 7] <= 0.5)
    np.testing.assert_array_equal(s.gripper[mine] == 1, closes)
    assert s.observation.shape[0] == len(s.episodes)
    sparse = ps.probe_samples(ds, episodes, codes, dense_stride=0)
    assert (sparse.episodes == 0).sum() == len(keys)  # the start frame and every keypose but the last
