"""GMR-net, its guide network and the TrajAirNet baselines: stages, frames, the shipped model."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from utm_predict.offline.trajair import Windows
from utm_predict.offline.evaluation import evaluate
from utm_predict.predict import checkpoint as ckpt
from utm_predict.predict.base import FUTURE_STEPS, PastBatch
from utm_predict.predict import parallel
from utm_predict.predict.gmrnet import GMRNetPredictor, GMRNetSettings, TrajAirNetPredictor, load_gmrnet
from utm_predict.predict.guide import GuideConfig, GuideNet, causal_conv, integrate_accelerations
from utm_predict.offline.guide_training import GMRNetTrainingOptions, WindowTensors, scene_batches, split_by_scene
from utm_predict.predict.registry import load_predictor

FIXTURE = Path(__file__).parent / "fixtures" / "gmrnet_windows.npz"
TINY = GuideConfig(tcn_channels=(8, 8, 4), attention_heads=2, attention_head_dim=4, latent_dim=4, hidden=16)

# The shipped GMR-net on the fixture windows, best of 5, 1 Hz, seed 0: measured
# 0.396 km (0.35 to 0.40 over seeds 0-2; the constant-velocity line scores ~1.6).
# The bound leaves room for float noise across thread counts and other seeds.
SHIPPED_FIXTURE_BOUND_KM = 0.55


@pytest.fixture(scope="module")
def windows() -> Windows:
    """29 windows cut from the four test splits (2 multi-aircraft and 3 single-aircraft scenes each)."""
    with np.load(FIXTURE) as f:
        return Windows(**{k: f[k] for k in ("past", "future", "wind", "scene", "aircraft", "start_frame")})


def tiny_net(output_steps: int = 12, seed: int = 0) -> GuideNet:
    torch.manual_seed(seed)
    return GuideNet(GuideConfig(**{**TINY.to_dict(), "output_steps": output_steps})).eval()


def tensors(w: Windows):
    t = WindowTensors.of(w)
    return t.past, t.wind, t.scene, t.future


def test_integration_matches_hand_computed_case():
    previous = torch.tensor([0.0, 0.0, 0.0])
    present = torch.tensor([1.0, 0.0, 0.0])
    a = torch.tensor([[0.0, 1.0, 0.0], [0.0, 0.0, 0.0], [1.0, 0.0, -1.0]])
    # v1 = (1,0,0)+(0,1,0) → p1 = (2,1,0); v2 = v1 → p2 = (3,2,0); v3 = (2,1,−1) → p3 = (5,3,−1)
    expected = torch.tensor([[2.0, 1.0, 0.0], [3.0, 2.0, 0.0], [5.0, 3.0, -1.0]])
    assert torch.allclose(integrate_accelerations(previous, present, a), expected)


@pytest.mark.parametrize("output_steps", [12, 120])
def test_zero_acceleration_is_constant_velocity_from_the_measured_past(output_steps):
    net = tiny_net(output_steps)
    torch.nn.init.zeros_(net.decoder[-1].weight)
    torch.nn.init.zeros_(net.decoder[-1].bias)
    past = torch.zeros(2, 11, 3)
    past[:, :, 0] = torch.arange(11.0) * 0.04  # 40 m/s along the runway
    past[:, :, 2] = 0.6
    guide = net.sample(past, torch.zeros(2, 11, 2), torch.tensor([0, 0]), 3)
    assert guide.shape == (2, 3, output_steps, 3)
    step = 120 // output_steps
    t = torch.arange(1, output_steps + 1) * step
    expected = torch.stack([0.4 + 0.04 * t, torch.zeros_like(t), torch.full_like(t, 0.6, dtype=torch.float)], -1)
    assert torch.allclose(guide, expected.expand_as(guide), atol=1e-5)


@pytest.mark.parametrize("kernel, dilation", [(4, 1), (4, 2), (4, 4), (1, 1), (3, 8)])
def test_causal_convolution_is_the_left_padded_convolution(kernel, dilation):
    """The time-major convolution skips the padding's zeros: the same sums, and the same gradients."""
    torch.manual_seed(0)
    conv = torch.nn.Conv1d(5, 7, kernel, dilation=dilation).double()
    x = torch.randn(9, 5, 11, dtype=torch.float64, requires_grad=True)
    padded = torch.nn.functional.conv1d(torch.nn.functional.pad(x, ((kernel - 1) * dilation, 0)), conv.weight,
                                        conv.bias, dilation=dilation)
    ours = causal_conv(x.permute(2, 0, 1), conv).permute(1, 2, 0)
    np.testing.assert_allclose(ours.detach().numpy(), padded.detach().numpy(), rtol=0, atol=1e-12)
    weights = torch.randn_like(padded)
    expected = torch.autograd.grad((padded * weights).sum(), (x, conv.weight, conv.bias))
    got = torch.autograd.grad((ours * weights).sum(), (x, conv.weight, conv.bias))
    for e, g in zip(expected, got):
        np.testing.assert_allclose(g.numpy(), e.numpy(), rtol=0, atol=1e-12)


