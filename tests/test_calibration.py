"""Calibration of the predicted probability of losing separation: pairs, first-loss seconds
(as the conflict detector finds them), Brier score, reliability bins and pooling."""

from __future__ import annotations

import numpy as np
import pytest

from utm_predict import config
from utm_predict.airspace import AirspaceRules, AirspaceState
from utm_predict.config import Separation
from utm_predict.conflict import ConflictDetector
from utm_predict.offline import calibration, evaluation
from utm_predict.offline.trajair import Windows
from utm_predict.predict.base import PastBatch
from utm_predict.predict.cv import ConstantVelocityPredictor

DEFAULT = calibration.THRESHOLDS["2000 ft / 250 ft"]
NMI = calibration.THRESHOLDS["1 nmi / 500 ft"]
ALTITUDE_KM = 0.6  # downwind pattern altitude, well above the field (0.38 km)


def tracks(start_km: np.ndarray, velocity_kms: np.ndarray, scene: np.ndarray) -> Windows:
    """Straight tracks through start_km (N, 3) at t = 0 (the present), velocity_kms (N, 3) per second."""
    t = np.arange(-10, 121)[None, :, None]
    track = start_km[:, None] + t * velocity_kms[:, None]
    n = len(track)
    return Windows(track[:, :11], track[:, 11:], np.zeros((n, 11, 2)), scene, np.arange(n), np.zeros(n, int))


def head_on(scenes: int = 1, apart: bool = False) -> Windows:
    """Per scene two aircraft 4 km apart at one altitude, closing head-on at 100 m/s: the gap is
    4000 − 100 t m, under 609.6 m from t+34 s and under 1852 m from t+22 s. `apart`: 20 km apart
    in y as well, flying parallel: they never meet."""
    start, velocity = [], []
    for k in range(scenes):
        y = 20.0 * k if apart else 5.0 * k
        start += [[0.0, y, ALTITUDE_KM], [4.0, y + (20.0 if apart else 0.0), ALTITUDE_KM]]
        velocity += [[0.05, 0.0, 0.0], [-0.05 if not apart else 0.05, 0.0, 0.0]]
    return tracks(np.array(start), np.array(velocity), np.repeat(np.arange(scenes), 2))


def collect(windows: Windows, samples: np.ndarray, horizons=calibration.HORIZONS_S, **kwargs):
    pairs = calibration.PairCalibration(horizons_s=horizons, **kwargs)
    pairs.add(windows.past, windows.future, windows.scene, samples)
    return pairs.results()


def cv_samples(windows: Windows) -> np.ndarray:
    return ConstantVelocityPredictor().predict(windows.batch(), 1)


def test_scene_pairs():
    i, j = calibration.scene_pairs(np.array([0, 0, 0, 1, 2, 2]))
    assert list(zip(i.tolist(), j.tolist())) == [(0, 1), (0, 2), (1, 2), (4, 5)]
    assert len(calibration.scene_pairs(np.array([3]))[0]) == 0


def test_head_on_first_loss_second():
    w = head_on()
    a, b = w.future[:1, None] * 1000, w.future[1:, None] * 1000
    assert calibration.first_loss_seconds(a, b, DEFAULT.horizontal_m, DEFAULT.vertical_m).tolist() == [[[34.0]]]
    assert calibration.first_loss_seconds(a, b, NMI.horizontal_m, NMI.vertical_m).tolist() == [[[22.0]]]
    # 100 m apart in altitude: inside 500 ft, outside 250 ft.
    b[..., 2] += 100.0
    assert calibration.first_loss_seconds(a, b, DEFAULT.horizontal_m, DEFAULT.vertical_m).tolist() == [[[np.inf]]]
    assert calibration.first_loss_seconds(a, b, NMI.horizontal_m, NMI.vertical_m).tolist() == [[[22.0]]]


