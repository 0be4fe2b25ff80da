#!/usr/bin/env python3
"""Export a trained actor checkpoint (`actor.pt` from dagger.py) to the ONNX file xnav loads.

The metadata is `actor.make_meta`'s document: the paper's action ranges and state scaling,
the reference depth rendered by sim-harness (flight height, no obstacle) and the reference
state, and a provenance block (trainer, run summary, training commit, date). The file is
written with the legacy exporter, like `test-actor.onnx`, and checked against torch with
onnxruntime on the reference input and random inputs.
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import torch

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent.parent
sys.path.insert(0, str(HERE.parent / "tools"))
import actor as A  # noqa: E402


def git(*args: str) -> str:
    return subprocess.run(["git", *args], capture_output=True, text=True, cwd=ROOT).stdout.strip()


def reference_depth(world: str, flight_height_m: float | None):
    """The DeepSHAP reference image: the empty ground seen from ``flight_height_m`` (default
    the harness's), as sim-harness renders it ([80, 100] nearness)."""
    import xnav_gym

    cfg = {"world": {"flight_height_m": float(flight_height_m)}} if flight_height_m is not None else None
    return xnav_gym.XnavEnv(world=world, config=cfg).reference_depth()


def export(pt: Path, out: Path, world: str = "stones", run_dir: Path | None = None,
           extra: dict | None = None, training_commit: str | None = None,
           flight_height_m: float | None = None, hold_height_m: float | None = None,
           trainer: str | None = None, reference_state: list | None = None) -> dict:
    """Write `out` from checkpoint `pt`; returns size, onnxruntime check and reference action.

    `training_commit`: the commit holding the training code as it ran; default the one
    dagger.py logged at its start (`commit ...` line of the run's log.txt), else unknown.
    The action count comes from the checkpoint (`head.fc3.weight` rows): 3 (the paper's
    v_xy, v_z, yaw_rate) or 2 (v_xy, yaw_rate; then `hold_height_m` is required and goes
    into the metadata). `flight_height_m`: the world's start/goal height, which sets the
    reference image (ground seen from that height); default the harness's (2 m).
    """
    torch.set_num_threads(1)
    ref = reference_depth(world, flight_height_m)
    sd = torch.load(pt)
    n_act = int(sd["head.fc3.weight"].shape[0])
    if n_act == 2 and hold_height_m is None:
        raise SystemExit("a 2-action model needs --hold-height")
    if n_act == 3 and hold_height_m is not None:
        raise SystemExit("a 3-action model has no hold height")
    actor = A.Actor(n_act, sd.get("depth_gain"))
    actor.load_state_dict(sd)
    actor.eval()

    run: dict = {}
    run_dir = run_dir or pt.parent
    if (run_dir / "summary.json").exists():
        s = json.loads((run_dir / "summary.json").read_text())
        run = {"throughput": s.get("throughput"), "rounds": len(s.get("rows", []))}
    elif (run_dir / "curve.csv").exists():
        import csv

        rows = list(csv.DictReader(open(run_dir / "curve.csv")))
        run = {"rounds_done": len(rows), "last_row": rows[-1] if rows else None}
    args_line = ""
    logged_commit = None
    if (run_dir / "log.txt").exists():
        lines = (run_dir / "log.txt").read_text().splitlines()
        starts = [ln for ln in lines if ln.startswith("start ")]
        args_line = starts[-1] if starts else ""
        commits = [ln.split(" ", 1)[1] for ln in lines if ln.startswith("commit ")]
        logged_commit = commits[-1] if commits else None

    commit = git("rev-parse", "HEAD")
    dirty = git("status", "--porcelain", "--", "models/train", "sim-harness")
    export_commit = commit + ("-dirty" if dirty else "")
    provenance = {
        "trainer": trainer or "models/train/dagger.py: DAgger from a privileged fly-over expert (not the paper's TD3)",
        "checkpoint": pt.name,
        "world": world,
        "run": run,
        "run_args": args_line,
        "training_commit": training_commit or logged_commit or "unknown",
        "export_commit": export_commit,
        "date": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "machine": "2-core x86_64 VM, shared load, torch 1 thread",
        "reference_depth": "rendered by sim-harness Env::reference_depth (flight height "
                           f"{flight_height_m if flight_height_m is not None else 2} m, no obstacle)",
        "judge": "sim-harness eval --episodes 100 --seed 100000 (models/EVAL.md)",
    }
    provenance.update(extra or {})
    meta = A.make_meta(ref.reshape(-1).tolist(), provenance=provenance,
                       reference_state=reference_state or A.REFERENCE_STATE,
                       actions=A.ACTION_SPECS_2 if n_act == 2 else None, hold_height_m=hold_height_m)
    out.parent.mkdir(parents=True, exist_ok=True)
    A.export_onnx(actor, str(out), "legacy", meta)

    import onnxruntime as ort

    sess = ort.InferenceSession(str(out), providers=["CPUExecutionProvider"])
    g = np.random.default_rng(0)
    worst = 0.0
    cases = [(ref[None, None].astype(np.float32), np.asarray([meta["reference_state"]], np.float32))]
    cases += [(g.random((1, 1, 80, 100), np.float32), g.random((1, 6), np.float32)) for _ in range(4)]
    for d, s in cases:
        want = actor(torch.from_numpy(d), torch.from_numpy(s)).detach().numpy()
        got = sess.run(["action"], {"depth": d, "state": s})[0]
        worst = max(worst, float(np.abs(want - got).max()))
    ref_action = sess.run(["action"], {"depth": cases[0][0], "state": cases[0][1]})[0][0]
    if worst > 1e-5:
        raise SystemExit(f"onnxruntime disagrees with torch by {worst}")
    return {"out": str(out), "bytes": out.stat().st_size, "ort_vs_torch_max_abs": worst,
            "reference_action": [round(float(x), 5) for x in ref_action]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--pt", type=Path, required=True, help="actor state_dict from dagger.py")
    ap.add_argument("--out", type=Path, required=True, help="ONNX file to write")
    ap.add_argument("--run", type=Path, default=None, help="run directory (summary.json / curve.csv / log.txt)")
    ap.add_argument("--world", default="stones")
    ap.add_argument("--note", default="")
    ap.add_argument("--training-commit", default=None, help="override the commit logged by dagger.py")
    ap.add_argument("--flight-height", type=float, default=None, help="world flight height (reference image)")
    ap.add_argument("--hold-height", type=float, default=None, help="2-action models: the held height (m)")
    ap.add_argument("--trainer", default=None, help="provenance trainer text")
    ap.add_argument("--extra", default="{}", help="more provenance fields, JSON")
    args = ap.parse_args()
    extra = {"note": args.note} if args.note else {}
    extra.update(json.loads(args.extra))
    print(json.dumps(export(args.pt, args.out, args.world, args.run, extra, args.training_commit,
                            args.flight_height, args.hold_height, args.trainer)))


if __name__ == "__main__":
    main()
