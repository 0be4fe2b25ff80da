#!/usr/bin/env python3
"""xnav's explained tick against onnxruntime's plain forward of the same ONNX file.

Why: the speed targets of the policy engine are ratios measured in one run on one machine:
explained tick <= onnxruntime forward, pixel-level DeepSHAP <= 3 x onnxruntime forward,
explained tick <= 0.3 x tract forward. This script measures onnxruntime (one thread, one
input, median over many runs after warm-up), runs ``xnav bench`` on the same model, and
prints one JSON line with both and the ratios.

Needs only ``pip install onnxruntime numpy`` (no torch) and a release build of ``xnav``
with its ``tract`` feature (made with ``cargo build --release -p xnav --features tract``
unless ``--xnav`` names a binary).

    python3 scripts/bench_vs_onnxruntime.py [--model models/test-actor.onnx] [--ticks 20000]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def fail(msg: str) -> None:
    print(f"bench_vs_onnxruntime: {msg}", file=sys.stderr)
    sys.exit(1)


def input_shapes(sess) -> dict:
    """Concrete input shapes (a dynamic batch dim becomes 1)."""
    shapes = {}
    for i in sess.get_inputs():
        shapes[i.name] = [d if isinstance(d, int) and d > 0 else 1 for d in i.shape]
    return shapes


def bench_onnxruntime(model: str, runs: int, warmup: int) -> dict:
    """Median / p99 ns of onnxruntime's forward, one thread, one input."""
    try:
        import numpy as np
        import onnxruntime as ort
    except ImportError as e:
        fail(f"{e}; install with: pip install onnxruntime numpy")

    so = ort.SessionOptions()
    so.intra_op_num_threads = 1
    so.inter_op_num_threads = 1
    so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    sess = ort.InferenceSession(model, so, providers=["CPUExecutionProvider"])
    shapes = input_shapes(sess)
    if set(shapes) != {"depth", "state"}:
        fail(f"{model}: inputs are {sorted(shapes)}, expected depth and state")
    rng = np.random.default_rng(0)
    feeds = {k: rng.uniform(0, 1, size=v).astype(np.float32) for k, v in shapes.items()}
    out_names = [o.name for o in sess.get_outputs()]
    run = sess.run
    for _ in range(warmup):
        run(out_names, feeds)
    times = []
    clock = time.perf_counter_ns
    for _ in range(runs):
        t0 = clock()
        run(out_names, feeds)
        times.append(clock() - t0)
    times.sort()
    return {
        "ort_forward_ns_median": times[len(times) // 2],
        "ort_forward_ns_p99": times[min(len(times) - 1, int(len(times) * 0.99))],
        "ort_runs": runs,
        "onnxruntime": ort.__version__,
    }


def xnav_binary(path: str | None) -> str:
    """The release ``xnav`` binary with tract's forward timed: ``path`` as given, or built
    (a no-op when it is up to date)."""
    if path:
        if not os.path.exists(path):
            fail(f"{path} does not exist")
        return path
    target = os.environ.get("CARGO_TARGET_DIR", os.path.join(ROOT, "target"))
    exe = os.path.join(target, "release", "xnav")
    cmd = ["cargo", "build", "--release", "-p", "xnav", "--features", "tract"]
    print(f"bench_vs_onnxruntime: {' '.join(cmd)}", file=sys.stderr)
    r = subprocess.run(cmd, cwd=ROOT)
    if r.returncode != 0 or not os.path.exists(exe):
        fail(f"{' '.join(cmd)} failed")
    return exe


def bench_xnav(exe: str, model: str, ticks: int) -> dict:
    """Run ``xnav bench`` and parse its one JSON line."""
    r = subprocess.run([exe, "bench", "--model", model, "--ticks", str(ticks)], capture_output=True, text=True)
    if r.returncode != 0:
        fail(f"xnav bench exited {r.returncode}: {r.stderr.strip()}")
    lines = [ln for ln in r.stdout.splitlines() if ln.strip()]
    if not lines:
        fail("xnav bench printed nothing")
    try:
        doc = json.loads(lines[-1])
    except json.JSONDecodeError as e:
        fail(f"xnav bench printed no JSON ({e}): {lines[-1][:200]}")
    for key in ("tick_ns_median", "forward_ns_median", "pixel_shap_ns_median", "tract_forward_ns_median"):
        if not isinstance(doc.get(key), (int, float)) or doc[key] <= 0:
            hint = " (build xnav with --features tract)" if key.startswith("tract") else ""
            fail(f"xnav bench output lacks a positive {key}{hint}: {lines[-1][:200]}")
    return doc


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", default=os.path.join(ROOT, "models", "test-actor.onnx"))
    ap.add_argument("--ticks", type=int, default=20000, help="explained ticks for xnav bench")
    ap.add_argument("--runs", type=int, default=20000, help="timed onnxruntime runs")
    ap.add_argument("--warmup", type=int, default=2000, help="untimed onnxruntime runs first")
    ap.add_argument("--xnav", default=None, help="path of an xnav binary built with --features tract (default: build target/release/xnav)")
    args = ap.parse_args()
    if not os.path.exists(args.model):
        fail(f"{args.model} does not exist")
    if args.ticks < 1 or args.runs < 1 or args.warmup < 0:
        fail("--ticks and --runs must be >= 1, --warmup >= 0")
    model = os.path.abspath(args.model)

    exe = xnav_binary(args.xnav)
    ort_res = bench_onnxruntime(model, args.runs, args.warmup)
    xnav_res = bench_xnav(exe, model, args.ticks)

    ort_ns = ort_res["ort_forward_ns_median"]
    out = {
        "model": os.path.relpath(model, ROOT) if model.startswith(ROOT) else model,
        **{f"xnav_{k}" if not k.startswith("xnav") else k: v for k, v in xnav_res.items()},
        **ort_res,
        "ratio_tick_over_ort_forward": xnav_res["tick_ns_median"] / ort_ns,
        "ratio_pixel_shap_over_ort_forward": xnav_res["pixel_shap_ns_median"] / ort_ns,
        "ratio_tick_over_tract_forward": xnav_res["tick_ns_median"] / xnav_res["tract_forward_ns_median"],
        "ratio_forward_over_ort_forward": xnav_res["forward_ns_median"] / ort_ns,
        "ratio_exact_head_over_tick": xnav_res.get("exact_head_ns_median", float("nan")) / xnav_res["tick_ns_median"],
        "targets": {"tick_over_ort": 0.5, "pixel_shap_over_ort": 3.0, "tick_over_tract": 0.3,
                    "exact_head_over_tick": 25.0},
    }
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