def test_stage_shapes_on_a_tiny_scene(windows):
    net = tiny_net()
    past, wind, scene, future = tensors(windows)
    context = net.context(past, wind, scene)
    assert context.shape == (len(windows), 4 * 11 + 7 + 2 * 4)
    mean, log_var = net.encode(context, past, net.target(future))
    assert mean.shape == log_var.shape == (len(windows), 4)
    assert net.target(future).shape == (len(windows), 12, 3)
    assert torch.equal(net.target(future)[:, -1], future[:, -1])
    guides = net.sample(past, wind, scene, 5)
    assert guides.shape == (len(windows), 5, 12, 3)
    # an untrained net still starts from the present: the first guide point is within ~1 km of it
    assert torch.linalg.norm(guides[:, :, 0] - past[:, None, -1], dim=-1).max() < 1.5


def test_attention_stays_within_a_scene_and_ignores_order(windows):
    net = tiny_net()
    past, wind, scene, _ = tensors(windows)
    context = net.context(past, wind, scene)
    moved = past.clone()
    other = scene != scene[1]
    moved[other] += torch.tensor([1.0, -1.0, 0.1])  # every aircraft outside scene[1]'s scene
    in_scene = ~other
    assert torch.allclose(net.context(moved, wind, scene)[in_scene], context[in_scene], atol=1e-6)
    assert not torch.allclose(net.context(moved, wind, scene)[other], context[other])
    order = torch.randperm(len(scene), generator=torch.Generator().manual_seed(1))
    assert torch.allclose(net.context(past[order], wind[order], scene[order]), context[order], atol=1e-5)


def test_scene_batches_keep_scenes_whole(windows):
    batches = scene_batches(windows.scene, 5, np.random.default_rng(0))
    assert sorted(np.concatenate(batches).tolist()) == list(range(len(windows)))
    for index in batches:
        for s in np.unique(windows.scene[index]):
            assert set(np.flatnonzero(windows.scene == s)) <= set(index.tolist())


def test_held_out_split_is_by_scene(windows):
    train, held = split_by_scene(windows, 0.3, seed=0, bin_s=600)
    assert len(train) and len(held)
    assert not set(windows.scene[train]) & set(windows.scene[held])


def test_one_training_step_reduces_the_loss(windows):
    net = tiny_net().train()
    past, wind, scene, future = tensors(windows)
    optimiser = torch.optim.Adam(net.parameters(), lr=1e-3)

    def loss() -> torch.Tensor:
        torch.manual_seed(3)  # the same posterior draw before and after the step
        return net.loss(past, wind, scene, future, kl_weight=1e-3)[0]

    before = loss()
    optimiser.zero_grad()
    before.backward()
    optimiser.step()
    assert loss().item() < before.item()


def test_trajair10_interpolates_between_its_points(windows):
    predictor = TrajAirNetPredictor(tiny_net(), "trajair10")
    samples = predictor.predict(windows.batch(), 2, np.random.default_rng(0))
    assert samples.shape == (len(windows), 2, FUTURE_STEPS, 3)
    assert predictor.output_steps == 12
    again = predictor.predict(windows.batch(), 2, np.random.default_rng(0))
    np.testing.assert_array_equal(samples, again)
    # 5 s is halfway from the present to the 10 s point
    np.testing.assert_allclose(samples[:, :, 4], 0.5 * (windows.past[:, None, -1] + samples[:, :, 9]), atol=1e-6)


@pytest.fixture(scope="module")
def tiny_gmrnet(windows) -> GMRNetPredictor:
    settings = GMRNetSettings(components=2, basis=4, reg_covar=1e-3, guide_source="prior", guide_draws=2)
    predictor, _ = GMRNetPredictor.fit(tiny_net(), windows, settings, seed=0, progress=False)
    return predictor


def test_gmrnet_samples_in_the_model_frame(tiny_gmrnet, windows):
    samples = tiny_gmrnet.predict(windows.batch(), 5, np.random.default_rng(0))
    assert samples.shape == (len(windows), 5, FUTURE_STEPS, 3)
    assert np.isfinite(samples).all()
    # offsets are added back to the present: the first second lies near it
    assert np.linalg.norm(samples[:, :, 0] - windows.past[:, None, -1], axis=-1).mean() < 0.5
    np.testing.assert_array_equal(samples, tiny_gmrnet.predict(windows.batch(), 5, np.random.default_rng(0)))


