"""Conflict detection agrees with straight-line closest approach and only compares near pairs."""

from __future__ import annotations

import math

import numpy as np
import pytest

from utm_predict import config
from utm_predict.airspace import AirspaceRules, AirspaceState
from utm_predict.config import Separation
from utm_predict.conflict import ConflictDetector
from utm_predict.predict.base import PAST_STEPS, PastBatch
from utm_predict.predict.cv import ConstantVelocityPredictor

H, V = 609.6, 76.2
LOOKAHEAD = 120.0


UAS_H, UAS_V = 76.2, 30.5


def _detector() -> ConflictDetector:
    return ConflictDetector(AirspaceRules(Separation(horizontal_m=H, vertical_m=V),
                                          Separation(horizontal_m=UAS_H, vertical_m=UAS_V), config.load().ground),
                            LOOKAHEAD)


def _state(n: int, on_ground=None, manned_at_field_level=None, manned=None, parked=None) -> AirspaceState:
    """Airborne manned aircraft unless told otherwise."""
    def flags(values, default):
        return np.full(n, default) if values is None else np.asarray(values, bool)
    return AirspaceState(flags(on_ground, False), flags(manned_at_field_level, False), flags(manned, True),
                         flags(parked, False))


def _predict(now, velocity):
    """Straight-line pasts through `now` at `velocity`, predicted by the constant-velocity predictor."""
    now, velocity = np.asarray(now, float), np.asarray(velocity, float)
    past = now[:, None] + np.arange(-(PAST_STEPS - 1), 1)[None, :, None] * velocity[:, None]
    return ConstantVelocityPredictor().predict(PastBatch.single_scene(past), 1, np.random.default_rng(0))


def _detect(now, velocity, on_ground=(False, False), ids=("AAAAAA", "BBBBBB"), at_field_level=None, manned=None,
            parked=None):
    samples = _predict(now, velocity)
    return _detector().detect(list(ids), np.asarray(now, float), samples,
                              _state(len(ids), on_ground, at_field_level, manned, parked))


def _closed_form_entry(dp, dv) -> float | None:
    """First time in [0, lookahead] with |Δp_h + Δv_h t| < H and |Δz + Δv_z t| < V, or None."""
    a = dv[0] ** 2 + dv[1] ** 2
    b = 2 * (dp[0] * dv[0] + dp[1] * dv[1])
    c = dp[0] ** 2 + dp[1] ** 2 - H**2
    if a == 0:
        h_lo, h_hi = (-math.inf, math.inf) if c < 0 else (math.inf, -math.inf)
    else:
        disc = b * b - 4 * a * c
        if disc <= 0:
            return None
        h_lo, h_hi = (-b - math.sqrt(disc)) / (2 * a), (-b + math.sqrt(disc)) / (2 * a)
    if dv[2] == 0:
        v_lo, v_hi = (-math.inf, math.inf) if abs(dp[2]) < V else (math.inf, -math.inf)
    else:
        v_lo, v_hi = sorted(((-V - dp[2]) / dv[2], (V - dp[2]) / dv[2]))
    lo, hi = max(h_lo, v_lo, 0.0), min(h_hi, v_hi, LOOKAHEAD)
    return lo if lo < hi else None


GEOMETRIES = {
    # name: (positions now, velocities), metres and m/s ENU
    "head-on": ([[-5000, 0, 300], [5000, 200, 310]], [[50, 0, 0], [-50, 0, 0]]),
    "crossing": ([[0, -4000, 300], [-3000, 0, 300]], [[0, 60, 0], [45, 0, 0]]),
    "overtaking": ([[-3000, 100, 500], [0, 0, 500]], [[70, 0, 0], [40, 0, 0]]),
    "climb-through": ([[0, 0, 300], [300, 0, 0]], [[40, 0, 0], [40, 0, 3]]),
    "descending crossing": ([[0, -3000, 600], [-2500, 0, 300]], [[0, 50, -4], [50, 0, 0]]),
}


