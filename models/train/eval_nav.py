#!/usr/bin/env python3
"""Python judge for the depth-driven actors (2-action trees model with the firmware's
height hold; 3-action stones model with a ceiling), with the depth-zero ablation and the
head-level DeepSHAP share of the CNN features on near-obstacle ticks.

``--model`` is an actor state_dict (.pt) or an exported .onnx (flown with onnxruntime, its
action count and hold height from its metadata). Prints one JSON line per condition.

CNN share: on ticks where the nearest valid depth is < ``--near-m`` (4 m), the head
inputs (8 CNN features + 6 state) are explained by ``shap.DeepExplainer`` on the head
against the reference head features (the metadata's reference image and state); the
share is sum |CNN attributions| / sum |all attributions| over those ticks and outputs
(pooled), plus the per-tick median.
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch

import navlib as N
from navlib import A


def load(model: Path):
    if model.suffix == ".onnx":
        actor = A.load_actor_from_onnx(str(model))
        meta = A.read_meta(str(model))
        return actor, meta
    sd = torch.load(model)
    actor = A.Actor(int(sd["head.fc3.weight"].shape[0]))
    actor.load_state_dict(sd)
    return actor.eval(), None


class OrtActor:
    """onnxruntime session with the torch actor's call signature (batch 1)."""

    def __init__(self, path: Path):
        import onnxruntime as ort

        self.sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])

    def __call__(self, depth, state):
        out = self.sess.run(["action"], {"depth": depth.numpy().astype(np.float32),
                                         "state": state.numpy().astype(np.float32)})[0]
        return torch.from_numpy(out)


def cnn_share(actor, env: N.NavEnv, seeds, near_m: float, ref_state, max_ticks: int = 3000) -> dict:
    import shap

    ref = env.reference_depth()
    with torch.no_grad():
        ref_x = actor.head_features(torch.from_numpy(ref[None, None]), torch.tensor([ref_state], dtype=torch.float32))
    xs = []
    for s in seeds:
        obs, _ = env.reset(s)
        done = False
        while not done:
            d = torch.from_numpy(obs["depth"][None])
            st = torch.from_numpy(obs["state"][None])
            with torch.no_grad():
                x = actor.head_features(d, st)
                a = actor.head(x)[0].numpy()
            # nearest valid depth of this observation < near_m (input = 1 - min(d, 10) / 10)
            if float(obs["depth"].max()) > 1.0 - near_m / A.DEPTH_MAX_M:
                xs.append(x[0].numpy())
            obs, r, term, trunc, info = env.step(a)
            done = term or trunc
        if len(xs) >= max_ticks:
            break
    if not xs:
        return {"near_ticks": 0}
    X = torch.from_numpy(np.stack(xs[:max_ticks]))
    head = A.Head(actor.actions)
    head.load_state_dict(actor.head.state_dict())
    head.eval()
    ex = shap.DeepExplainer(head, ref_x)
    sv = ex.shap_values(X, check_additivity=False)
    sv = np.asarray(sv)  # [N, 14, A] (shap >= 0.45 layout) or [A, N, 14]
    if sv.shape[0] != X.shape[0]:
        sv = np.moveaxis(sv, 0, -1)
    absv = np.abs(sv)
    cnn = absv[:, :8, :].sum(axis=(1, 2))
    tot = absv.sum(axis=(1, 2))
    return {"near_ticks": int(X.shape[0]), "cnn_share_pooled": round(float(cnn.sum() / tot.sum()), 4),
            "cnn_share_median_tick": round(float(np.median(cnn / np.maximum(tot, 1e-12))), 4)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", type=Path, required=True)
    ap.add_argument("--task", choices=["trees", "stones4", "stones"], required=True)
    ap.add_argument("--episodes", type=int, default=100)
    ap.add_argument("--seed0", type=int, default=2_960_000)
    ap.add_argument("--zero-depth", action="store_true", help="also fly with the depth input replaced by zeros")
    ap.add_argument("--shap", action="store_true", help="head DeepSHAP CNN share on near ticks")
    ap.add_argument("--shap-episodes", type=int, default=20)
    ap.add_argument("--near-m", type=float, default=4.0)
    ap.add_argument("--ort", action="store_true", help="fly an .onnx file with onnxruntime (else its torch rebuild)")
    ap.add_argument("--label", default="")
    args = ap.parse_args()
    torch.set_num_threads(1)

    actor, meta = load(args.model)
    wa = N.world_args(args.task)
    if actor.actions != wa["actions"]:
        raise SystemExit(f"model has {actor.actions} actions, task {args.task} {wa['actions']}")
    if meta is not None and meta.get("hold_height_m") is not None:
        wa["hold_height_m"] = float(meta["hold_height_m"])
    env = N.NavEnv(**wa)
    flyer = OrtActor(args.model) if (args.ort and args.model.suffix == ".onnx") else actor
    seeds = [args.seed0 + k for k in range(args.episodes)]
    conds = [False, True] if args.zero_depth else [False]
    for z in conds:
        t0 = time.time()
        res = [N.rollout(env, None, s, actor=flyer, beta=0.0, zero_depth=z) for s in seeds]
        out = N.summarise(res)
        dt = time.time() - t0
        out.update(model=str(args.model), task=args.task, seed0=args.seed0, zero_depth=z,
                   runner="onnxruntime" if flyer is not actor else "torch", label=args.label,
                   steps_per_s=round(out["steps"] / dt))
        print(json.dumps(out), flush=True)
    if args.shap:
        ref_state = (meta or {}).get("reference_state", A.REFERENCE_STATE)
        sh = cnn_share(actor, env, [args.seed0 + k for k in range(args.shap_episodes)], args.near_m, ref_state)
        sh.update(model=str(args.model), task=args.task, near_m=args.near_m)
        print(json.dumps(sh), flush=True)


if __name__ == "__main__":
    main()