def test_a_loss_counts_within_t_only_from_its_second_on():
    w = head_on()
    results = collect(w, cv_samples(w), horizons=(20, 21, 22, 33, 34, 120))
    observed = {(c.thresholds, c.horizon_s): c.losses for c in results}
    assert [observed["2000 ft / 250 ft", t] for t in (20, 21, 22, 33, 34, 120)] == [0, 0, 0, 0, 1, 1]
    assert [observed["1 nmi / 500 ft", t] for t in (20, 21, 22, 33, 34, 120)] == [0, 0, 1, 1, 1, 1]
    # cv is exact on straight tracks: it predicts each loss from the same second, so it is always right.
    assert all(c.brier == 0.0 and c.pairs == 1 for c in results)


def test_agrees_with_the_conflict_detector():
    # Four aircraft at the corners of a 3 km square, each sample flying straight at the centre
    # within 30 to 120 s, with scatter: sample pairs meet at many different seconds, or never.
    rng = np.random.default_rng(3)
    a, s = 4, 5
    now = np.array([[0, 0, 600], [3000, 0, 600], [0, 3000, 600], [3000, 3000, 600]], dtype=float)
    centre = np.array([1500, 1500, 600])
    tau = rng.uniform(30, 120, size=(a, s, 1))
    velocity = (centre - now)[:, None] / tau + rng.normal(scale=[5, 5, 1], size=(a, s, 3))
    samples = now[:, None, None] + np.arange(1, 121)[None, None, :, None] * velocity[:, :, None]
    ground = config.load().ground
    detector = ConflictDetector(AirspaceRules(DEFAULT, DEFAULT, ground), 120)
    state = AirspaceState(np.zeros(a, bool), np.zeros(a, bool), np.ones(a, bool), np.zeros(a, bool))
    ids = [f"A{k}" for k in range(a)]
    conflicts = {c.aircraft: c for c in detector.detect(ids, now, samples, state)}
    assert conflicts  # the test means something only if some sample pairs meet
    i, j = calibration.scene_pairs(np.zeros(a, int))
    first = calibration.first_loss_seconds(samples[i], samples[j], DEFAULT.horizontal_m, DEFAULT.vertical_m)
    ours = calibration.loss_probability(first, (20, 60, 120))
    for k, pair in enumerate(zip(i, j)):
        c = conflicts.get((ids[pair[0]], ids[pair[1]]))
        theirs = [0.0 if c is None else c.probability_within(t) for t in (20, 60, 120)]
        assert ours[k].tolist() == pytest.approx(theirs)


class HalfPredictor:
    """Two samples: every aircraft at one common point, then at another: half the sample pairs
    of every pair collide at t+1 s, so every pair is predicted 0.5 at every horizon."""

    name = "half"
    stochastic = True

    def predict(self, batch: PastBatch, n_samples: int, rng: np.random.Generator) -> np.ndarray:
        out = np.zeros((len(batch), 2, 120, 3))
        out[:, 1, :, 0] = 50.0
        out[..., 2] = ALTITUDE_KM
        return out


def known_pairs() -> Windows:
    """Four pairs: two losing separation (2000 ft / 250 ft) at t+34 s, two never."""
    meet, miss = head_on(2), head_on(2, apart=True)
    return Windows(*(np.concatenate([getattr(meet, f), getattr(miss, f) + (2 if f == "scene" else 0)])
                     for f in ("past", "future", "wind", "scene", "aircraft", "start_frame")))


def test_brier_of_always_right_and_of_always_half():
    w = known_pairs()
    right = collect(w, cv_samples(w), thresholds={"default": DEFAULT})
    half = collect(w, HalfPredictor().predict(w.batch(), 2, None), thresholds={"default": DEFAULT})
    assert [c.losses for c in right] == [0, 2, 2] and all(c.pairs == 4 for c in right)
    assert [c.brier for c in right] == [0.0, 0.0, 0.0]
    assert [c.brier for c in half] == [0.25, 0.25, 0.25]
    assert [c.brier_base_rate for c in half] == [0.0, 0.25, 0.25]
    within_60 = right[1].reliability
    assert (within_60[0].pairs, within_60[0].observed_frequency) == (2, 0.0)
    assert (within_60[-1].pairs, within_60[-1].mean_predicted, within_60[-1].observed_frequency) == (2, 1.0, 1.0)
    fifth = half[1].reliability[5]  # (0.4, 0.5]
    assert (fifth.low, fifth.high, fifth.pairs, fifth.mean_predicted, fifth.observed_frequency) == (0.4, 0.5, 4, 0.5, 0.5)