@pytest.mark.parametrize("name", GEOMETRIES)
def test_time_to_loss_matches_straight_line_closest_approach(name: str) -> None:
    now, velocity = (np.asarray(x, float) for x in GEOMETRIES[name])
    entry = _closed_form_entry(now[1] - now[0], velocity[1] - velocity[0])
    assert entry is not None, "the geometry must lose separation"
    (conflict,) = _detect(now, velocity)
    assert conflict.aircraft == ("AAAAAA", "BBBBBB")
    assert conflict.probability == 1.0 and not conflict.current_los
    assert abs(conflict.time_to_los_s - entry) <= 1.0


def test_closest_approach_distances_of_a_head_on_pass() -> None:
    (conflict,) = _detect(*GEOMETRIES["head-on"])
    assert conflict.min_horizontal_m == pytest.approx(200.0, abs=50.0)  # the lateral offset, at 1 s resolution
    assert conflict.min_vertical_m == pytest.approx(10.0)


def test_parallel_tracks_outside_separation_are_not_a_conflict() -> None:
    assert not _detect([[0, 0, 300], [0, 1000, 300]], [[50, 0, 0], [50, 0, 0]])
    # Same track, one above the other by more than the vertical separation.
    assert not _detect([[0, 0, 300], [0, 0, 400]], [[50, 0, 0], [50, 0, 0]])


def test_head_on_that_meets_after_the_lookahead_is_not_a_conflict() -> None:
    now, velocity = [[-8000, 0, 300], [8000, 0, 300]], [[50, 0, 0], [-50, 0, 0]]  # LoS at 154 s
    assert _closed_form_entry(np.subtract(*now[::-1]), np.subtract(*velocity[::-1])) is None
    assert not _detect(now, velocity)


def test_current_loss_of_separation() -> None:
    (conflict,) = _detect([[0, 0, 300], [300, 0, 320]], [[40, 0, 0], [0, 40, 0]])
    assert conflict.current_los and conflict.probability == 1.0 and conflict.time_to_los_s == 0.0
    assert conflict.min_horizontal_m <= 300.0


def test_two_parked_aircraft_are_not_a_conflict_but_a_landing_over_one_is() -> None:
    parked = [[0, 0, 0], [25, 0, 0]]
    assert not _detect(parked, np.zeros((2, 3)), on_ground=(True, True))
    (conflict,) = _detect([[0, 0, 0], [-3000, 0, 150]], [[0, 0, 0], [50, 0, -2.5]], on_ground=(True, False))
    assert conflict.probability == 1.0


def test_a_take_off_roll_past_a_holding_aircraft_is_not_a_conflict_but_a_low_pass_is() -> None:
    holding, rolling = [0, 80, 0], [-600, 0, 2]
    velocity = [[0, 0, 0], [40, 0, 0]]
    assert not _detect([holding, rolling], velocity, on_ground=(True, False), at_field_level=(True, True))
    # The same pass 150 m up is airborne traffic over a parked aircraft.
    low_pass = [-600, 0, 70]
    (conflict,) = _detect([holding, low_pass], velocity, on_ground=(True, False), at_field_level=(True, False))
    assert conflict.current_los
    # Only manned runway traffic is left out: a UAV on the ground beside the runway, not parked (nothing says
    # it cannot leave), is judged against the roll; a parked one, disarmed on its pad, is not.
    (conflict,) = _detect([holding, rolling], velocity, on_ground=(True, False), at_field_level=(False, True),
                          manned=(False, True))
    assert conflict.current_los
    assert not _detect([holding, rolling], velocity, on_ground=(True, False), at_field_level=(False, True),
                       manned=(False, True), parked=(True, False))


