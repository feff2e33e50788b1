"""Latency of the operator's real-time path; prints ONE JSON object.

For operator widths 24/48/64: p50/p99/max (ms) of the field update
(`FieldBuilder.update`), of inference with each backend (torch eager, the numpy fast
path and onnxruntime, each on the full window and streaming one column per tick with
carried state), and peak memory (tracemalloc peak of the numpy paths, RSS growth).
Single thread, float32, after warm-up. Goal: inference p50 <= 0.1 ms.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/latency.py [--n 2000] [--warmup 200] [--save]
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")

import argparse
import dataclasses
import functools
import platform
import resource
import sys
import tempfile
import time
import tracemalloc
from pathlib import Path

import numpy as np
import torch

from snakeop.experiments.bench import emit, machine_info
from snakeop.core.contract import Observation
from snakeop.core.spec import SnakeSpec
from snakeop.operator.checkpoint import Checkpoint, load_checkpoint
from snakeop.operator.policies import asset_checkpoint
from snakeop.operator.fields import CHANNELS, FieldBuilder, normalisation_constants
from snakeop.operator.model import GaitOperator
from snakeop.operator.runtime import OperatorRuntime

GOAL_INFERENCE_P50_MS = 0.1


def _stats(samples_s: list[float]) -> dict[str, float]:
    a = np.asarray(samples_s) * 1e3
    return {"p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99)), "max": float(a.max()),
            "mean": float(a.mean())}


def _time(fn, args_list, warmup: int) -> dict[str, float]:
    for i in range(warmup):
        fn(args_list[i % len(args_list)])
    out = []
    clock = time.perf_counter
    for a in args_list:
        t0 = clock()
        fn(a)
        out.append(clock() - t0)
    return _stats(out)


@functools.lru_cache(maxsize=1)
def _shipped_config(spec: SnakeSpec):
    """The shipped operator's architecture (its window and temporal dilations), read once."""
    return load_checkpoint(asset_checkpoint("gano_w48"), spec=spec).config


def _rss_kb() -> int:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss


def _observations(spec: SnakeSpec, n: int, rng: np.random.Generator) -> list[Observation]:
    obs = []
    for k in range(n):
        o = Observation(
            t=k / spec.control_hz, q=rng.normal(0, 0.4, spec.n_joints), qd=rng.normal(0, 1, spec.n_joints),
            current=rng.normal(0, 0.3, spec.n_joints), accel=rng.normal(0, 2, (spec.n_links, 3)) + [0, 0, 9.8],
            pressure=rng.uniform(0, 5, len(spec.strip_names)), module_ok=np.ones(spec.n_links, bool))
        if k % 50 == 0:
            o.q[k % spec.n_joints] = np.nan  # exercise the dropout path too
        obs.append(o)
    return obs


def bench_fields(spec: SnakeSpec, n: int, warmup: int) -> dict:
    rng = np.random.default_rng(0)
    obs = _observations(spec, n, rng)
    fb = FieldBuilder(spec, window=_shipped_config(spec).window)  # the deployed window
    stats = _time(fb.update, obs, warmup)
    tracemalloc.start()
    for o in obs[:200]:
        fb.update(o)
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    return {"ms": stats, "tracemalloc_peak_kb": peak / 1024, "buffer_kb": fb._buf.nbytes / 1024}


def bench_width(spec: SnakeSpec, width: int, n: int, warmup: int, tmp: Path) -> dict:
    torch.manual_seed(width)
    # the shipped architecture (its window and temporal dilations) at this width
    cfg = dataclasses.replace(_shipped_config(spec), width=width)
    model = GaitOperator(cfg)
    with torch.no_grad():  # a generic (non-zero) network: same cost, realistic values
        model.proj1.weight.normal_(0, 0.3)
        model.proj2.weight.normal_(0, 0.3)
    model.eval()
    ck = Checkpoint(model, "operator", cfg, CHANNELS, normalisation_constants(spec), spec.joint_names, spec.hash())
    rng = np.random.default_rng(1)
    fb = FieldBuilder(spec, window=cfg.window)
    windows, columns = [], []
    for o in _observations(spec, min(n, 400), rng):
        w = fb.update(o)
        windows.append(w.copy())
        columns.append(np.ascontiguousarray(w[:, :, -1]))
    reps = max(1, n // len(windows))
    windows, columns = windows * reps, columns * reps
    res: dict = {"n_params": int(sum(p.numel() for p in model.parameters())), "inference_ms": {}, "memory": {}}
    rss0 = _rss_kb()
    for backend in ("torch", "fast", "onnx"):
        try:
            rt = OperatorRuntime(ck, backend=backend, onnx_path=None)
        except ImportError as exc:  # onnxruntime is optional
            res["inference_ms"][f"{backend}_window"] = {"error": str(exc)}
            continue
        res["inference_ms"][f"{backend}_window"] = _time(rt.infer, windows, warmup)
        rt.reset()
        res["inference_ms"][f"{backend}_step"] = _time(rt.step, columns, warmup)
        if backend == "fast":
            tracemalloc.start()
            for c in columns[:200]:
                rt.step(c)
            _, peak = tracemalloc.get_traced_memory()
            tracemalloc.stop()
            res["memory"]["fast_step_tracemalloc_peak_kb"] = peak / 1024
            tracemalloc.start()
            for w in windows[:200]:
                rt.infer(w)
            _, peak = tracemalloc.get_traced_memory()
            tracemalloc.stop()
            res["memory"]["fast_window_tracemalloc_peak_kb"] = peak / 1024
    res["memory"]["rss_growth_kb"] = _rss_kb() - rss0
    res["memory"]["weights_kb"] = res["n_params"] * 4 / 1024
    best = min(v["p50"] for v in res["inference_ms"].values() if "p50" in v)
    res["best_inference_p50_ms"] = best
    res["meets_goal"] = best <= GOAL_INFERENCE_P50_MS
    return res


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=2000, help="timed calls per measurement")
    ap.add_argument("--warmup", type=int, default=200, help="untimed calls first")
    ap.add_argument("--widths", type=int, nargs="+", default=[24, 48, 64])
    ap.add_argument("--save", action="store_true", help="also write docs/bench/latency.json")
    args = ap.parse_args(argv)
    machine = machine_info()
    torch.set_num_threads(1)
    spec = SnakeSpec()
    out = {
        "benchmark": "operator_latency",
        "threads": torch.get_num_threads(),
        "python": sys.version.split()[0],
        "torch": torch.__version__,
        "numpy": np.__version__,
        "machine": platform.machine(),
        "processor": platform.processor() or platform.platform(),
        "n": args.n,
        "warmup": args.warmup,
        "goal_inference_p50_ms": GOAL_INFERENCE_P50_MS,
        "field_update": bench_fields(spec, args.n, args.warmup),
        "widths": {},
    }
    with tempfile.TemporaryDirectory() as tmp:
        for w in args.widths:
            out["widths"][str(w)] = bench_width(spec, w, args.n, args.warmup, Path(tmp))
    emit("latency", out, machine=machine, save=args.save, indent=1)
    return out


if __name__ == "__main__":
    main()