def test_evaluate_scores_calibration_from_its_own_samples():
    w = known_pairs()
    figures = evaluation.evaluate(ConstantVelocityPredictor(), w, 5, progress=False)
    by_key = {(c.thresholds, c.horizon_s): c for c in figures.calibration}
    assert by_key["2000 ft / 250 ft", 60].losses == 2 and by_key["2000 ft / 250 ft", 60].brier == 0.0
    assert by_key["1 nmi / 500 ft", 20].losses == 0 and by_key["1 nmi / 500 ft", 60].losses == 2


def test_pairs_losing_separation_now_and_ground_pairs_are_left_out():
    start = np.array([[0.0, 0.0, ALTITUDE_KM], [0.3, 0.0, ALTITUDE_KM],  # 300 m apart now
                      [0.0, 9.0, 0.38], [1.0, 9.0, 0.38]])  # two taxiing at field elevation, 5 m/s
    velocity = np.array([[0.05, 0.0, 0.0], [0.05, 0.0, 0.0], [0.005, 0.0, 0.0], [0.005, 0.0, 0.0]])
    w = tracks(start, velocity, np.array([0, 0, 1, 1]))
    results = collect(w, cv_samples(w))
    assert all(c.pairs == 0 and c.pairs_lost_now == 1 and c.pairs_not_compared == 1 for c in results)
    assert all(c.brier is None and c.brier_base_rate is None for c in results)


def test_reliability_bins():
    predicted = np.array([0.0, 0.04, 0.1, 0.7, 0.72, 1.0])
    observed = np.array([False, True, False, True, False, True])
    bins = calibration.reliability(predicted, observed)
    assert len(bins) == 11 and (bins[0].low, bins[0].high) == (0.0, 0.0)
    assert [b.pairs for b in bins] == [1, 2, 0, 0, 0, 0, 0, 1, 1, 0, 1]
    assert bins[1].mean_predicted == pytest.approx(0.07) and bins[1].observed_frequency == 0.5
    assert bins[2].mean_predicted is None


def test_pool_equals_scoring_everything_at_once():
    rng = np.random.default_rng(0)
    predicted = rng.integers(0, 26, 50) / 25
    observed = rng.random(50) < predicted
    whole = calibration.calibration("x", DEFAULT, 60, predicted, observed, 3, 1)
    parts = [calibration.calibration("x", DEFAULT, 60, predicted[s], observed[s], n, 0)
             for s, n in ((slice(0, 20), 1), (slice(20, 50), 2))]
    pooled = calibration.pool(parts)
    assert (pooled.pairs, pooled.losses, pooled.pairs_lost_now) == (whole.pairs, whole.losses, 3)
    assert pooled.brier == pytest.approx(whole.brier) and pooled.brier_base_rate == pytest.approx(whole.brier_base_rate)
    for a, b in zip(pooled.reliability, whole.reliability):
        assert a.pairs == b.pairs and a.mean_predicted == pytest.approx(b.mean_predicted)
        assert a.observed_frequency == pytest.approx(b.observed_frequency)
    with pytest.raises(ValueError):
        calibration.pool([whole, calibration.calibration("x", DEFAULT, 20, predicted, observed)])


def test_reliability_plot_only_where_asked(tmp_path):
    w = known_pairs()
    path = tmp_path / "reliability.png"
    calibration.plot_reliability({"cv": collect(w, cv_samples(w))}, path, "test")
    assert path.stat().st_size > 1000


def test_uses_its_own_separation_minima():
    w = head_on()
    tight = {"tight": Separation(horizontal_m=150.0, vertical_m=10.0)}  # the gap is 200 m at t+38 s, 100 m at t+39 s
    within_38, within_39 = collect(w, cv_samples(w), horizons=(38, 39), thresholds=tight)
    assert (within_38.losses, within_39.losses) == (0, 1)
    assert within_38.brier == within_39.brier == 0.0
