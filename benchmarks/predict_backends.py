"""GMR-net prediction time by inference backend of the guide network's TCN, on one batch.

The batch is the daemon's at N aircraft on the spread layout (benchmarks/scale.py): real
TrajAir validation windows (the held-out part of the train splits, all four subsets), dealt
into scenes of `--per-scene` aircraft, 5 samples each, one intra-op thread as the daemon
runs. Every backend predicts that same batch with the same seed; the TCN is the part each
backend replaces, the rest of GMR-net stays as shipped. `time-major` is the shipped TCN,
`padded-conv1d` the same weights as left-padded `nn.Conv1d`s (how it ran before), and the
compilers and quantizers are given the padded form, which is what they take;
`time-major-threads` is the shipped TCN with the batch split across every usable core.

Prints, per backend: the one-time cost (building, compiling or exporting, plus the first
call), per-call median and p90 after a warm-up, the share of its samples more than 1 m from
the shipped code's and the largest difference, and for the padded and approximate (int8)
backends the best-of-5 ADE on `--validation-windows` validation windows against the shipped
code's on the same windows and seed. The ONNX Runtime row needs `pip install onnx onnxruntime`
(not dependencies of the project); a backend that cannot run is reported as failed.

    python benchmarks/predict_backends.py [--data ../shared/data/trajair] [--aircraft 1000] [--repeats 10]
        [--backend time-major --backend padded-conv1d --backend compile ...]
"""

from __future__ import annotations

import argparse
import copy
import io
import time
import warnings
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch
from torch import nn

from utm_predict.offline.evaluation import evaluate
from utm_predict.offline.trajair import SUBSETS, Windows, concatenate, load_windows
from utm_predict.predict.base import PastBatch
from utm_predict.predict.gmrnet import GMRNetPredictor
from utm_predict.predict import parallel
from utm_predict.predict.guide import INPUT_CLAMP, GuideNet
from utm_predict.predict.registry import load_predictor

DEFAULT_DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "trajair"


def tcn_input(net: GuideNet, past_km: np.ndarray) -> torch.Tensor:
    """(N, 6, 11): what `GuideNet.context` feeds its TCN."""
    past = torch.as_tensor(past_km, dtype=torch.float32)
    relative = (past - past[:, -1:]) / net.relative_scale
    absolute = (past - net.absolute_centre) / net.absolute_scale
    return torch.cat([relative, absolute], dim=-1).clamp(-INPUT_CLAMP, INPUT_CLAMP).transpose(1, 2).contiguous()


class PaddedBlock(nn.Module):
    """A TCN block as a zero-left-padded `nn.Conv1d` pair on (N, C, T): how the guide network ran
    before its time-major convolution, and the layout the compilers and quantizers take."""

    def __init__(self, block: nn.Module) -> None:
        super().__init__()
        self.conv1, self.conv2, self.skip = block.conv1, block.conv2, block.skip
        self.pad = (self.conv1.kernel_size[0] - 1) * self.conv1.dilation[0]

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = torch.relu(self.conv1(nn.functional.pad(x, (self.pad, 0))))
        h = torch.relu(self.conv2(nn.functional.pad(h, (self.pad, 0))))
        return torch.relu(h + self.skip(x))


def padded(tcn: nn.Sequential) -> nn.Sequential:
    return nn.Sequential(*(PaddedBlock(block) for block in tcn))


class ConvLayout(nn.Module):
    """Runs a (N, C, T) TCN where the guide network hands over time-major (T, N, C) tensors."""

    def __init__(self, inner: nn.Module) -> None:
        super().__init__()
        self.inner = inner

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.inner(x.permute(1, 2, 0).contiguous()).permute(2, 0, 1)


class OnnxTCN(nn.Module):
    """The TCN exported to ONNX and run by ONNX Runtime on one thread."""

    def __init__(self, tcn: nn.Module, example: torch.Tensor) -> None:
        super().__init__()
        import onnxruntime

        buffer = io.BytesIO()
        torch.onnx.export(tcn, (example,), buffer, input_names=["x"], output_names=["y"],
                          dynamic_axes={"x": {0: "n"}, "y": {0: "n"}}, dynamo=False)
        options = onnxruntime.SessionOptions()
        options.intra_op_num_threads = options.inter_op_num_threads = 1
        self.session = onnxruntime.InferenceSession(buffer.getvalue(), options, providers=["CPUExecutionProvider"])

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.from_numpy(self.session.run(None, {"x": x.numpy()})[0])