def test_two_uavs_are_held_to_the_uas_minima_and_a_uav_and_a_manned_aircraft_to_the_manned_ones() -> None:
    # Abeam at 150 m, level: inside 609.6 m, outside the UAS volume's 76.2 m.
    abeam = [[0, 0, 40], [0, 150, 40]]
    velocity = [[10, 0, 0], [10, 0, 0]]
    assert not _detect(abeam, velocity, manned=(False, False))
    (conflict,) = _detect(abeam, velocity, manned=(False, True))
    assert conflict.current_los
    # Head-on 20 m apart laterally: the UAS minima do apply.
    (conflict,) = _detect([[-600, 0, 40], [600, 20, 40]], [[10, 0, 0], [-10, 0, 0]], manned=(False, False))
    assert conflict.time_to_los_s == pytest.approx((1200 - UAS_H) / 20, abs=1.0)


def test_probability_is_the_share_of_losing_sample_pairs() -> None:
    # A at the origin, hovering; B's 4 samples: two pass through, two stay 2 km away.
    now = np.array([[0.0, 0, 100], [3000.0, 0, 100]])
    t = np.arange(1, 121)[:, None]
    a = np.broadcast_to(now[0], (1, 4, 120, 3))
    through = now[1] + t * [-50.0, 0, 0]
    away = now[1] + t * [0.0, 0, 0] + [0, 2000, 0]
    b = np.stack([through, away, through, away])[None]
    (conflict,) = _detector().detect(["A", "B"], now, np.concatenate([a, b]), _state(2))
    assert conflict.probability == pytest.approx((4 * 2) / (4 * 4))
    assert conflict.time_to_los_s == conflict.earliest_time_to_los_s == math.floor((3000 - H) / 50) + 1
    assert conflict.min_horizontal_m == pytest.approx(0.0)


def test_each_horizon_counts_only_the_losses_within_it() -> None:
    """One sample pair in 25 loses separation at 5 s, twenty at 100 s: p within 20 s is 1/25, not 21/25."""
    now = np.array([[0.0, 0, 300], [20_000.0, 0, 300]])
    t = np.arange(1, 121)[:, None]
    a = np.broadcast_to(now[0], (5, 120, 3))  # A hovers in all five samples
    # Five B samples: one reaches A at about 5 s, four at about 100 s (both well inside 609.6 m then).
    early = now[0] + [H + 300.0, 0, 0] - t * [60.0, 0, 0]
    late = now[0] + [100 * 50.0 + H - 10, 0, 0] - t * [50.0, 0, 0]
    b = np.stack([early, late, late, late, late])
    (conflict,) = _detector().detect(["A", "B"], now, np.stack([a, b]), _state(2))
    # Every A sample is the same hover, so each B sample stands for 5 of the 25 sample pairs.
    assert conflict.probability_within(20) == pytest.approx(5 / 25)
    assert conflict.probability_within(120) == pytest.approx(25 / 25)
    assert conflict.earliest_time_to_los_s == 6
    assert conflict.time_to_los_s == 100


def test_a_conflict_set_comes_sorted_by_pair_and_its_figures_are_those_of_its_records() -> None:
    """The arrays an alert level judges give, to the bit, what each pair's record says."""
    rng = np.random.default_rng(5)
    a, s = 40, 5
    now = np.column_stack([rng.uniform(-8000, 8000, (a, 2)), rng.uniform(0, 400, a)])
    velocity = np.column_stack([rng.normal(0, 50, (a, 2)), rng.normal(0, 3, a)])
    t = np.arange(1, 121)[None, None, :, None]
    samples = now[:, None, None] + t * (velocity[:, None, None] + rng.normal(0, 1.0, (a, s, 1, 3)))
    ids = [f"{(k * 17) % a:02d}" for k in range(a)]  # not in order
    conflicts = _detector().detect(ids, now, samples, _state(a))
    records = list(conflicts)
    assert len(records) > 5 and [c.aircraft for c in records] == sorted(tuple(sorted(c.aircraft)) for c in records)
    for horizon in (10, 45.5, 120):
        assert conflicts.probability_within(horizon).tolist() == [c.probability_within(horizon) for c in records]
    assert conflicts.time_to_los_s.tolist() == [c.time_to_los_s for c in records]
    assert conflicts.earliest_time_to_los_s.tolist() == [c.earliest_time_to_los_s for c in records]


