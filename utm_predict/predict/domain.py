"""Where a trained model may be trusted, and the constant-velocity fallback outside it.

Every checkpoint carries a `ModelCard`: the site it was trained at (its frame)
and its domain, the cylinder and aircraft classes its training traffic
covered. A model trained on TrajAir knows KBTP's manned fixed-wing traffic
within about 5 km of the field and below 6,000 ft; at another site, for any
other aircraft class (UAVs, rotorcraft, gliders, balloons), or without the
11 s of gap-free history it was trained on, its output is an extrapolation
nobody measured. Those aircraft are predicted by constant velocity instead,
and each alert names the predictor that produced it.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from utm_predict import geo
from utm_predict.core import AircraftClass
from utm_predict.predict.base import FUTURE_STEPS, PastBatch, Predictor, SceneModel
from utm_predict.predict.cv import ConstantVelocityPredictor
from utm_predict.units import FOOT


@dataclass(frozen=True)
class ModelDomain:
    """A cylinder in the model frame (km): radius around the frame origin and an altitude
    ceiling, and the aircraft classes the model learnt."""

    radius_km: float
    ceiling_km: float
    classes: frozenset[AircraftClass]

    def contains(self, past_km: np.ndarray, classes: Sequence[AircraftClass]) -> np.ndarray:
        """(A, T, 3) km pasts and A classes → (A,) bool, True when the class is known to the
        model and every past point lies inside."""
        horizontal = np.hypot(past_km[..., 0], past_km[..., 1])
        inside = (horizontal <= self.radius_km) & (past_km[..., 2] > 0.0) & (past_km[..., 2] <= self.ceiling_km)
        known = np.fromiter((c in self.classes for c in classes), bool, len(classes))
        return inside.all(axis=-1) & known

    @classmethod
    def covering(cls, positions_km: np.ndarray, classes) -> "ModelDomain":
        """The smallest domain holding every point of (…, 3) km training positions."""
        points = np.asarray(positions_km, float).reshape(-1, 3)
        if len(points) == 0:
            raise ValueError("no training positions to take a model domain from")
        return cls(float(np.hypot(points[:, 0], points[:, 1]).max()), float(points[:, 2].max()),
                   frozenset(AircraftClass(c) for c in classes))

    def to_dict(self) -> dict:
        return {"radius_km": self.radius_km, "ceiling_km": self.ceiling_km,
                "classes": sorted(c.value for c in self.classes)}

    @classmethod
    def from_dict(cls, values: dict) -> "ModelDomain":
        return cls(float(values["radius_km"]), float(values["ceiling_km"]),
                   frozenset(AircraftClass(c) for c in values["classes"]))

    def describe(self) -> str:
        return (f"within {self.radius_km:.1f} km of the threshold, below {self.ceiling_km * 1000:.0f} m MSL, "
                f"classes {', '.join(sorted(c.value for c in self.classes))}")


# TrajAir kept traffic within 5 km of KBTP and below 6,000 ft MSL (shared/data/trajair README);
# measured from the runway 08 threshold the farthest training point is 5.87 km away. Its
# traffic is the ADS-B of a non-towered general-aviation field: manned fixed-wing aircraft,
# many of them without an emitter category.
TRAJAIR_KBTP = ModelDomain(radius_km=5.9, ceiling_km=6000 * FOOT / 1000, classes=frozenset({
    AircraftClass.LIGHT, AircraftClass.SMALL, AircraftClass.LARGE, AircraftClass.UNKNOWN}))


@dataclass(frozen=True)
class ModelCard:
    """Where a model was trained and where it may be trusted; saved in its checkpoint."""

    site: geo.Site  # the frame it was trained in
    domain: ModelDomain

    def to_dict(self) -> dict:
        return {"site": self.site.to_dict(), "domain": self.domain.to_dict()}

    @classmethod
    def from_dict(cls, values: dict) -> "ModelCard":
        return cls(geo.Site.from_dict(values["site"]), ModelDomain.from_dict(values["domain"]))


TRAJAIR_KBTP_CARD = ModelCard(geo.KBTP_SITE, TRAJAIR_KBTP)


class GuardedPredictor:
    """A trained model inside its domain, constant velocity for everything else."""

    def __init__(self, model: Predictor, domain: ModelDomain | None) -> None:
        self.model = model
        self.domain = domain
        self.fallback = model if domain is None else ConstantVelocityPredictor()

    @property
    def name(self) -> str:
        return self.model.name

    def predict(self, batch: PastBatch, complete: np.ndarray, classes: Sequence[AircraftClass], n_samples: int,
                rng: np.random.Generator) -> tuple[np.ndarray, list[str]]:
        """Samples (A, n_samples, 120, 3) km and the name of the predictor used for each aircraft.

        `complete` marks the aircraft whose 11 s history is real and gap-free; `classes` says
        what each aircraft is.
        """
        a = len(batch)
        if self.domain is None:
            return self.model.predict(batch, n_samples, rng), [self.model.name] * a
        trusted = self.by_model(batch, complete, classes)
        samples = np.empty((a, n_samples, FUTURE_STEPS, 3))
        if trusted.any():
            samples[trusted] = self.model.predict(batch.take(trusted), n_samples, rng)
        if not trusted.all():
            # Deterministic: one straight line serves every sample.
            samples[~trusted] = self.fallback.predict(batch.take(~trusted), 1, rng)
        return samples, [self.model.name if t else self.fallback.name for t in trusted]

    @property
    def scene_model(self) -> bool:
        """Whether the model's aircraft attend to their scene (`base.SceneModel`)."""
        return isinstance(self.model, SceneModel)

    def own_features(self, batch: PastBatch) -> np.ndarray:
        """The model's `SceneModel.own_features` of aircraft inside its domain (`by_model`)."""
        return self.model.own_features(batch)

    def predict_members(self, batch: PastBatch, own: np.ndarray, wanted: np.ndarray, n_samples: int,
                        rng: np.random.Generator) -> np.ndarray:
        """The model's `SceneModel.predict_members` over aircraft inside its domain (`by_model`)."""
        return self.model.predict_members(batch, own, wanted, n_samples, rng)

    def by_model(self, batch: PastBatch, complete: np.ndarray, classes: Sequence[AircraftClass]) -> np.ndarray:
        """(A,) bool: the aircraft `predict` gives to the model, the others to the fallback."""
        if self.domain is None:
            return np.ones(len(batch), dtype=bool)
        return np.asarray(complete, bool) & self.domain.contains(batch.positions, classes)