class Im2colTCN(nn.Module):
    """Each causal convolution as one Linear over its gathered taps, so dynamic int8
    quantization (which covers Linear, not Conv1d) applies to it."""

    def __init__(self, tcn: nn.Sequential) -> None:
        super().__init__()
        self.blocks = nn.ModuleList()
        for block in tcn:
            convs = nn.ModuleList([_as_linear(block.conv1), _as_linear(block.conv2)])
            skip = _as_linear(block.skip) if isinstance(block.skip, nn.Conv1d) else nn.Identity()
            self.blocks.append(nn.ModuleList([convs, nn.ModuleList([skip])]))
        self.geometry = [(b.conv1.kernel_size[0], b.conv1.dilation[0]) for b in tcn]

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = x.transpose(1, 2)  # (N, L, C)
        for (convs, (skip,)), (k, d) in zip(self.blocks, self.geometry):
            inner = h
            for conv in convs:
                inner = torch.relu(conv(_taps(inner, k, d)))
            h = torch.relu(inner + skip(h))
        return h.transpose(1, 2)


def _as_linear(conv: nn.Conv1d) -> nn.Linear:
    linear = nn.Linear(conv.in_channels * conv.kernel_size[0], conv.out_channels)
    linear.weight.data = conv.weight.detach().permute(0, 2, 1).reshape(conv.out_channels, -1).clone()
    linear.bias.data = conv.bias.detach().clone()
    return linear


def _taps(h: torch.Tensor, k: int, d: int) -> torch.Tensor:
    """(N, L, C) → (N, L, k·C): the causal (left zero-padded) inputs each output step sees, oldest first."""
    padded = nn.functional.pad(h, (0, 0, (k - 1) * d, 0))
    length = h.shape[1]
    return torch.cat([padded[:, j * d:j * d + length] for j in range(k)], dim=-1)


def static_int8(tcn: nn.Module, calibration: torch.Tensor, float_modules: tuple[str, ...] = ()) -> nn.Module:
    """FX graph-mode static int8 (x86/fbgemm, per-channel weights), activation ranges from `calibration`;
    `float_modules` (names inside the TCN) stay float32."""
    from torch.ao.quantization import get_default_qconfig_mapping
    from torch.ao.quantization.quantize_fx import convert_fx, prepare_fx

    mapping = get_default_qconfig_mapping("x86")
    for module in float_modules:
        mapping.set_module_name(module, None)
    prepared = prepare_fx(copy.deepcopy(tcn).eval(), mapping, example_inputs=(calibration[:8],))
    with torch.no_grad():
        prepared(calibration)
    return convert_fx(prepared)


def backends(calibration: torch.Tensor, example: torch.Tensor) -> dict[str, Callable[[nn.Module], nn.Module]]:
    """name → builds the replacement TCN from the shipped time-major one (float32, 1 thread throughout)."""
    def script(tcn):
        with torch.inference_mode():
            return torch.jit.freeze(torch.jit.script(copy.deepcopy(tcn).eval()))

    def trace(tcn):
        with torch.inference_mode():
            return torch.jit.freeze(torch.jit.trace(copy.deepcopy(tcn).eval(), example))

    def dynamic_linear(tcn):
        return torch.ao.quantization.quantize_dynamic(Im2colTCN(tcn).eval(), {nn.Linear}, dtype=torch.qint8)

    built = {
        # The daemon's batch size changes every cycle: one dynamic-shape graph, not one per size.
        "compile": lambda tcn: torch.compile(tcn, dynamic=True),
        "compile-max-autotune": lambda tcn: torch.compile(tcn, dynamic=True, mode="max-autotune-no-cudagraphs"),
        "jit-script-frozen": script,
        "jit-trace-frozen": trace,
        "onnxruntime": lambda tcn: OnnxTCN(tcn, example),
        "int8-dynamic-im2col-linear": dynamic_linear,
        "int8-static-conv": lambda tcn: static_int8(tcn, calibration),
        # Only the three 256 × 256 convolutions (nearly all the TCN's work) in int8.
        "int8-static-conv-256": lambda tcn: static_int8(tcn, calibration, WIDE_FLOAT_MODULES),
    }
    # Each of these starts from the padded convolutions, as the tools take them.
    return {"time-major": lambda tcn: tcn, "padded-conv1d": lambda tcn: ConvLayout(padded(tcn)),
            **{name: (lambda build: lambda tcn: ConvLayout(build(padded(tcn))))(build)
               for name, build in built.items()}}


# The backends run on one thread, as the daemon's torch does; "time-major" also runs split across
# every usable core (`predict.parallel`, the daemon's default).
THREADED = "time-major-threads"
APPROXIMATE = ("int8-dynamic-im2col-linear", "int8-static-conv", "int8-static-conv-256")
WIDE_FLOAT_MODULES = ("0.conv1", "0.skip", "2.conv1", "2.conv2", "2.skip")