def test_broad_phase_keeps_only_the_near_pair_among_a_thousand() -> None:
    rng = np.random.default_rng(7)
    # 1000 aircraft on a 6.25 km grid over 200 km, 15 m/s in random directions: none can meet in 120 s.
    grid = np.stack(np.meshgrid(np.arange(32), np.arange(32)), -1).reshape(-1, 2)[:1000] * 6250.0 - 100_000
    heading = rng.uniform(0, 2 * np.pi, 1000)
    now = np.column_stack([grid, rng.uniform(200, 1500, 1000)])
    velocity = np.column_stack([15 * np.sin(heading), 15 * np.cos(heading), np.zeros(1000)])
    # Replace the aircraft at one grid point by a head-on pair converging on it.
    centre = now[500].copy()
    now = np.vstack([np.delete(now, 500, axis=0), centre - [1500, 0, 0], centre + [1500, 0, 0]])
    velocity = np.vstack([np.delete(velocity, 500, axis=0), [[15, 0, 0], [-15, 0, 0]]])
    ids = [f"{k:06X}" for k in range(len(now))]
    detector = _detector()
    conflicts = detector.detect(ids, now, _predict(now, velocity), _state(len(now)))
    assert [c.aircraft for c in conflicts] == [(ids[-2], ids[-1])]
    assert conflicts[0].time_to_los_s == pytest.approx((3000 - H) / 30, abs=1.0)
    assert 1 <= detector.last_candidate_pairs <= 10  # of 499,500 pairs


def test_bad_shapes_are_refused() -> None:
    with pytest.raises(ValueError, match="samples"):
        _detector().detect(["A", "B"], np.zeros((2, 3)), np.zeros((2, 1, 60, 3)), _state(2))


def test_broad_phase_never_drops_a_pair_that_loses_separation() -> None:
    rng = np.random.default_rng(11)
    a, s = 60, 3
    now = np.column_stack([rng.uniform(-15_000, 15_000, (a, 2)), rng.uniform(0, 600, a)])
    velocity = np.column_stack([rng.normal(0, 50, (a, 2)), rng.normal(0, 3, a)])
    t = np.arange(1, 121)[None, None, :, None]
    turn = rng.normal(0, 0.3, (a, s, 1, 3))  # the samples fan out
    samples = now[:, None, None] + t * (velocity[:, None, None] + turn)
    conflicts = _detector().detect([f"{k:02d}" for k in range(a)], now, samples, _state(a))

    expected = {}
    for i in range(a):
        for j in range(i + 1, a):
            gap = samples[i][:, None] - samples[j][None]
            los = (np.hypot(gap[..., 0], gap[..., 1]) < H) & (np.abs(gap[..., 2]) < V)
            if los.any():
                expected[(f"{i:02d}", f"{j:02d}")] = los.any(axis=-1).mean()
    assert len(expected) > 3
    assert {c.aircraft: c.probability for c in conflicts} == pytest.approx(expected)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_the_pruned_narrow_phase_equals_the_brute_force_one_on_dense_scenes(seed: int) -> None:
    """150 aircraft in a 6 km terminal area, five wandering samples each, manned and UAS, some on
    the ground: the same conflicts, first-loss seconds and closest approaches to the last bit."""
    from brute_force_narrow import BruteForceDetector

    rng = np.random.default_rng(seed)
    a, s = 150, 5
    now = np.column_stack([rng.uniform(-3000, 3000, (a, 2)), rng.uniform(0, 900, a)])
    velocity = np.column_stack([rng.normal(0, 30, (a, 2)), rng.normal(0, 2, a)])
    t = np.arange(1, 121)[None, None, :, None]
    wander = np.cumsum(rng.normal(0, 2.0, (a, s, 120, 3)), axis=2)  # samples that turn and climb apart
    samples = now[:, None, None] + t * velocity[:, None, None] + wander
    uas = rng.random(a) < 0.4
    state = _state(a, on_ground=rng.random(a) < 0.05, manned_at_field_level=(now[:, 2] < 30) & ~uas, manned=~uas)
    ids = [f"{k:03d}" for k in range(a)]
    rules = AirspaceRules.from_config(config.load())
    pruned = ConflictDetector(rules, 120).detect(ids, now, samples, state)
    brute = BruteForceDetector(rules, 120).detect(ids, now, samples, state)
    assert len(brute) > 20
    assert pruned == brute