def test_fast_sampler_matches_the_mixture(tiny_gmrnet):
    c = tiny_gmrnet.conditional
    rng = np.random.default_rng(0)
    x = tiny_gmrnet.mixture.means[rng.integers(0, 2, 6), :tiny_gmrnet.x_dim] + rng.normal(size=(6, tiny_gmrnet.x_dim)) * 0.05
    shared = torch.as_tensor(x[:3, :33], dtype=torch.float32)  # 3 aircraft × 2 samples
    own = torch.as_tensor(x[:, 33:].reshape(3, 2, -1), dtype=torch.float32)
    full = np.concatenate([np.repeat(x[:3, :33], 2, axis=0), x[:, 33:]], axis=1)
    expected = np.exp(c.log_posterior(full))
    # float32, with the guide's distance expanded into one product: component probabilities within 1e-3.
    np.testing.assert_allclose(tiny_gmrnet.fast.posterior(shared, own).reshape(6, -1).numpy(), expected, atol=1e-3)
    # without noise, a draw lies on the regression line of the component its uniform picks
    u = np.array([0.1, 0.4, 0.6, 0.9, 0.3, 0.7])
    y = tiny_gmrnet.fast.sample_one(shared, own, torch.as_tensor(u, dtype=torch.float32).reshape(3, 2),
                                    torch.zeros(3, 2, tiny_gmrnet.y_dim))
    picked = (np.cumsum(expected, axis=1) <= u[:, None]).sum(1)
    line = c.y_offset[picked] + np.einsum("qyx,qx->qy", c.regression[picked], full)
    np.testing.assert_allclose(y.reshape(6, -1).numpy(), line, rtol=1e-4, atol=1e-4)


def test_checkpoint_round_trip(tiny_gmrnet, windows, tmp_path):
    trajair1 = tiny_net(120, seed=1)
    path = ckpt.save(tmp_path / "g.pt", tiny_gmrnet.to_checkpoint(trajair1=trajair1))
    loaded = load_gmrnet(ckpt.load(path, kind="gmrnet"))
    rng = lambda: np.random.default_rng(4)
    np.testing.assert_allclose(loaded.predict(windows.batch(), 3, rng()),
                               tiny_gmrnet.predict(windows.batch(), 3, rng()), atol=1e-6)
    for name, steps in (("trajair10", 12), ("trajair1", 120)):
        p = load_predictor(name, checkpoint=str(path))
        assert p.output_steps == steps
        assert p.predict(windows.batch(), 2, rng()).shape == (len(windows), 2, FUTURE_STEPS, 3)


def test_shipped_model_is_close_to_the_truth_on_real_windows(windows):
    predictor = load_predictor("gmrnet")
    assert predictor.name == "gmrnet"
    figures = evaluate(predictor, windows, 5, np.random.default_rng(0), progress=False)
    assert figures.ade_1hz < SHIPPED_FIXTURE_BOUND_KM
    for name in ("trajair10", "trajair1"):
        p = load_predictor(name)
        assert p.predict(PastBatch(windows.past[:3], windows.wind[:3], windows.scene[:3]), 2,
                         np.random.default_rng(0)).shape == (3, 2, FUTURE_STEPS, 3)


def test_the_fit_defaults_and_the_train_option_defaults_are_the_shipped_models():
    shipped = load_predictor("gmrnet")
    assert shipped.settings == GMRNetSettings() == GMRNetTrainingOptions().mixture_settings()


@pytest.mark.parametrize("name", ["gmrnet", "trajair1"])
def test_members_predicted_from_their_features_are_the_whole_prediction(name, windows):
    """`predict` is `predict_members` over every row with the features made now."""
    predictor = load_predictor(name)
    batch = windows.batch()
    whole = predictor.predict(batch, 3, np.random.default_rng(5))
    every = predictor.predict_members(batch, predictor.own_features(batch), np.ones(len(batch), bool), 3,
                                      np.random.default_rng(5))
    np.testing.assert_array_equal(every, whole)


def test_one_member_drawn_alone_attends_to_its_scene_through_the_features_given(windows):
    # TrajAir1 draws only its latents, row by row: its first row's draws are the same alone or with the rest.
    predictor = load_predictor("trajair1")
    crowded = np.flatnonzero(np.bincount(windows.scene) > 1)[0]
    scene = windows.batch(windows.scene == crowded)
    own = predictor.own_features(scene)
    first = np.zeros(len(scene), bool)
    first[0] = True
    alone = predictor.predict_members(scene, own, first, 3, np.random.default_rng(5))
    # (to float rounding: a one-row product rounds otherwise than a many-row one)
    np.testing.assert_allclose(alone[0], predictor.predict(scene, 3, np.random.default_rng(5))[0], atol=1e-6)
    # Its neighbours' features matter: with theirs from another past it is drawn otherwise.
    others = own.copy()
    others[1:] = predictor.own_features(windows.batch(windows.scene != crowded))[:len(scene) - 1]
    moved = predictor.predict_members(scene, others, first, 3, np.random.default_rng(5))
    assert np.abs(moved - alone).max() > 1e-4


def test_a_batch_split_across_threads_is_the_batch_in_one_piece(windows):
    predictor = load_predictor("gmrnet")
    many = PastBatch(np.repeat(windows.past, 8, axis=0), np.repeat(windows.wind, 8, axis=0),
                     np.repeat(windows.scene, 8))
    assert len(many) >= 2 * parallel.MIN_ROWS_PER_THREAD
    try:
        parallel.set_threads(1)
        one = predictor.predict(many, 2, np.random.default_rng(3))
        parallel.set_threads(2)
        split = predictor.predict(many, 2, np.random.default_rng(3))
    finally:
        parallel.set_threads(0)
    np.testing.assert_array_equal(split, one)
