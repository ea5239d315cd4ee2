"""Training of the guide network: scene batches, early stopping, resumable state.

The network is selected on what the benchmark scores: the best-of-5 ADE of
prior samples (z ~ N(0, I), as at test time) at its own output points, on
windows held out from the training split by scene.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field, asdict
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from utm_predict.offline.trajair import Windows
from utm_predict.predict.domain import TRAJAIR_KBTP_CARD, ModelCard
from utm_predict.predict.gmrnet import GMRNetSettings
from utm_predict.predict.guide import GuideConfig, GuideNet

log = logging.getLogger(__name__)

VALIDATION_SAMPLES = 5  # the benchmark's best-of-N
SECONDS_PER_DAY = 86400


@dataclass(frozen=True)
class GuideTrainingSettings:
    max_epochs: int = 40
    batch_windows: int = 256
    learning_rate: float = 1e-3
    kl_weight: float = 1e-3  # β on KL (nats) against MSE (km²)
    lr_patience: int = 2  # epochs without improvement before the learning rate halves
    stop_patience: int = 5  # … before training stops
    min_learning_rate: float = 1e-5
    max_minutes: float = float("inf")  # wall budget: stop after the epoch that crosses it

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass(frozen=True)
class WindowTensors:
    """A window set as float32 tensors, the network's input."""

    past: torch.Tensor
    wind: torch.Tensor
    scene: torch.Tensor
    future: torch.Tensor

    @classmethod
    def of(cls, windows: Windows) -> "WindowTensors":
        as_float = lambda a: torch.as_tensor(np.asarray(a, dtype=np.float32))
        return cls(as_float(windows.past), as_float(windows.wind), torch.as_tensor(windows.scene),
                   as_float(windows.future))

    def take(self, index: np.ndarray) -> "WindowTensors":
        index = torch.as_tensor(index)
        return WindowTensors(self.past[index], self.wind[index], self.scene[index], self.future[index])

    def __len__(self) -> int:
        return self.past.shape[0]


