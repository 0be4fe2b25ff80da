"""Build the shipped random-weight test actor and export it with both PyTorch exporters.

Why: the firmware's unit tests, golden DeepSHAP vectors and the README demo need a model
of exactly the paper's shape before a trained policy exists, and both exporters' graphs
(legacy: GlobalAveragePool/Flatten/Gemm; dynamo: ReduceMean/Reshape/...) must load.

Writes ``models/test-actor.onnx`` (legacy exporter) and ``models/test-actor-dynamo.onnx``
(dynamo exporter), same weights, same ``xnav`` metadata except ``provenance.exporter``.
Checks both with onnxruntime against torch and against each other.

With ``--actions 2``: the 2-action actor (the paper's real-flight network: v_xy, yaw_rate;
height held at ``hold_height_m`` 5 m by a controller), seed 20240612, written to
``models/test-actor-2a.onnx`` and ``models/test-actor-2a-dynamo.onnx``; same reference input.

    models/.venv/bin/python models/tools/make_test_model.py
    models/.venv/bin/python models/tools/make_test_model.py --actions 2
    models/.venv/bin/python models/tools/make_test_model.py --actions 2 --gain

``--gain`` adds the signed-halves depth gain (``Mul(depth, depth_gain)`` before conv 1,
``actor.signed_halves_gain``) and writes ``models/test-actor-2a-gain*.onnx``.
"""

from __future__ import annotations

import argparse
import os
import sys

import numpy as np
import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import actor as A  # noqa: E402
import scenes  # noqa: E402

SEED = 20240611
#: Default seed of the 2-action test actor (differs from the 3-action one's).
SEED_2 = 20240612
#: The height the controller holds for a 2-action model (the paper's real flights).
HOLD_HEIGHT_M = 5.0
MODELS_DIR = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def build_test_actor(seed: int = SEED, actions: int = A.ACTIONS, gain: bool = False) -> A.Actor:
    """The test actor: He-initialised weights and small random biases from ``seed``;
    with ``gain``, the signed-halves depth gain in front of conv 1."""
    g = torch.Generator().manual_seed(seed)
    # The gain's sign pattern is the real one; its magnitude is dithered by up to 5 % per
    # pixel so that no max-pool window of the row-constant reference ground holds two equal
    # values (a tie is broken by rounding, differently in float32 and float64).
    dither = 1.0 + 0.05 * torch.rand(A.DEPTH_H, A.DEPTH_W, generator=torch.Generator().manual_seed(seed + 1))
    model = A.Actor(actions, A.signed_halves_gain() * dither if gain else None)
    A.he_init(model, g)
    return model.eval()


def reference_inputs() -> tuple[np.ndarray, np.ndarray]:
    """Reference depth [80,100] f32 (ground plane, level camera at 2 m) and state [6] f32."""
    return scenes.reference_depth(), np.array(A.REFERENCE_STATE, dtype=np.float32)