def pooled_windows(data: Path, part: str) -> Windows:
    return concatenate([load_windows(data, subset, part, 10) for subset in SUBSETS])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, default=DEFAULT_DATA)
    parser.add_argument("--aircraft", type=int, default=1000)
    parser.add_argument("--per-scene", type=int, default=10, help="aircraft per scene, as the spread layout's")
    parser.add_argument("--samples", type=int, default=5)
    parser.add_argument("--repeats", type=int, default=10)
    parser.add_argument("--validation-windows", type=int, default=3000)
    parser.add_argument("--backend", action="append", help="default: all")
    args = parser.parse_args()
    warnings.filterwarnings("ignore")  # the quantization and ONNX APIs' deprecation notices

    shipped = load_predictor("gmrnet")  # sets the daemon's one intra-op thread
    assert isinstance(shipped, GMRNetPredictor)
    validation = pooled_windows(args.data, "validation")
    rng = np.random.default_rng(0)
    chosen = np.sort(rng.choice(len(validation), args.aircraft, replace=False))
    batch = PastBatch(validation.past[chosen], validation.wind[chosen], np.arange(args.aircraft) // args.per_scene)
    scored = validation.subset(np.sort(rng.choice(len(validation), min(args.validation_windows, len(validation)),
                                                  replace=False)))
    fit = pooled_windows(args.data, "fit")
    calibration = tcn_input(shipped.net, fit.past[np.random.default_rng(1).choice(len(fit), 4000, replace=False)])
    example = tcn_input(shipped.net, batch.positions)
    parallel.set_threads(1)
    with torch.inference_mode():
        reference = shipped.predict(batch, args.samples, np.random.default_rng(0))

    built = backends(calibration, example)
    ready: dict[str, tuple[GMRNetPredictor, float, np.ndarray]] = {}
    failed: dict[str, str] = {}
    for name in args.backend or [*built, THREADED]:
        predictor = copy.copy(shipped)
        predictor.net = copy.deepcopy(shipped.net)  # only its TCN is replaced
        parallel.set_threads(0 if name == THREADED else 1)
        started = time.perf_counter()
        try:
            predictor.net.tcn = built["time-major" if name == THREADED else name](predictor.net.tcn)
            first = predictor.predict(batch, args.samples, np.random.default_rng(0))
        except Exception as exc:  # a backend that cannot run here is reported, not fatal
            failed[name] = f"{type(exc).__name__}: {str(exc).splitlines()[0][:160]}"
            continue
        ready[name] = predictor, time.perf_counter() - started, first
    # Round-robin, one call of each backend per round: load from other processes on the machine
    # then falls on every backend alike.
    times: dict[str, list[float]] = {name: [] for name in ready}
    for _ in range(args.repeats):
        for name, (predictor, _, _) in ready.items():
            parallel.set_threads(0 if name == THREADED else 1)
            started = time.perf_counter()
            predictor.predict(batch, args.samples, rng)
            times[name].append(1e3 * (time.perf_counter() - started))
    parallel.set_threads(1)

    print(f"{args.aircraft} validation windows in scenes of {args.per_scene} × {args.samples} samples, "
          f"torch {torch.__version__}, {torch.get_num_threads()} intra-op thread ({THREADED}: the batch split "
          f"across {parallel.usable_cores()} threads); per call after one warm-up, {args.repeats} calls each, "
          f"round-robin; samples compared with time-major's, the shipped code's")
    print("| backend | one-time s | median ms | p90 ms | samples off > 1 m | max |Δ sample| m | val ADE km (Δ vs time-major) |")
    print("|---|---|---|---|---|---|---|")
    reference_ade = evaluate(shipped, scored, args.samples, np.random.default_rng(0), progress=False).ade_1hz
    for name, (predictor, one_time, first) in ready.items():
        # A guide a float rounding away can pick another mixture component: that sample then differs
        # by a whole component, so the share of samples that moved says more than the largest move.
        moved_m = 1e3 * np.abs(first - reference).max(axis=(2, 3))
        ade = ""
        if name in ("time-major", "padded-conv1d", *APPROXIMATE):
            figure = evaluate(predictor, scored, args.samples, np.random.default_rng(0), progress=False).ade_1hz
            ade = f"{figure:.4f} ({100 * (figure / reference_ade - 1):+.2f} %)"
        print(f"| {name} | {one_time:.1f} | {np.median(times[name]):.0f} | {np.percentile(times[name], 90):.0f} "
              f"| {100 * np.mean(moved_m > 1.0):.2f} % | {moved_m.max():.3g} | {ade} |", flush=True)
    for name, reason in failed.items():
        print(f"| {name} | failed: {reason} | | | | | |")


if __name__ == "__main__":
    main()
