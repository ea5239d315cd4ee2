"""Gaussian mixture regression, the plain GMR predictor and its checkpoints."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from scipy.stats import multivariate_normal

from utm_predict.cli import main
from utm_predict.offline.trajair import load_windows
from utm_predict.predict import checkpoint as ckpt
from utm_predict.predict.cv import ConstantVelocityPredictor
from utm_predict.predict.gmr import GMRPredictor, GMRSettings
from utm_predict.predict.mixture import GaussianMixture, LinearBasis, fit_gaussian_mixture
from utm_predict.predict.registry import load_predictor

MINI = Path(__file__).parent / "fixtures" / "trajair_mini"


def random_spd(rng: np.random.Generator, d: int) -> np.ndarray:
    a = rng.normal(size=(d, d))
    return a @ a.T + d * np.eye(d)


def test_single_gaussian_conditioning_is_closed_form():
    rng = np.random.default_rng(1)
    d = 7
    cov, mean = random_spd(rng, d), rng.normal(size=d)
    x_dims, y_dims = [5, 0, 3], [1, 2, 4, 6]
    cond = GaussianMixture(np.ones(1), mean[None], cov[None]).condition(x_dims)
    assert list(cond.y_dims) == y_dims
    x = rng.normal(size=(4, 3))
    sxx, syx, syy = cov[np.ix_(x_dims, x_dims)], cov[np.ix_(y_dims, x_dims)], cov[np.ix_(y_dims, y_dims)]
    regression = syx @ np.linalg.inv(sxx)
    expected_mean = mean[y_dims] + (x - mean[x_dims]) @ regression.T
    np.testing.assert_allclose(cond.conditional_mean(x), expected_mean, atol=1e-12)
    np.testing.assert_allclose(cond.regression[0], regression, atol=1e-12)
    np.testing.assert_allclose(cond.chol_cond[0] @ cond.chol_cond[0].T, syy - regression @ syx.T, atol=1e-12)
    draws = cond.sample(x[:1], 40000, np.random.default_rng(2))[0]
    np.testing.assert_allclose(draws.mean(0), expected_mean[0], atol=0.05)
    np.testing.assert_allclose(np.cov(draws.T), syy - regression @ syx.T, atol=0.15)


def test_weights_right_where_linear_normaliser_underflows():
    # 100-dim x with σ = 1e4 km: each density is ~1e-450, zero in float64.
    dx, dy, sigma = 100, 3, 1e4
    rng = np.random.default_rng(3)
    means = rng.normal(scale=sigma, size=(3, dx + dy))
    scales = np.array([1.0, 1.3, 0.8]) * sigma
    covs = np.stack([s**2 * np.eye(dx + dy) for s in scales])
    weights = np.array([0.5, 0.3, 0.2])
    cond = GaussianMixture(weights, means, covs).condition(slice(0, dx))
    x = means[:, :dx] + rng.normal(scale=sigma, size=(3, dx))

    linear = np.array([[w * multivariate_normal(m[:dx], c[:dx, :dx]).pdf(xi) for w, m, c in zip(weights, means, covs)]
                       for xi in x])
    assert np.all(linear == 0.0)  # the naive computation has nothing left to normalise
    sq = ((x[:, None, :] - means[None, :, :dx]) ** 2).sum(-1)
    log_joint = np.log(weights) - dx * np.log(scales) - sq / (2 * scales**2)
    expected = log_joint - np.logaddexp.reduce(log_joint, axis=1, keepdims=True)
    got = cond.log_posterior(x)
    np.testing.assert_allclose(got, expected, atol=1e-9)
    assert np.all(np.isfinite(cond.conditional_mean(x)))


def test_samples_follow_posterior_weights():
    # Two separated components: x near component 1 must draw (almost) only from it.
    means = np.array([[0.0, 0.0], [10.0, 50.0]])
    covs = np.stack([np.eye(2), np.eye(2)])
    cond = GaussianMixture(np.array([0.5, 0.5]), means, covs).condition([0])
    x = np.array([[9.0], [5.0]])
    post = np.exp(cond.log_posterior(x))
    draws = cond.sample(x, 20000, np.random.default_rng(4))[:, :, 0]
    share_high = (draws > 25).mean(axis=1)
    np.testing.assert_allclose(share_high, post[:, 1], atol=0.01)
    np.testing.assert_allclose(post[1], [0.5, 0.5])


def test_log_density_matches_scipy():
    rng = np.random.default_rng(5)
    covs = np.stack([random_spd(rng, 4) for _ in range(2)])
    means = rng.normal(size=(2, 4))
    w = np.array([0.25, 0.75])
    z = rng.normal(size=(6, 4))
    expected = np.log(sum(wk * multivariate_normal(m, c).pdf(z) for wk, m, c in zip(w, means, covs)))
    np.testing.assert_allclose(GaussianMixture(w, means, covs).log_density(z), expected, atol=1e-10)


def test_em_recovers_two_clusters_and_is_repeatable():
    rng = np.random.default_rng(6)
    z = np.vstack([rng.normal([0, 0], 0.3, size=(300, 2)), rng.normal([4, 1], 0.5, size=(100, 2))])
    fit, report = fit_gaussian_mixture(z, 2, reg_covar=1e-6, seed=0, progress=False)
    again, _ = fit_gaussian_mixture(z, 2, reg_covar=1e-6, seed=0, progress=False)
    np.testing.assert_array_equal(fit.means, again.means)
    order = np.argsort(fit.means[:, 0])
    np.testing.assert_allclose(fit.weights[order], [0.75, 0.25], atol=0.01)
    np.testing.assert_allclose(fit.means[order], [[0, 0], [4, 1]], atol=0.1)
    assert report.converged


def test_bad_inputs():
    with pytest.raises(ValueError, match="weights"):
        GaussianMixture(np.array([0.4, 0.4]), np.zeros((2, 2)), np.stack([np.eye(2)] * 2))
    mixture = GaussianMixture(np.ones(1), np.zeros((1, 3)), np.eye(3)[None])
    with pytest.raises(ValueError, match="x_dims"):
        mixture.condition([0, 0])
    with pytest.raises(ValueError, match="\\(A, 2\\)"):
        mixture.condition([0, 1]).conditional_mean(np.zeros((4, 3)))


def test_basis_round_trip():
    y = np.random.default_rng(7).normal(size=(50, 8))
    basis = LinearBasis.fit(y, 8)
    np.testing.assert_allclose(basis.decode(basis.encode(y)), y, atol=1e-10)
    assert math.isclose(basis.explained.sum(), 1.0)


# --- the GMR predictor on real fixture windows ---

SMALL = GMRSettings(components=3, basis=8, reg_covar=1e-4)


@pytest.fixture(scope="module")
def fitted() -> tuple[GMRPredictor, object]:
    windows = load_windows(MINI, "7days1", "test", stride=1)
    predictor, _ = GMRPredictor.fit(windows, SMALL, seed=0, progress=False)
    return predictor, windows


def test_gmr_beats_constant_velocity_on_its_windows(fitted):
    predictor, windows = fitted
    batch = windows.batch()
    error = np.linalg.norm(predictor.mean(batch) - windows.future, axis=-1).mean()
    cv = ConstantVelocityPredictor().predict(batch, 1)[:, 0]
    assert error < 0.25
    assert error < 0.5 * np.linalg.norm(cv - windows.future, axis=-1).mean()
    samples = predictor.predict(batch, 5, np.random.default_rng(0))
    assert samples.shape == (len(windows), 5, 120, 3)


def test_checkpoint_round_trip_predicts_identically(fitted, tmp_path):
    predictor, windows = fitted
    path = tmp_path / "gmr.pt"
    predictor.save(path)
    loaded = load_predictor("gmr", checkpoint=path)
    batch = windows.batch(slice(0, 40))
    first = predictor.predict(batch, 5, np.random.default_rng(9))
    second = loaded.predict(batch, 5, np.random.default_rng(9))
    np.testing.assert_array_equal(first, second)
    assert loaded.settings == SMALL and loaded.data["windows"] == len(windows)


def test_checkpoint_errors(fitted, tmp_path):
    with pytest.raises(ckpt.CheckpointError, match="not found"):
        ckpt.load(tmp_path / "missing.pt")
    corrupt = tmp_path / "corrupt.pt"
    corrupt.write_bytes(b"\x00not a checkpoint")
    with pytest.raises(ckpt.CheckpointError, match="not a readable"):
        ckpt.load(corrupt)
    path = tmp_path / "gmr.pt"
    fitted[0].save(path)
    with pytest.raises(ckpt.CheckpointError, match="not 'gmrnet'"):
        ckpt.load(path, kind="gmrnet")


def test_train_command_writes_a_loadable_checkpoint(tmp_path, capsys):
    out = tmp_path / "gmr.pt"
    args = ["train", "--predictor", "gmr", "--data", str(MINI), "--subsets", "7days1", "--out", str(out),
            "--stride", "1", "--option", "components=2"]
    assert main(args + ["--option", "basis=6"]) == 0
    predictor = load_predictor("gmr", checkpoint=out)
    assert predictor.data["subsets"] == ["7days1"] and predictor.data["stride"] == 1
    assert predictor.settings.components == 2 and predictor.basis.size == 6
    assert main(args + ["--option", "colours=3"]) == 2
    assert "colours" in capsys.readouterr().err