def ort_run(path: str, depth: np.ndarray, state: np.ndarray) -> np.ndarray:
    """onnxruntime forward (1 thread) of one input: depth [80,100], state [6] -> [A]."""
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.intra_op_num_threads = 1
    so.inter_op_num_threads = 1
    sess = ort.InferenceSession(path, so, providers=["CPUExecutionProvider"])
    out = sess.run(
        ["action"],
        {
            "depth": depth.reshape(1, 1, A.DEPTH_H, A.DEPTH_W).astype(np.float32),
            "state": state.reshape(1, A.STATE_LEN).astype(np.float32),
        },
    )[0]
    return out.reshape(-1)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out-dir", default=MODELS_DIR)
    ap.add_argument("--actions", type=int, choices=(2, 3), default=3,
                    help="3: v_xy, v_z, yaw_rate (test-actor*.onnx); 2: v_xy, yaw_rate (test-actor-2a*.onnx)")
    ap.add_argument("--seed", type=int, default=None, help=f"default {SEED} (3 actions), {SEED_2} (2 actions)")
    ap.add_argument("--gain", action="store_true",
                    help="with the signed-halves depth gain (Mul before conv 1): test-actor-2a-gain*.onnx")
    args = ap.parse_args()
    n_act = args.actions
    if args.seed is None:
        args.seed = SEED if n_act == 3 else SEED_2
    stem = ("test-actor" if n_act == 3 else "test-actor-2a") + ("-gain" if args.gain else "")
    meta_kw = {} if n_act == 3 else {"actions": A.ACTION_SPECS_2, "hold_height_m": HOLD_HEIGHT_M}

    model = build_test_actor(args.seed, n_act, args.gain)
    ref_depth, ref_state = reference_inputs()
    n_params = sum(p.numel() for p in model.parameters())
    print(f"actor: {n_params} parameters ({4 * n_params} bytes float32)")

    paths = {
        "legacy": os.path.join(args.out_dir, f"{stem}.onnx"),
        "dynamo": os.path.join(args.out_dir, f"{stem}-dynamo.onnx"),
    }
    for exporter, path in paths.items():
        prov = {
            "kind": "test model: random He-initialised weights, NOT trained; do not fly",
            **({"depth_gain": "signed halves (-1 on columns 0..49, +1 on 50..99), magnitude dithered 1..1.05"} if args.gain else {}),
            "generator": "models/tools/make_test_model.py",
            "seed": args.seed,
            "exporter": f"torch.onnx.export(dynamo={exporter == 'dynamo'})",
            "opset": A.OPSET,
            "torch": torch.__version__,
            "reference_depth": "synthetic flat ground, level camera 87x58 deg FOV at "
            f"{scenes.REFERENCE_HEIGHT_M} m, z-depth, depth_max {scenes.DEPTH_MAX_M} m, near = 1",
        }
        meta = A.make_meta(ref_depth.reshape(-1).tolist(), A.REFERENCE_STATE, prov, **meta_kw)
        if [a["name"] for a in meta["actions"]] != (["v_xy", "v_z", "yaw_rate"] if n_act == 3 else ["v_xy", "yaw_rate"]):
            raise RuntimeError(f"unexpected action names in the metadata: {meta['actions']}")
        A.export_onnx(model, path, exporter, meta)
        print(f"{exporter}: {path} ({os.path.getsize(path)} bytes)")
        print(f"  ops: {A.node_op_types(path)}")

    # Check: onnxruntime == torch (float32) on the reference and random realistic inputs,
    # and the two files agree with each other.
    rng = np.random.default_rng(1)
    inputs = [(ref_depth, ref_state)]
    for _ in range(20):
        s = scenes.Scene(
            height_m=rng.uniform(0.8, 4.0),
            pitch_down_deg=rng.uniform(-5, 10),
            boxes=[(rng.uniform(-3, 0), rng.uniform(0.2, 3), rng.uniform(1, 9), rng.uniform(1, 6))],
            spheres=[(rng.uniform(-3, 3), 0.0, rng.uniform(1.5, 8), rng.uniform(0.3, 1.2))],
        )
        inputs.append((scenes.to_network(s.depth_m()), rng.uniform(0, 1, 6).astype(np.float32)))
    worst_torch = 0.0
    worst_pair = 0.0
    for depth, state in inputs:
        with torch.no_grad():
            t = model(torch.from_numpy(depth).reshape(1, 1, 80, 100), torch.from_numpy(state).reshape(1, 6))
        t = t.numpy().reshape(n_act)
        o = {k: ort_run(p, depth, state) for k, p in paths.items()}
        if any(v.shape != (n_act,) for v in o.values()):
            print(f"FAIL: onnxruntime outputs {[v.shape for v in o.values()]}, want ({n_act},)", file=sys.stderr)
            return 1
        worst_torch = max(worst_torch, *(float(np.abs(v - t).max()) for v in o.values()))
        worst_pair = max(worst_pair, float(np.abs(o["legacy"] - o["dynamo"]).max()))
    for exporter, path in paths.items():
        got = A.read_meta(path)
        if len(got["actions"]) != n_act or got.get("hold_height_m") != meta_kw.get("hold_height_m"):
            print(f"FAIL: {exporter} metadata has {len(got['actions'])} actions, "
                  f"hold_height_m {got.get('hold_height_m')}", file=sys.stderr)
            return 1
    ref_action = ort_run(paths["legacy"], ref_depth, ref_state)
    print(f"reference action (tanh units): {ref_action.tolist()}")
    print(f"max |onnxruntime - torch| over {len(inputs)} inputs: {worst_torch:.3g}")
    print(f"max |legacy - dynamo| (onnxruntime): {worst_pair:.3g}")
    if worst_torch > 1e-5 or worst_pair > 1e-5:
        print("FAIL: exported models disagree", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
