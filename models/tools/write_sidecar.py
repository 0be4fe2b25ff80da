#!/usr/bin/env python3
"""Write the ``xnav`` metadata sidecar (``<model>.xnav.json``) for a plain PyTorch export.

Why: xnavd and the harness fly only a model whose action ranges, input scaling and
DeepSHAP reference travel with it. A plain ``torch.onnx.export`` of the paper's actor has
none of that; this writes the document next to the file, in one command, so the same
file flies without re-exporting.

    python3 models/tools/write_sidecar.py actor.onnx                  # ground seen from 2 m
    python3 models/tools/write_sidecar.py actor.onnx --actions 2 --hold-height 5
    python3 models/tools/write_sidecar.py actor.onnx --reference-depth ref.npy

Needs numpy (and ``onnx`` to read the output count; without it pass ``--actions``).
Defaults are the paper's: depth 10 m, d_xy 70 m, d_z span 10 m clip 5 m, v_xy 0..4 m/s,
v_z -1..1 m/s, yaw rate +-60 deg/s (3 actions) or v_xy 0..1 m/s, yaw rate +-30 deg/s,
height held at 5 m (2 actions, the real-flight network); reference depth = flat ground
seen by a level camera at the flight height (``--reference-height``), reference state
[1, 0.5, 0.5, 0, 0.5, 0.5]. Floats are written as the shortest decimal that round-trips
to float32, so the firmware reads them bit-exactly.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import scenes  # noqa: E402

REFERENCE_STATE = [1.0, 0.5, 0.5, 0.0, 0.5, 0.5]


def output_count(path: str) -> int | None:
    """Width of the model's single output, read with ``onnx`` (None without it)."""
    try:
        import onnx
    except ImportError:
        return None
    m = onnx.load(path, load_external_data=False)
    if len(m.graph.output) != 1:
        raise SystemExit(f"{path}: {len(m.graph.output)} outputs, the actor has 1")
    dims = m.graph.output[0].type.tensor_type.shape.dim
    if len(dims) != 2 or not dims[1].HasField("dim_value"):
        return None
    return int(dims[1].dim_value)


def f32_json(o) -> str:
    """JSON with floats as shortest float32 round-trip decimals."""
    if isinstance(o, bool) or o is None or isinstance(o, (int, str)):
        return json.dumps(o)
    if isinstance(o, float):
        if not math.isfinite(o):
            raise ValueError(f"non-finite number {o}")
        return str(np.float32(o))
    if isinstance(o, dict):
        return "{" + ",".join(json.dumps(str(k)) + ":" + f32_json(v) for k, v in o.items()) + "}"
    if isinstance(o, (list, tuple)):
        return "[" + ",".join(f32_json(v) for v in o) + "]"
    raise TypeError(type(o).__name__)


def load_reference(path: str) -> np.ndarray:
    """An 80x100 reference image in network units from .npy or JSON (``{"shape","data"}``,
    ``{"depth": {...}}`` as ``xnav explain --reference`` reads, or a flat list)."""
    if path.endswith(".npy"):
        a = np.load(path)
    else:
        with open(path) as f:
            doc = json.load(f)
        if isinstance(doc, dict) and "depth" in doc:
            doc = doc["depth"]
        a = np.asarray(doc["data"] if isinstance(doc, dict) else doc, dtype=np.float64)
    a = np.asarray(a, dtype=np.float32).reshape(-1)
    if a.size != scenes.H * scenes.W:
        raise SystemExit(f"{path}: {a.size} values, the reference depth is 80x100 = 8000")
    if not (np.all(np.isfinite(a)) and a.min() >= 0.0 and a.max() <= 1.0):
        raise SystemExit(f"{path}: reference depth must be in 0..1 (network units, near = 1)")
    return a


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("model", help="the ONNX actor (plain export)")
    ap.add_argument("--actions", type=int, choices=(2, 3), help="output count (default: read from the file)")
    ap.add_argument("--hold-height", type=float, default=5.0, help="held height for 2 actions (m)")
    ap.add_argument("--reference-depth", help=".npy or JSON 80x100 reference image (network units)")
    ap.add_argument("--reference-height", type=float, default=None,
                    help="flight height of the synthetic ground reference (m; default 2, or the hold height)")
    ap.add_argument("--out", help="output path (default: <model stem>.xnav.json)")
    ap.add_argument("--force", action="store_true", help="overwrite an existing sidecar")
    args = ap.parse_args()

    if not os.path.isfile(args.model):
        raise SystemExit(f"{args.model}: no such model file")
    n = args.actions or output_count(args.model)
    if n is None:
        raise SystemExit(f"{args.model}: cannot read the output count (install onnx or pass --actions 2|3)")
    if n not in (2, 3):
        raise SystemExit(f"{args.model}: output is {n} wide; the firmware flies 2 or 3 actions")
    a = lambda name, unit, lo, hi: {"name": name, "unit": unit, "low": lo, "high": hi, "text_delta": 0.1}
    yaw = math.radians(60.0 if n == 3 else 30.0)
    if n == 3:
        actions = [a("v_xy", "m/s", 0.0, 4.0), a("v_z", "m/s", -1.0, 1.0), a("yaw_rate", "rad/s", -yaw, yaw)]
    else:
        actions = [a("v_xy", "m/s", 0.0, 1.0), a("yaw_rate", "rad/s", -yaw, yaw)]
    height = args.reference_height or (args.hold_height if n == 2 else scenes.REFERENCE_HEIGHT_M)
    ref = load_reference(args.reference_depth) if args.reference_depth else \
        scenes.reference_depth(height).astype(np.float32).reshape(-1)
    meta = {
        "format": "xnav-actor/1",
        "actions": actions,
        "depth_max_m": 10.0,
        "state_scale": {"d_xy_max": 70.0, "d_z_span": 10.0, "d_z_clip": 5.0,
                        "v_xy_max": actions[0]["high"], "v_z_max": 1.0, "yaw_rate_max": yaw},
        "reference_depth": [float(v) for v in ref],
        "reference_state": REFERENCE_STATE,
        "provenance": {"sidecar": "models/tools/write_sidecar.py",
                       "reference_depth": args.reference_depth or f"synthetic ground, level camera at {height} m"},
    }
    if n == 2:
        meta["hold_height_m"] = float(args.hold_height)
    out = args.out or os.path.splitext(args.model)[0] + ".xnav.json"
    if os.path.exists(out) and not args.force:
        raise SystemExit(f"{out} exists (use --force to overwrite)")
    with open(out, "w") as f:
        f.write(f32_json(meta))
    print(f"wrote {out}: {n} actions ({', '.join(x['name'] for x in actions)})"
          + (f", height held at {args.hold_height} m" if n == 2 else ""))
    return 0


if __name__ == "__main__":
    sys.exit(main())
