"""GMR-net (Xiang & Chen) and the TrajAirNet baselines behind the predictor interface.

GMR-net: the guide network proposes 12 points at 10 s; a Gaussian mixture
over [past, guide, 1 Hz future] is conditioned on [past, guide] and turns each
guide into a 120-point future. One guide (z ~ N(0, I)) per sample, then one
mixture draw per guide.

x = [past, absolute km (33), guide as offsets from the present (36)];
y = the future as offsets from the present (360), optionally as PCA
coefficients. All km, model frame.

TrajAir10 and TrajAir1 are the guide network alone, asked for 12 points at
10 s or for all 120 at 1 s. TrajAir10's 12 points are interpolated linearly
(from the present) to the 1 Hz grid so the daemon can use it; `output_steps`
tells the evaluation which points it really predicts.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
import torch

from utm_predict.predict import checkpoint as ckpt
from utm_predict.predict.base import FUTURE_STEPS, PAST_STEPS, PastBatch, Windows, straight_between
from utm_predict.predict.domain import TRAJAIR_KBTP_CARD, ModelCard
from utm_predict.predict.guide import GuideConfig, GuideNet
from utm_predict.predict.mixture import (EMReport, GaussianMixture, LinearBasis, fit_gaussian_mixture,
                                         mixture_arrays, mixture_from_arrays)
from utm_predict.predict.parallel import by_rows

PAST_FEATURES = PAST_STEPS * 3
GUIDE_SOURCES = ("prior", "mean", "posterior", "posterior_sample")


@dataclass(frozen=True)
class GMRNetSettings:
    """The mixture's fit settings; the defaults are the shipped model's (`train --option` reads them too,
    `offline.guide_training.GMRNetTrainingOptions`; benchmarks/results/selection.md says how they were chosen)."""

    components: int = 150
    reg_covar: float = 1e-4  # km² (or km² per PCA coefficient) on each covariance diagonal
    basis: int | None = 12  # PCA coefficients for the future; None fits all 360 values
    # Which guide the mixture is fitted with: a prior draw as at test time, the
    # z = 0 decode, or the decode of the posterior's mean or of a posterior draw
    # given the true future.
    guide_source: str = "posterior_sample"
    guide_draws: int = 1  # prior guides per training window (each one a mixture training vector)
    max_iter: int = 100
    tol: float = 1e-3

    def __post_init__(self) -> None:
        if self.guide_source not in GUIDE_SOURCES:
            raise ValueError(f"guide_source must be one of {', '.join(GUIDE_SOURCES)}, got {self.guide_source!r}")


def _tensor(a: np.ndarray) -> torch.Tensor:
    return torch.as_tensor(np.asarray(a, dtype=np.float32))


def _draw_latent(rng: np.random.Generator, shape: tuple[int, ...]) -> torch.Tensor:
    """z from the caller's generator, so a seeded rng repeats predictions exactly."""
    return torch.from_numpy(rng.standard_normal(shape, dtype=np.float32))


def mixture_inputs(past: np.ndarray, guide: np.ndarray) -> np.ndarray:
    """(N, 11, 3) past and (N, D, 12, 3) guides → (N·D, 69) conditioning vectors, window-major."""
    n, d = guide.shape[:2]
    offsets = (guide - past[:, None, -1:, :]).reshape(n, d, -1)
    past_flat = np.broadcast_to(past.reshape(n, 1, PAST_FEATURES), (n, d, PAST_FEATURES))
    return np.concatenate([past_flat, offsets], -1).reshape(n * d, -1)


