"""TrajAirNet-style guide generator (Patrikar et al. 2022), in torch.

Per aircraft: a TCN over the 11 s past and a small CNN over the wind; a graph
attention layer across the aircraft of one scene; a CVAE whose decoder outputs
accelerations that are integrated into `output_steps` future points evenly
spaced over the 120 s horizon (12 at 10 s: the GMR-net guide and TrajAir10;
120 at 1 s: TrajAir1).

Frames and scales (all positions km, model frame):
- Inputs per past step: the position relative to the present (divided by
  RELATIVE_SCALE_KM) and the absolute position (centred by ABSOLUTE_CENTRE_KM,
  divided by ABSOLUTE_SCALE_KM), both clamped to ±INPUT_CLAMP so a single
  ADS-B jump cannot saturate the network. Absolute position matters: traffic
  patterns are fixed to the runway.
- Wind divided by WIND_SCALE_MS.
- Outputs are accelerations in units of ACCELERATION_SCALE_KM × (step/10 s)²,
  i.e. about one rate-one turn at pattern speed, so the network works at O(1).
- Integration p[k+1] = 2 p[k] − p[k−1] + a[k] starts from the present and the
  measured past point one output step earlier (11 s of past cover any step up
  to 10 s, so the first "previous point" is a real observation, not an
  extrapolation: the mean velocity over the last step, which ADS-B jitter
  disturbs less than the last 1 s difference).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
from torch import nn

from utm_predict.predict.base import FUTURE_STEPS, PAST_STEPS
from utm_predict.predict.parallel import by_rows

RELATIVE_SCALE_KM = (0.4, 0.4, 0.05)  # ~10 s of pattern flight; a 500 ft/min climb over 20 s
ABSOLUTE_CENTRE_KM = (0.0, 0.0, 0.6)  # runway threshold, pattern altitude
ABSOLUTE_SCALE_KM = (5.0, 5.0, 0.4)  # the 5 km data radius; below 6000 ft
WIND_SCALE_MS = 10.0
ACCELERATION_SCALE_KM = (0.2, 0.2, 0.02)  # per 10 s step: ~2 m/s² of turn, ~0.2 m/s² vertical
INPUT_CLAMP = 5.0


@dataclass(frozen=True)
class GuideConfig:
    """Network sizes. TrajAirNet's published sizes: tcn_channels (256, 256, 12),
    attention_heads 16, latent_dim 128."""

    output_steps: int = 12
    tcn_channels: tuple[int, ...] = (64, 64, 12)
    kernel_size: int = 4
    wind_features: int = 7
    attention_heads: int = 16
    attention_head_dim: int = 8
    latent_dim: int = 128
    hidden: int = 256

    def __post_init__(self) -> None:
        if FUTURE_STEPS % self.output_steps or FUTURE_STEPS // self.output_steps > PAST_STEPS - 1:
            raise ValueError(f"output_steps must divide {FUTURE_STEPS} into steps of at most "
                             f"{PAST_STEPS - 1} s, got {self.output_steps}")

    @property
    def step_s(self) -> int:
        return FUTURE_STEPS // self.output_steps

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "GuideConfig":
        d = dict(d)
        d["tcn_channels"] = tuple(d["tcn_channels"])
        return cls(**d)


def integrate_accelerations(previous: torch.Tensor, present: torch.Tensor,
                            accelerations: torch.Tensor) -> torch.Tensor:
    """p[k+1] = 2 p[k] − p[k−1] + a[k], from p[−1] = previous, p[0] = present.

    previous, present: (..., 3); accelerations: (..., K, 3) → positions (..., K, 3)
    for k = 1 … K. Written as two running sums (velocity, then position).
    """
    velocity = (present - previous).unsqueeze(-2) + torch.cumsum(accelerations, dim=-2)
    return present.unsqueeze(-2) + torch.cumsum(velocity, dim=-2)


def causal_conv(x: torch.Tensor, conv: nn.Conv1d) -> torch.Tensor:
    """A dilated causal convolution on a time-major (T, N, C_in) tensor → (T, N, C_out).

    The same sum as `conv` over the input left-padded with zeros, without the padding: each
    tap adds one matrix product over the steps where it falls inside the window. Time-major,
    the steps a tap reads (x[:T − shift]) and the steps it adds to (out[shift:]) are contiguous
    blocks of rows, so each is one GEMM with no copy. Over 11 steps at dilations 1 and 2 about a
    quarter of the padded convolution's products are with the padding's zeros.
    """
    steps, n, c_in = x.shape
    kernel, dilation = conv.kernel_size[0], conv.dilation[0]
    rows = x.reshape(steps * n, c_in)
    out = conv.bias.expand(steps, n, conv.out_channels).contiguous()
    for tap in range(kernel):
        shift = dilation * (kernel - 1 - tap)
        if shift < steps:
            out[shift:].view(-1, conv.out_channels).addmm_(rows[:(steps - shift) * n], conv.weight[:, :, tap].t())
    return out


class CausalConvBlock(nn.Module):
    """Two dilated causal convolutions with a residual connection (Bai et al.'s TCN block), on
    time-major (T, N, C) tensors. The weights are kept as `nn.Conv1d`s (the checkpoint's
    layout); `causal_conv` applies them."""

    def __init__(self, c_in: int, c_out: int, kernel_size: int, dilation: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv1d(c_in, c_out, kernel_size, dilation=dilation)
        self.conv2 = nn.Conv1d(c_out, c_out, kernel_size, dilation=dilation)
        self.skip = nn.Conv1d(c_in, c_out, 1) if c_in != c_out else nn.Identity()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = torch.relu(causal_conv(torch.relu(causal_conv(x, self.conv1)), self.conv2))
        return torch.relu(h + (causal_conv(x, self.skip) if isinstance(self.skip, nn.Conv1d) else x))


class SceneAttention(nn.Module):
    """Graph attention (GAT style) among the aircraft that share a scene id.

    Scenes are padded into a (n_scenes, max_size) grid, so memory grows with
    the number of aircraft times the largest scene, not with the batch squared.
    Each aircraft also attends to itself, so a lone aircraft gets its own feature.
    """

    def __init__(self, n_in: int, heads: int, head_dim: int) -> None:
        super().__init__()
        self.heads, self.head_dim = heads, head_dim
        self.project = nn.Linear(n_in, heads * head_dim, bias=False)
        self.score_source = nn.Parameter(torch.randn(heads, head_dim) * head_dim ** -0.5)
        self.score_target = nn.Parameter(torch.randn(heads, head_dim) * head_dim ** -0.5)

    @property
    def n_out(self) -> int:
        return self.heads * self.head_dim

    def forward(self, features: torch.Tensor, scene: torch.Tensor) -> torch.Tensor:
        n = features.shape[0]
        _, scene_index, counts = torch.unique(scene, return_inverse=True, return_counts=True)
        order = torch.argsort(scene_index, stable=True)
        starts = torch.cumsum(counts, 0) - counts
        slot = torch.empty_like(order)
        slot[order] = torch.arange(n) - starts[scene_index[order]]
        grid_shape = (len(counts), int(counts.max()))

        h = self.project(features).view(n, self.heads, self.head_dim)
        grid = h.new_zeros(*grid_shape, self.heads, self.head_dim)
        grid[scene_index, slot] = h
        present = torch.zeros(grid_shape, dtype=torch.bool)
        present[scene_index, slot] = True

        source = (grid * self.score_source).sum(-1)  # (S, M, H)
        target = (grid * self.score_target).sum(-1)
        scores = nn.functional.leaky_relu(source[:, :, None] + target[:, None, :], 0.2)  # (S, M_i, M_j, H)
        scores = scores.masked_fill(~present[:, None, :, None], float("-inf"))
        weights = torch.softmax(scores, dim=2)
        attended = torch.einsum("sijh,sjhd->sihd", weights, grid)
        return nn.functional.elu(attended[scene_index, slot].reshape(n, self.n_out))


def mlp(n_in: int, hidden: int, n_out: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(n_in, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU(),
                         nn.Linear(hidden, n_out))


class GuideNet(nn.Module):
    """The guide generator. All public methods take and return km, model frame."""

    def __init__(self, config: GuideConfig = GuideConfig()) -> None:
        super().__init__()
        self.config = config
        layers, c_in = [], 6  # relative and absolute position per step
        for i, c_out in enumerate(config.tcn_channels):
            layers.append(CausalConvBlock(c_in, c_out, config.kernel_size, dilation=2 ** i))
            c_in = c_out
        self.tcn = nn.Sequential(*layers)
        self.wind_cnn = nn.Sequential(nn.Conv1d(2, 4, 3), nn.ReLU(), nn.Flatten(),
                                      nn.Linear(4 * (PAST_STEPS - 2), config.wind_features))
        own = config.tcn_channels[-1] * PAST_STEPS + config.wind_features  # 11 × 12 + 7 = 139
        self.attention = SceneAttention(own, config.attention_heads, config.attention_head_dim)
        context = own + self.attention.n_out
        n_future = config.output_steps * 3
        self.encoder = mlp(context + n_future, config.hidden, 2 * config.latent_dim)
        self.decoder = mlp(context + config.latent_dim, config.hidden, n_future)
        self.register_buffer("relative_scale", torch.tensor(RELATIVE_SCALE_KM))
        self.register_buffer("absolute_centre", torch.tensor(ABSOLUTE_CENTRE_KM))
        self.register_buffer("absolute_scale", torch.tensor(ABSOLUTE_SCALE_KM))
        self.register_buffer("horizon_steps",
                             torch.arange(1, config.output_steps + 1) * config.step_s / 10.0)
        self.register_buffer("acceleration_scale",
                             torch.tensor(ACCELERATION_SCALE_KM) * (config.step_s / 10) ** 2)

    def target(self, future: torch.Tensor) -> torch.Tensor:
        """The points this network predicts, from a (N, 120, 3) 1 Hz future."""
        return future[:, self.config.step_s - 1::self.config.step_s]

    def own(self, past: torch.Tensor, wind: torch.Tensor) -> torch.Tensor:
        """(N, 11, 3) km, (N, 11, 2) m/s → (N, own) each aircraft's features from its own past and
        wind (the TCN and the wind CNN): what `attend` takes, with nothing of the scene in it."""
        relative = (past - past[:, -1:]) / self.relative_scale
        absolute = (past - self.absolute_centre) / self.absolute_scale
        x = torch.cat([relative, absolute], dim=-1).clamp(-INPUT_CLAMP, INPUT_CLAMP)
        track = by_rows(self.track_features, x)
        weather = self.wind_cnn((wind / WIND_SCALE_MS).transpose(1, 2))
        return torch.cat([track, weather], dim=1)

    def attend(self, own: torch.Tensor, scene: torch.Tensor) -> torch.Tensor:
        """(N, own) features, (N,) scene ids → (N, context): each aircraft's own and attended features."""
        return torch.cat([own, self.attention(own, scene)], dim=1)

    def context(self, past: torch.Tensor, wind: torch.Tensor, scene: torch.Tensor) -> torch.Tensor:
        """(N, 11, 3) km, (N, 11, 2) m/s, (N,) → (N, context) own and attended features."""
        return self.attend(self.own(past, wind), scene)

    def track_features(self, x: torch.Tensor) -> torch.Tensor:
        """(N, 11, 6) scaled past → (N, C·11) TCN features, flattened channel-major as trained."""
        return self.tcn(x.transpose(0, 1).contiguous()).permute(1, 2, 0).flatten(1)

    def encode(self, context: torch.Tensor, past: torch.Tensor, target: torch.Tensor):
        """Posterior mean and log-variance of z given the true target points."""
        # point k lies about k steps of flight away: scale each to O(1)
        horizon = self.relative_scale * self.horizon_steps[:, None]
        relative = ((target - past[:, -1:]) / horizon).clamp(-INPUT_CLAMP, INPUT_CLAMP)
        stats = self.encoder(torch.cat([context, relative.flatten(1)], 1))
        return stats.chunk(2, dim=1)

    def decode(self, context: torch.Tensor, past: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        """context (N, C), past (N, 11, 3), z (N, ..., latent) → (N, ..., output_steps, 3) km."""
        extra = z.shape[1:-1]
        # The first layer on [context, z] split in two: the context half once per aircraft, not per sample.
        first = self.decoder[0]
        n_context = context.shape[1]
        from_context = nn.functional.linear(context, first.weight[:, :n_context], first.bias)
        from_z = nn.functional.linear(z, first.weight[:, n_context:])
        raw = self.decoder[1:](from_context.view(context.shape[0], *(1,) * len(extra), -1) + from_z)
        accelerations = raw.view(*z.shape[:-1], self.config.output_steps, 3) * self.acceleration_scale
        view = (past.shape[0], *(1,) * len(extra), 3)
        previous = past[:, -1 - self.config.step_s].view(view)
        present = past[:, -1].view(view)
        return integrate_accelerations(previous, present, accelerations)

    def loss(self, past, wind, scene, future, kl_weight: float):
        """(total, mse km², kl nats) of one batch: reconstruction through the posterior plus β·KL."""
        target = self.target(future)
        context = self.context(past, wind, scene)
        mean, log_var = self.encode(context, past, target)
        z = mean + torch.randn_like(mean) * torch.exp(0.5 * log_var)
        predicted = self.decode(context, past, z)
        mse = ((predicted - target) ** 2).mean()
        kl = 0.5 * (mean ** 2 + log_var.exp() - 1 - log_var).sum(1).mean()
        return mse + kl_weight * kl, mse, kl

    def sample(self, past, wind, scene, n_samples: int, generator: torch.Generator | None = None,
               z: torch.Tensor | None = None) -> torch.Tensor:
        """Prior samples: (N, n_samples, output_steps, 3) km. `z` (N, S, latent) overrides the draw."""
        context = self.context(past, wind, scene)
        if z is None:
            z = torch.randn(past.shape[0], n_samples, self.config.latent_dim, generator=generator)
        return self.decode(context, past, z)

    def reconstruct(self, past, wind, scene, future, generator: torch.Generator | None = None) -> torch.Tensor:
        """Decode z from the posterior given the true future: (N, output_steps, 3). Its mean
        without a generator, a draw with one."""
        context = self.context(past, wind, scene)
        mean, log_var = self.encode(context, past, self.target(future))
        if generator is not None:
            mean = mean + torch.randn(mean.shape, generator=generator) * torch.exp(0.5 * log_var)
        return self.decode(context, past, mean)