def split_by_scene(windows: Windows, held_out: float, seed: int, bin_s: int = 1200) -> tuple[np.ndarray, np.ndarray]:
    """(train, held-out) window indices: every scene whose start frame falls in
    one of the randomly chosen time-of-day bins is held out, on every day.

    A bin is long against the 131 s window, so few held-out windows share
    frames with training ones; a scene has one start frame, so scenes stay
    whole; and the split does not depend on the window stride.
    """
    bins = -(-SECONDS_PER_DAY // bin_s)  # frames count seconds from the start of a day
    rng = np.random.default_rng(seed)
    chosen = rng.choice(bins, size=max(1, round(held_out * bins)), replace=False)
    window_bin = windows.start_frame // bin_s
    is_held = np.isin(window_bin, chosen)
    if len(windows) > 1 and (is_held.all() or not is_held.any()):
        # A few hours of recorded traffic can miss every chosen bin: choose among the bins it has,
        # or, all in one bin, hold out every tenth scene.
        occupied = np.unique(window_bin)
        if len(occupied) > 1:
            picked = rng.choice(occupied, size=min(len(occupied) - 1, max(1, round(held_out * len(occupied)))),
                                replace=False)
            is_held = np.isin(window_bin, picked)
        else:
            is_held = np.unique(windows.scene, return_inverse=True)[1] % 10 == 9
    return np.flatnonzero(~is_held), np.flatnonzero(is_held)


def scene_batches(scene: np.ndarray, batch_windows: int, rng: np.random.Generator) -> list[np.ndarray]:
    """Window indices in shuffled batches of whole scenes (attention needs every neighbour)."""
    starts = np.flatnonzero(np.r_[True, scene[1:] != scene[:-1]])
    ends = np.r_[starts[1:], len(scene)]
    order = rng.permutation(len(starts))
    sizes = (ends - starts)[order]
    batch_of_scene = np.cumsum(sizes) // batch_windows
    scene_windows = [np.arange(starts[i], ends[i]) for i in order]
    cuts = np.flatnonzero(np.diff(batch_of_scene)) + 1
    return [np.concatenate(group) for group in np.split(np.array(scene_windows, dtype=object), cuts)]


@torch.no_grad()
def evaluate(net: GuideNet, data: WindowTensors, kl_weight: float, seed: int) -> dict:
    """Held-out loss (through the posterior) and best-of-5 ADE/FDE of prior samples, km."""
    net.eval()
    with torch.random.fork_rng():  # the same draws every epoch, without disturbing training's
        torch.manual_seed(seed)
        loss, mse, kl = net.loss(data.past, data.wind, data.scene, data.future, kl_weight)
        samples = net.sample(data.past, data.wind, data.scene, VALIDATION_SAMPLES)
    error = torch.linalg.norm(samples - net.target(data.future)[:, None], dim=-1)  # (N, S, K)
    return {"loss": float(loss), "mse": float(mse), "kl": float(kl),
            "ade": float(error.mean(-1).min(1).values.mean()), "fde": float(error[..., -1].min(1).values.mean())}


@dataclass
class TrainingState:
    """Everything needed to resume: saved after every epoch."""

    epoch: int = 0
    best_ade: float = float("inf")
    best_epoch: int = -1
    bad_epochs: int = 0
    elapsed_s: float = 0.0
    history: list = field(default_factory=list)


def train_guide(config: GuideConfig, settings: GuideTrainingSettings, train: WindowTensors,
                held_out: WindowTensors, seed: int, state_path: str | Path, label: str = "guide",
                initial: dict | None = None, initial_name: str | None = None) -> tuple[GuideNet, dict]:
    """Fit a guide network; resumes from `state_path` if it holds an unfinished run of the same setup.

    `initial`: a state dict of the same config to start from (fine-tuning), named `initial_name`.
    Returns the best network (by held-out best-of-5 ADE) and the run summary.
    """
    state_path = Path(state_path)
    setup = {"config": config.to_dict(), "settings": settings.to_dict(), "seed": seed,
             "n_train": len(train), "n_held_out": len(held_out), "initial": initial_name}
    torch.manual_seed(seed)
    net = GuideNet(config)
    if initial is not None:
        net.load_state_dict(initial)
    optimiser = torch.optim.Adam(net.parameters(), lr=settings.learning_rate)
    scheduler = torch.optim.lr_scheduler.ReduceLROnPlateau(optimiser, factor=0.5, patience=settings.lr_patience)
    state = TrainingState()
    best_weights = {k: v.clone() for k, v in net.state_dict().items()}
    finished = False
    if state_path.exists():
        saved = torch.load(state_path, weights_only=False)
        if saved["setup"] == setup:
            net.load_state_dict(saved["net"])
            optimiser.load_state_dict(saved["optimiser"])
            scheduler.load_state_dict(saved["scheduler"])
            best_weights = saved["best_net"]
            state = TrainingState(**saved["state"])
            torch.set_rng_state(saved["torch_rng"])
            finished = saved["finished"]
            log.info("%s: resuming %s after epoch %d", label, state_path, state.epoch)
        else:
            log.warning("%s: %s is from a different setup; starting afresh", label, state_path)

    scene = train.scene.numpy()
    while not finished:
        started = time.perf_counter()
        net.train()
        batches = scene_batches(scene, settings.batch_windows, np.random.default_rng([seed, state.epoch]))
        sums = np.zeros(3)
        progress = tqdm(batches, desc=f"{label} epoch {state.epoch + 1}", unit="batch", mininterval=10, leave=False)
        for index in progress:
            part = train.take(index)
            loss, mse, kl = net.loss(part.past, part.wind, part.scene, part.future, settings.kl_weight)
            optimiser.zero_grad()
            loss.backward()
            optimiser.step()
            sums += np.array([loss.item(), mse.item(), kl.item()]) * len(index)
            progress.set_postfix(mse=f"{mse.item():.4f}", kl=f"{kl.item():.1f}", refresh=False)
        train_figures = dict(zip(("loss", "mse", "kl"), sums / len(train)))
        figures = evaluate(net, held_out, settings.kl_weight, seed)
        scheduler.step(figures["ade"])
        state.epoch += 1
        state.elapsed_s += time.perf_counter() - started
        improved = figures["ade"] < state.best_ade
        if improved:
            state.best_ade, state.best_epoch, state.bad_epochs = figures["ade"], state.epoch, 0
            best_weights = {k: v.clone() for k, v in net.state_dict().items()}
        else:
            state.bad_epochs += 1
        lr = optimiser.param_groups[0]["lr"]
        state.history.append({"epoch": state.epoch, "lr": lr, "train": train_figures, "held_out": figures,
                              "elapsed_s": state.elapsed_s})
        log.info("%s epoch %d: train loss %.4f mse %.4f kl %.2f | held-out mse %.4f kl %.2f best-of-%d ADE %.3f "
                 "FDE %.3f km%s | lr %.1e | %.0f s", label, state.epoch, train_figures["loss"], train_figures["mse"],
                 train_figures["kl"], figures["mse"], figures["kl"], VALIDATION_SAMPLES, figures["ade"],
                 figures["fde"], " *" if improved else "", lr, state.elapsed_s)
        finished = (state.epoch >= settings.max_epochs or state.bad_epochs >= settings.stop_patience
                    or lr < settings.min_learning_rate or state.elapsed_s > 60 * settings.max_minutes)
        state_path.parent.mkdir(parents=True, exist_ok=True)
        torch.save({"setup": setup, "net": net.state_dict(), "optimiser": optimiser.state_dict(),
                    "scheduler": scheduler.state_dict(), "best_net": best_weights, "state": asdict(state),
                    "torch_rng": torch.get_rng_state(), "finished": finished}, state_path.with_suffix(".tmp"))
        state_path.with_suffix(".tmp").replace(state_path)  # a kill mid-write leaves the last good state

    net.load_state_dict(best_weights)
    net.eval()
    summary = {"epochs": state.epoch, "best_epoch": state.best_epoch, "held_out_best_of_5_ade_km": state.best_ade,
               "train_minutes": state.elapsed_s / 60, "history": state.history}
    return net, summary


@dataclass(frozen=True)
class GMRNetTrainingOptions:
    """Every `utm-predict train --predictor gmrnet --option KEY=VALUE` setting; the defaults train
    the shipped model (benchmarks/results/selection.md says which were chosen on validation). The
    mixture's defaults are those of `GMRNetSettings`, which the predictor is fitted with."""

    epochs: int = 60  # guide network (TrajAir10), at most
    trajair1_epochs: int = 20  # the 120-point TrajAir1 network; 0 skips it
    kl_weight: float = 0.03
    channels: int = 256  # TCN channels of the first two blocks (as published; chosen on validation)
    latent_dim: int = 128
    hidden: int = 256
    heads: int = 16
    batch_windows: int = 256
    held_out: float = 0.1  # share of train scenes kept for early stopping and model choice
    max_minutes: float = 25.0  # wall budget of each network
    components: int = GMRNetSettings.components
    basis: int | None = GMRNetSettings.basis
    reg_covar: float = GMRNetSettings.reg_covar
    guide_source: str = GMRNetSettings.guide_source
    guide_draws: int = GMRNetSettings.guide_draws

    def guide_config(self, output_steps: int) -> GuideConfig:
        return GuideConfig(output_steps=output_steps, tcn_channels=(self.channels, self.channels, 12),
                           attention_heads=self.heads, latent_dim=self.latent_dim, hidden=self.hidden)

    def network_settings(self, epochs: int) -> GuideTrainingSettings:
        return GuideTrainingSettings(max_epochs=epochs, batch_windows=self.batch_windows,
                                     kl_weight=self.kl_weight, max_minutes=self.max_minutes)

    def mixture_settings(self) -> GMRNetSettings:
        return GMRNetSettings(components=self.components, reg_covar=self.reg_covar, basis=self.basis,
                              guide_source=self.guide_source, guide_draws=self.guide_draws)


def train_gmrnet(windows: Windows, out: str | Path, options: GMRNetTrainingOptions, seed: int, data: dict,
                 card: ModelCard = TRAJAIR_KBTP_CARD, init_from: str | Path | None = None) -> Path:
    """Guide network, TrajAir1 network, then the mixture; one checkpoint at `out`.

    Network state is saved after every epoch beside `out` (`<out>.guide-state.pt`,
    `<out>.trajair1-state.pt`): running the same command again resumes there. They
    are removed once the checkpoint is written, and kept when the run fails.
    `init_from`: a GMR-net checkpoint whose networks both start from (their size
    is taken from it, not from `options`).
    """
    from utm_predict.offline.evaluation import evaluate
    from utm_predict.predict import checkpoint as ckpt
    from utm_predict.predict.gmrnet import GMRNetPredictor, TrajAirNetPredictor

    out = Path(out)
    started = time.perf_counter()
    train_index, held_index = split_by_scene(windows, options.held_out, seed)
    train_windows, held_windows = windows.subset(train_index), windows.subset(held_index)
    log.info("gmrnet: %d training and %d held-out windows", len(train_windows), len(held_windows))
    if min(len(train_windows), len(held_windows)) == 0:
        raise ValueError(f"{len(windows)} windows are too few to hold some out by time of day for early stopping: "
                         f"train on more traffic")
    train_tensors, held_tensors = WindowTensors.of(train_windows), WindowTensors.of(held_windows)
    start = _initial_networks(init_from) if init_from is not None else {}
    init_name = Path(init_from).name if init_from is not None else None
    state_paths = {"guide": Path(f"{out}.guide-state.pt"), "trajair1": Path(f"{out}.trajair1-state.pt")}

    guide_config, guide_initial = start.get("guide", (options.guide_config(12), None))
    guide, guide_summary = train_guide(guide_config, options.network_settings(options.epochs),
                                       train_tensors, held_tensors, seed, state_paths["guide"], "trajair10",
                                       guide_initial, init_name)
    trajair1, trajair1_summary = None, None
    if options.trajair1_epochs > 0:
        trajair1_config, trajair1_initial = start.get("trajair1", (options.guide_config(120), None))
        trajair1, trajair1_summary = train_guide(trajair1_config,
                                                 options.network_settings(options.trajair1_epochs), train_tensors,
                                                 held_tensors, seed, state_paths["trajair1"], "trajair1",
                                                 trajair1_initial, init_name)

    mixture_settings = options.mixture_settings()
    log.info("gmrnet: fitting the mixture %s", mixture_settings)
    predictor, report = GMRNetPredictor.fit(guide, train_windows, mixture_settings, seed=seed, card=card)
    log.info("EM %s after %d iterations in %.1f s, mean log-likelihood %.3f",
             "converged" if report.converged else "stopped", report.iterations, report.seconds,
             report.mean_log_likelihood)

    held_out = {}
    candidates = [predictor, TrajAirNetPredictor(guide, "trajair10")]
    if trajair1 is not None:
        candidates.append(TrajAirNetPredictor(trajair1, "trajair1"))
    for candidate in candidates:
        f = evaluate(candidate, held_windows, VALIDATION_SAMPLES, np.random.default_rng(seed), progress=False)
        held_out[candidate.name] = {"ade_1hz": f.ade_1hz, "fde_1hz": f.fde_1hz, "ade_10s": f.ade_10s,
                                    "fde_10s": f.fde_10s}
        log.info("held-out %s: best-of-5 ADE/FDE 1 Hz %s / %s, 10 s %.3f / %.3f km", candidate.name,
                 f"{f.ade_1hz:.3f}" if f.ade_1hz is not None else "—",
                 f"{f.fde_1hz:.3f}" if f.fde_1hz is not None else "—", f.ade_10s, f.fde_10s)

    summary = {"options": asdict(options), "held_out_windows": len(held_windows), "train_windows": len(train_windows),
               "held_out_best_of_5": held_out, "mixture_em": {"iterations": report.iterations,
                                                               "converged": report.converged,
                                                               "seconds": report.seconds},
               "trajair10_training": _brief(guide_summary), "trajair1_training": _brief(trajair1_summary),
               "total_minutes": (time.perf_counter() - started) / 60}
    predictor.data = dict(data, **summary, **({"init_from": init_name} if init_name else {}))
    ckpt.save(out, predictor.to_checkpoint(trajair1=trajair1))
    for state_path in state_paths.values():  # they exist to resume; tens of MB once the checkpoint is written
        state_path.unlink(missing_ok=True)
    log.info("wrote %s (%.1f MB) after %.1f min", out, out.stat().st_size / 1e6, summary["total_minutes"])
    return out


def _initial_networks(path: str | Path) -> dict[str, tuple[GuideConfig, dict]]:
    """The networks of a GMR-net checkpoint, by name ("guide", "trajair1"), to start training from."""
    from utm_predict.predict import checkpoint as ckpt

    stored = ckpt.load(path, kind="gmrnet")
    networks = {"guide": (GuideConfig.from_dict(stored.settings["guide_config"]), stored.state["guide"])}
    if "trajair1" in stored.state:
        networks["trajair1"] = (GuideConfig.from_dict(stored.settings["trajair1_config"]), stored.state["trajair1"])
    log.info("starting from the networks of %s (%s)", path, ", ".join(networks))
    return networks


def _brief(summary: dict | None) -> dict | None:
    """A training summary without the per-epoch history (that stays in the log)."""
    return None if summary is None else {k: v for k, v in summary.items() if k != "history"}