class FastConditional:
    """Sampling from a `ConditionalMixture` in float32 torch, for the 50 ms budget.

    x = [shared, own]: `shared` (the past) is the same for all samples of one
    aircraft, `own` (the guide) differs per sample. With the shared dimensions
    first, each whitener L_xx⁻¹ = [[A, 0], [C, B]] is lower triangular, so
    ||L_xx⁻¹ x − m||² = ||W s − m||² + ||B g||² + 2 gᵀ Bᵀ (C s − m_g) with W the
    whitener's shared columns: the first term is a quadratic form in the past
    alone, once per aircraft (in float64: it sums large terms that cancel),
    and per sample only the guide's pairwise products and one cross product
    are left. The chosen component's regression and conditional Cholesky
    factor are then gathered per sample and applied as batched products.
    """

    def __init__(self, conditional, shared_dims: int, centre: np.ndarray) -> None:
        w = conditional.whitener
        k, dx, _ = w.shape
        if not np.allclose(np.triu(w, 1), 0.0):
            raise ValueError("whiteners must be lower triangular (x dimensions in order)")
        p = shared_dims
        self.k, self.p, self.dg = k, p, dx - p
        # Queries are centred (in float64 here, float32 at query time) so float32
        # never subtracts two large whitened values.
        self.centre = _tensor(centre)
        whitened_mean = conditional.whitened_mean - w @ centre  # (K, dx), centred
        shared_columns = w[:, :, :p]  # (K, dx, p)
        # ||W s − m||² = sᵀ WᵀW s − 2 sᵀ Wᵀ m + ||m||², the quadratic as pairwise products of s.
        self.shared_quadratic = _pairwise_form(shared_columns)  # (p(p+1)/2, K) float64
        self.shared_linear = torch.from_numpy(-2.0 * np.einsum("kai,ka->ik", shared_columns, whitened_mean))
        self.shared_constant = torch.from_numpy((whitened_mean ** 2).sum(1))
        own_block = w[:, p:, p:]  # (K, dg, dg): B, whitened own part = B own
        self.quadratic = _pairwise_form(own_block).float()  # (dg(dg+1)/2, K): ||B own||² from own's pairs
        # Bᵀ (C s − m_g) = (BᵀC) s − Bᵀ m_g: the per-aircraft vector the guide is dotted with.
        own_t = own_block.transpose(0, 2, 1)
        self.cross_from_shared = _tensor((own_t @ w[:, p:, :p]).transpose(2, 0, 1).reshape(p, -1))  # (p, K·dg)
        self.cross_offset = _tensor(np.einsum("kij,kj->ki", own_t, whitened_mean[:, p:]))  # (K, dg)
        self.log_norm = torch.as_tensor(conditional.log_norm, dtype=torch.float32)
        self.shared_regression = _tensor(conditional.regression[:, :, :p].reshape(-1, p).T.copy())  # (p, K·dy)
        self.own_regression = _tensor(conditional.regression[:, :, p:])  # (K, dy, dg)
        self.y_offset = _tensor(conditional.y_offset + conditional.regression @ centre)
        self.chol = _tensor(conditional.chol_cond)  # (K, dy, dy)
        self.dy = self.y_offset.shape[1]

    def centred(self, shared: torch.Tensor, own: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return shared - self.centre[:self.p], own - self.centre[self.p:]

    def posterior(self, shared: torch.Tensor, own: torch.Tensor) -> torch.Tensor:
        """shared (A, p), own (A, S, dg) → (A, S, K) p(component | x); softmax is the log-sum-exp step."""
        shared, own = self.centred(shared, own)
        a = own.shape[0]
        wide = shared.double()
        from_shared = (_pairs(wide) @ self.shared_quadratic + wide @ self.shared_linear
                       + self.shared_constant).float()  # (A, K)
        towards = (shared @ self.cross_from_shared).view(a, self.k, self.dg) - self.cross_offset  # (A, K, dg)
        quadratic = _pairs(own) @ self.quadratic  # (A, S, K)
        cross = own @ towards.transpose(1, 2)  # (A, S, K)
        distance = from_shared[:, None] + quadratic + 2.0 * cross
        return torch.softmax(self.log_norm - 0.5 * distance, dim=-1)

    def sample_one(self, shared: torch.Tensor, own: torch.Tensor, uniform: torch.Tensor,
                   noise: torch.Tensor) -> torch.Tensor:
        """One draw per (aircraft, sample): uniforms (A, S) in [0, 1), normals (A, S, dy) → (A, S, dy)."""
        a, s = own.shape[:2]
        cdf = torch.cumsum(self.posterior(shared, own), dim=-1)
        threshold = (uniform * cdf[..., -1]).unsqueeze(-1)
        component = torch.searchsorted(cdf, threshold, right=True).squeeze(-1).clamp(max=self.k - 1)  # (A, S)
        shared, own = self.centred(shared, own)
        from_past = (shared @ self.shared_regression).view(a, self.k, self.dy)
        mean = (self.y_offset[component] + torch.gather(from_past, 1, component[..., None].expand(a, s, self.dy))
                + (self.own_regression[component] @ own[..., None]).squeeze(-1))
        return mean + (self.chol[component] @ noise[..., None]).squeeze(-1)


def _pairwise_form(factor: np.ndarray) -> torch.Tensor:
    """(K, r, d) factors F → (d(d+1)/2, K) float64: ||F v||² per component as one product of v's
    pairwise products (`_pairs`) against FᵀF, off-diagonal terms counted twice."""
    gram = np.einsum("kai,kaj->kij", factor, factor)
    upper = np.triu_indices(factor.shape[2])
    twice = np.where(upper[0] == upper[1], 1.0, 2.0)
    return torch.from_numpy((gram[:, upper[0], upper[1]] * twice).T.copy())


def _pairs(v: torch.Tensor) -> torch.Tensor:
    """(..., d) → (..., d(d+1)/2) products v_i v_j for i ≤ j in row-major order (np.triu_indices'):
    one slice product per i, much faster than gathering both factors by index."""
    return torch.cat([v[..., i:i + 1] * v[..., i:] for i in range(v.shape[-1])], dim=-1)


class _GuideNetPredictor:
    """What the predictors on a guide network share: the `SceneModel` split between each
    aircraft's own features and the scene's attention over them."""

    net: GuideNet

    def own_features(self, batch: PastBatch) -> np.ndarray:
        with torch.inference_mode():
            return self.net.own(_tensor(batch.positions), _tensor(batch.wind)).numpy()

    def predict(self, batch: PastBatch, n_samples: int, rng: np.random.Generator) -> np.ndarray:
        with torch.inference_mode():
            own = self.net.own(_tensor(batch.positions), _tensor(batch.wind))
            return self._draw(batch, own, np.arange(len(batch)), n_samples, rng)

    def predict_members(self, batch: PastBatch, own: np.ndarray, wanted: np.ndarray, n_samples: int,
                        rng: np.random.Generator) -> np.ndarray:
        with torch.inference_mode():
            return self._draw(batch, _tensor(own), np.flatnonzero(wanted), n_samples, rng)

    def _draw(self, batch: PastBatch, own: torch.Tensor, rows: np.ndarray, n_samples: int,
              rng: np.random.Generator) -> np.ndarray:
        """Samples (R, n_samples, 120, 3) km of the batch's `rows`, whose scenes attend over `own`."""
        raise NotImplementedError


class TrajAirNetPredictor(_GuideNetPredictor):
    """The guide network alone: TrajAir10 (12 points at 10 s) or TrajAir1 (120 at 1 s)."""

    stochastic = True

    def __init__(self, net: GuideNet, name: str, card: ModelCard = TRAJAIR_KBTP_CARD) -> None:
        self.net = net.eval()
        self.name = name
        self.card = card
        self.output_steps = net.config.output_steps

    def _draw(self, batch: PastBatch, own: torch.Tensor, rows: np.ndarray, n_samples: int,
              rng: np.random.Generator) -> np.ndarray:
        context = self.net.attend(own, torch.as_tensor(batch.scene))[rows]
        positions = batch.positions[rows]
        z = _draw_latent(rng, (len(rows), n_samples, self.net.config.latent_dim))
        points = self.net.decode(context, _tensor(positions), z).double().numpy()
        if self.output_steps == FUTURE_STEPS:
            return points
        return straight_between(points, positions[:, -1])


class GMRNetPredictor(_GuideNetPredictor):
    name = "gmrnet"
    stochastic = True
    output_steps = FUTURE_STEPS

    def __init__(self, net: GuideNet, mixture: GaussianMixture, basis: LinearBasis | None,
                 settings: GMRNetSettings, data: dict | None = None, seed: int = 0,
                 card: ModelCard = TRAJAIR_KBTP_CARD) -> None:
        self.x_dim = PAST_FEATURES + net.config.output_steps * 3
        expected = self.x_dim + (basis.size if basis is not None else FUTURE_STEPS * 3)
        if mixture.dim != expected:
            raise ValueError(f"mixture has {mixture.dim} dimensions, expected {expected}")
        self.net = net.eval()
        self.mixture, self.basis, self.settings = mixture, basis, settings
        self.data = data or {}
        self.seed = seed
        self.card = card
        self.conditional = mixture.condition(slice(0, self.x_dim))
        self.fast = FastConditional(self.conditional, PAST_FEATURES, mixture.weights @ mixture.means[:, :self.x_dim])
        self.y_dim = self.conditional.y_dim
        if basis is not None:  # decode PCA coefficients straight to 1 Hz offsets inside torch
            self.basis_components = _tensor(basis.components)
            self.basis_mean = _tensor(basis.mean)

    def _draw(self, batch: PastBatch, own: torch.Tensor, rows: np.ndarray, n_samples: int,
              rng: np.random.Generator) -> np.ndarray:
        a = len(rows)
        z = _draw_latent(rng, (a, n_samples, self.net.config.latent_dim))
        uniform = torch.from_numpy(rng.random((a, n_samples), dtype=np.float32))
        noise = _draw_latent(rng, (a, n_samples, self.y_dim))
        context = self.net.attend(own, torch.as_tensor(batch.scene))[rows]
        positions = batch.positions[rows]
        # Past the scene's attention each aircraft is on its own: its rows can run in parallel.
        y = by_rows(self._sample_rows, context, _tensor(positions), z, uniform, noise)
        offsets = y.double().numpy().reshape(a, n_samples, FUTURE_STEPS, 3)
        return offsets + positions[:, None, -1:, :]

    def _sample_rows(self, context: torch.Tensor, past: torch.Tensor, z: torch.Tensor, uniform: torch.Tensor,
                     noise: torch.Tensor) -> torch.Tensor:
        """Each aircraft's guides (from latents z) and its 1 Hz future offsets drawn given them."""
        a, n_samples = z.shape[:2]
        guide_offsets = (self.net.decode(context, past, z) - past[:, None, -1:]).reshape(a, n_samples, -1)
        y = self.fast.sample_one(past.reshape(a, PAST_FEATURES), guide_offsets, uniform, noise)
        return y @ self.basis_components + self.basis_mean if self.basis is not None else y

    @staticmethod
    def training_guides(net: GuideNet, windows: Windows, source: str, draws: int, seed: int) -> np.ndarray:
        """(N, draws, 12, 3) km: the guides the mixture is fitted with (see GMRNetSettings.guide_source)."""
        past, wind, scene = _tensor(windows.past), _tensor(windows.wind), torch.as_tensor(windows.scene)
        with torch.inference_mode():
            if source == "prior":
                guide = net.sample(past, wind, scene, draws, torch.Generator().manual_seed(seed))
            elif source == "mean":
                guide = net.sample(past, wind, scene, 1, z=torch.zeros(len(windows), 1, net.config.latent_dim))
            else:
                generator = torch.Generator().manual_seed(seed) if source == "posterior_sample" else None
                guide = net.reconstruct(past, wind, scene, _tensor(windows.future), generator)[:, None]
        return guide.double().numpy()

    @classmethod
    def fit(cls, net: GuideNet, windows: Windows, settings: GMRNetSettings = GMRNetSettings(), seed: int = 0,
            data: dict | None = None, progress: bool = True,
            card: ModelCard = TRAJAIR_KBTP_CARD) -> tuple["GMRNetPredictor", EMReport]:
        """Fit the mixture on `windows` (in the frame of `card.site`) and guides drawn from `net`."""
        draws = settings.guide_draws if settings.guide_source == "prior" else 1
        guide = cls.training_guides(net, windows, settings.guide_source, draws, seed)
        x = mixture_inputs(windows.past, guide)
        y = (windows.future - windows.past[:, -1:]).reshape(len(windows), -1)
        basis = LinearBasis.fit(y, settings.basis) if settings.basis is not None else None
        target = basis.encode(y) if basis is not None else y
        target = np.repeat(target, draws, axis=0)  # x rows run window-major, draws within
        mixture, report = fit_gaussian_mixture(np.hstack([x, target]), settings.components, settings.reg_covar,
                                               settings.max_iter, settings.tol, seed=seed, progress=progress)
        data = dict(data or {}, mixture_windows=int(len(windows)))
        return cls(net, mixture, basis, settings, data, seed, card=card), report

    def to_checkpoint(self, trajair1: GuideNet | None = None, figures: dict | None = None) -> ckpt.Checkpoint:
        arrays = mixture_arrays(self.mixture, self.basis)
        settings = dict(asdict(self.settings), guide_config=_config_dict(self.net.config))
        state = {"guide": self.net.state_dict()}
        if trajair1 is not None:
            settings["trajair1_config"] = _config_dict(trajair1.config)
            state["trajair1"] = trajair1.state_dict()
        data = dict(self.data, **({"figures": figures} if figures else {}))
        return ckpt.Checkpoint("gmrnet", settings, data, self.seed, arrays, state, card=self.card)

    @classmethod
    def from_checkpoint(cls, checkpoint: ckpt.Checkpoint) -> "GMRNetPredictor":
        settings = dict(checkpoint.settings)
        net = _net_from(checkpoint, settings.pop("guide_config"), "guide")
        settings.pop("trajair1_config", None)
        try:
            fit_settings = GMRNetSettings(**settings)
        except TypeError as exc:
            raise ckpt.CheckpointError(f"gmrnet checkpoint settings do not match this build: {exc}") from None
        mixture, basis = mixture_from_arrays(checkpoint.array, fit_settings.basis is not None)
        return cls(net, mixture, basis, fit_settings, checkpoint.data, checkpoint.seed, card=checkpoint.card)


def _config_dict(config: GuideConfig) -> dict:
    d = config.to_dict()
    d["tcn_channels"] = list(d["tcn_channels"])  # plain types only in a weights-only checkpoint
    return d


def _net_from(checkpoint: ckpt.Checkpoint, config: dict, key: str) -> GuideNet:
    if key not in checkpoint.state:
        raise ckpt.CheckpointError(f"{checkpoint.kind} checkpoint has no {key!r} network")
    net = GuideNet(GuideConfig.from_dict(config))
    try:
        net.load_state_dict(checkpoint.state[key])
    except RuntimeError as exc:
        raise ckpt.CheckpointError(f"{key} network does not match its stored config: {exc}") from None
    return net.eval()


def load_gmrnet(checkpoint: ckpt.Checkpoint) -> GMRNetPredictor:
    return GMRNetPredictor.from_checkpoint(checkpoint)


def load_trajair(checkpoint: ckpt.Checkpoint, name: str) -> TrajAirNetPredictor:
    """'trajair10': the GMR-net guide network itself; 'trajair1': the 120-point network stored beside it."""
    if name == "trajair10":
        return TrajAirNetPredictor(_net_from(checkpoint, checkpoint.settings["guide_config"], "guide"), name,
                                   checkpoint.card)
    if "trajair1_config" not in checkpoint.settings:
        raise ckpt.CheckpointError(f"{checkpoint.kind} checkpoint holds no TrajAir1 network")
    return TrajAirNetPredictor(_net_from(checkpoint, checkpoint.settings["trajair1_config"], "trajair1"), name,
                               checkpoint.card)