def test_a_pair_losing_separation_now_and_never_again_is_a_current_conflict_alike_in_both_phases() -> None:
    from brute_force_narrow import BruteForceDetector

    now = np.array([[0.0, 0.0, 500.0], [50.0, 0.0, 500.0]])
    velocity = np.array([[-400.0, 0.0, 0.0], [400.0, 0.0, 0.0]])  # 850 m apart a second later
    samples = _predict(now, velocity)
    rules = _detector().rules
    pruned = ConflictDetector(rules, LOOKAHEAD).detect(["A", "B"], now, samples, _state(2))
    assert [c.current_los for c in pruned] == [True]
    assert pruned == BruteForceDetector(rules, LOOKAHEAD).detect(["A", "B"], now, samples, _state(2))


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_the_broad_phase_finds_every_pair_an_all_pairs_box_test_finds_and_in_pair_order(seed: int) -> None:
    """Dense scenes with manned aircraft and UAS, some on the ground, and exempt pairs: the candidate
    pairs are exactly the pairs whose scaled boxes come within the widest separation on every axis
    and that the rules let conflict, sorted by pair."""
    rng = np.random.default_rng(seed)
    a, s = 300, 5
    now = np.column_stack([rng.uniform(-6000, 6000, (a, 2)), rng.uniform(0, 900, a)])
    velocity = np.column_stack([rng.normal(0, 30, (a, 2)), rng.normal(0, 2, a)])
    t = np.arange(1, 121)[None, None, :, None]
    samples = now[:, None, None] + t * velocity[:, None, None] + np.cumsum(rng.normal(0, 2.0, (a, s, 120, 3)), axis=2)
    uas = rng.random(a) < 0.4
    state = _state(a, on_ground=rng.random(a) < 0.05, manned_at_field_level=(now[:, 2] < 30) & ~uas, manned=~uas)
    exempt = rng.integers(0, a, (40, 2))
    exempt = exempt[exempt[:, 0] != exempt[:, 1]]
    detector = ConflictDetector(AirspaceRules.from_config(config.load()), 120)
    first, second = detector._candidates(now, samples, state, exempt)

    widest = detector.rules.widest
    points = np.concatenate([now[:, None], samples.reshape(a, -1, 3)], axis=1)
    scale = np.array([1.0, 1.0, widest.horizontal_m / widest.vertical_m])
    centre = (points.min(axis=1) + points.max(axis=1)) / 2 * scale
    half = (points.max(axis=1) - points.min(axis=1)) / 2 * scale
    i, j = np.triu_indices(a, 1)
    keep = np.all(np.abs(centre[i] - centre[j]) <= half[i] + half[j] + widest.horizontal_m, axis=1)
    keep &= detector.rules.may_conflict(state, i, j)
    keep &= ~np.isin(i * a + j, exempt.min(axis=1) * a + exempt.max(axis=1))
    assert 1000 < keep.sum() < len(i)
    assert np.array_equal(first, i[keep]) and np.array_equal(second, j[keep])
