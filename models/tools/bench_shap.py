#!/usr/bin/env python3
"""shap.DeepExplainer's pixel-level explanation of the paper network against `xnav bench`'s,
in one run on one machine.

Why: the speed target asks the firmware's pixel-level DeepSHAP (all 3 actions, every depth pixel
and state feature) to be >= 60 x faster than shap's. This times exactly what
``make_golden.py`` checks the firmware against: ``shap.DeepExplainer(model, [ref_depth,
ref_state]).shap_values([depth, state])`` for one input, float32, one torch thread, median
over repeated runs after warm-up, on the paper network with He-initialised weights (the
time does not depend on the weight values). Then it runs ``xnav bench`` on the shipped test
model (same architecture) and prints one JSON line with both and the ratio.

Needs the developer venv of ``models/requirements.txt`` (torch + shap; not used by CI) and a
release ``xnav`` (``cargo build --release -p xnav``).

    models/.venv/bin/python models/tools/bench_shap.py [--runs 30] [--ticks 5000]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
import warnings

import numpy as np
import torch

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(os.path.dirname(HERE))
sys.path.insert(0, HERE)
import actor as A  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", type=int, default=30)
    ap.add_argument("--ticks", type=int, default=5000)
    ap.add_argument("--model", default=os.path.join(ROOT, "models", "test-actor.onnx"))
    ap.add_argument("--xnav", default=os.path.join(os.environ.get("CARGO_TARGET_DIR", os.path.join(ROOT, "target")), "release", "xnav"))
    args = ap.parse_args()

    import shap

    torch.set_num_threads(1)
    m = A.Actor().eval()
    A.he_init(m, torch.Generator().manual_seed(0))
    rng = np.random.default_rng(0)
    rd = torch.zeros(1, 1, 80, 100)
    rs = torch.full((1, 6), 0.5)
    xd = torch.from_numpy(rng.uniform(0, 1, (1, 1, 80, 100)).astype(np.float32))
    xs = torch.from_numpy(rng.uniform(0, 1, (1, 6)).astype(np.float32))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        e = shap.DeepExplainer(m, [rd, rs])
        for _ in range(3):
            e.shap_values([xd, xs], check_additivity=False)
        times = []
        for _ in range(args.runs):
            t0 = time.perf_counter_ns()
            e.shap_values([xd, xs], check_additivity=False)
            times.append(time.perf_counter_ns() - t0)
    times.sort()
    shap_ns = times[len(times) // 2]

    if not os.path.exists(args.xnav):
        print(f"bench_shap: {args.xnav} missing (cargo build --release -p xnav)", file=sys.stderr)
        return 1
    r = subprocess.run([args.xnav, "bench", "--model", args.model, "--ticks", str(args.ticks)], capture_output=True, text=True)
    if r.returncode != 0:
        print(f"bench_shap: xnav bench exited {r.returncode}: {r.stderr.strip()}", file=sys.stderr)
        return 1
    xb = json.loads([ln for ln in r.stdout.splitlines() if ln.strip()][-1])
    print(json.dumps({
        "shap": shap.__version__,
        "torch": torch.__version__,
        "shap_pixel_ns_median": shap_ns,
        "shap_runs": args.runs,
        "xnav_pixel_shap_ns_median": xb["pixel_shap_ns_median"],
        "ratio_shap_over_xnav_pixel": shap_ns / xb["pixel_shap_ns_median"],
        "target": 60.0,
    }))
    return 0


if __name__ == "__main__":
    sys.exit(main())
