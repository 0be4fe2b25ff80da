"""Golden DeepSHAP vectors from the real ``shap`` library, for the firmware's tests.

Why: the firmware reimplements single-pass DeepSHAP (``shap.DeepExplainer`` against one
reference) allocation-free in Rust; these vectors are what it must reproduce, at head
level (14 head inputs) and pixel level (every depth pixel and state feature), on the same
ONNX file and inputs. CI uses the committed JSON without Python.

How: the torch actor is rebuilt from the ONNX file's own initializers (checked against
onnxruntime), copied to float64 (so the reference numbers carry no float32 rounding; the
weights and inputs are the file's float32 values, exactly), and explained by
``shap.DeepExplainer``:

* pixel level: ``DeepExplainer(actor64, [ref_depth, ref_state])`` -> ``depth_shap``
  [A,80,100] and ``state_shap`` [A,6];
* head level: ``DeepExplainer(actor64.head, ref_head_features)`` on the 14 head inputs
  (8 CNN GAP features + 6 state) -> ``head_shap`` [A,14];

A is the model's output count (3: v_xy, v_z, yaw_rate; 2: v_xy, yaw_rate), read from the
file (its last layer and its ``actions`` metadata, which must agree).
* also the exact Shapley values over the 14 head inputs (2^14 head evaluations, baseline =
  the reference's head features), the fidelity anchor beyond DeepSHAP's approximation.

Checked here and printed (the run fails if any is off): local accuracy (relative to
max |f(x) - f(ref)|, our own check: shap's built-in one is an absolute 1e-2), float32 vs
float64 shap, max-pool argmax identical in float32 and float64 (ties: first maximum in
row-major order, as torch does), pixel-level state attributions equal to the head-level
ones, torch == onnxruntime.

    models/.venv/bin/python models/tools/make_golden.py            # test-actor.onnx
    models/.venv/bin/python models/tools/make_golden.py --model models/test-actor-2a.onnx \
        --also-model models/test-actor-2a-dynamo.onnx --out models/golden/test-actor-2a.json
    models/.venv/bin/python models/tools/make_golden.py --model models/foo.onnx --out models/golden/foo.json
"""

from __future__ import annotations

import argparse
import copy
import json
import math
import os
import sys
import warnings

import numpy as np
import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import actor as A  # noqa: E402
import scenes  # noqa: E402

MODELS_DIR = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SEED = 7


# ---------------------------------------------------------------- inputs


def make_cases(rng: np.random.Generator, ref_depth: np.ndarray) -> list[dict]:
    """~8 realistic inputs: ground, near obstacles, holes; states spread over 0..1."""
    S = scenes.Scene
    cases: list[tuple[str, np.ndarray]] = []

    cases.append(("reference depth, other state (depth attributions must be 0)", ref_depth.copy()))

    s = S(height_m=1.2, boxes=[(-0.8, 0.9, 4.0, 3.0)])
    cases.append(("1.2 m high, box 4 m ahead in the centre", scenes.to_network(s.depth_m())))

    s = S(cylinders=[(-1.0, 2.5, 0.3, 10.0)], spheres=[(1.5, 0.2, 5.0, 0.6)])
    cases.append(("trunk 2.5 m ahead left, stone 5 m ahead right", scenes.to_network(s.depth_m())))

    s = S(height_m=2.5, boxes=[(-30.0, 30.0, 8.5, 4.0)], spheres=[(-2.0, 0.0, 6.0, 0.8)])
    d = scenes.to_network(s.depth_m())
    d[scenes.holes(rng, 5)] = 0.0
    cases.append(("tree line 8.5 m, stone, no-return holes", d))

    s = S(pitch_down_deg=6.0, boxes=[(0.2, 5.0, 0.8, 5.0)])
    cases.append(("very near wall on the right (0.8 m), camera pitched 6 deg", scenes.to_network(s.depth_m())))

    spheres = [
        (rng.uniform(-4, 4), rng.uniform(-0.3, 0.3), rng.uniform(2, 9), rng.uniform(0.3, 1.0))
        for _ in range(6)
    ]
    s = S(height_m=1.6, spheres=spheres)
    d = scenes.to_network(s.depth_m(), quantise_mm=True)
    d[scenes.holes(rng, 3, 3.0)] = 0.0
    cases.append(("stone field, mm-quantised, holes", d))

    s = S(height_m=3.5, pitch_down_deg=-3.0, cylinders=[(0.5, 3.0, 0.4, 12.0)])
    depth_m = s.depth_m() * (1.0 + scenes.smooth_field(rng, 0.15))
    cases.append(("3.5 m high, smooth ground relief, trunk 3 m ahead, camera pitched up", scenes.to_network(depth_m)))

    boxes = [
        (x0, x0 + rng.uniform(0.5, 2.0), rng.uniform(1.5, 7.0), rng.uniform(0.5, 4.0))
        for x0 in rng.uniform(-5, 4, size=3)
    ]
    cyl = [(rng.uniform(-3, 3), rng.uniform(1.5, 8.0), rng.uniform(0.15, 0.5), 10.0) for _ in range(3)]
    s = S(height_m=2.0, pitch_down_deg=2.0, boxes=boxes, cylinders=cyl)
    d = scenes.to_network(s.depth_m(), quantise_mm=True)
    d[scenes.holes(rng, 8, 5.0)] = 0.0
    cases.append(("clutter of boxes and trunks, many holes", d))

    states = rng.uniform(0.0, 1.0, size=(len(cases), A.STATE_LEN)).astype(np.float32)
    states[1] = [1.0, 0.5, 0.5, 0.0, 0.5, 0.5]  # the reference state: only depth differs
    states[4, 3] = 1.0  # full speed towards a wall
    states[5, 2] = 0.0  # goal straight behind (xi = -pi)
    return [{"name": n, "depth": d.astype(np.float32), "state": st} for (n, d), st in zip(cases, states)]


# ---------------------------------------------------------------- references


def ort_actions(path: str, depth: np.ndarray, state: np.ndarray) -> np.ndarray:
    """onnxruntime outputs [N,A] for depth [N,80,100], state [N,6] (one at a time)."""
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.intra_op_num_threads = 1
    sess = ort.InferenceSession(path, so, providers=["CPUExecutionProvider"])
    out = [
        sess.run(["action"], {"depth": d.reshape(1, 1, 80, 100), "state": s.reshape(1, 6)})[0][0]
        for d, s in zip(depth, state)
    ]
    return np.array(out)


def exact_head_shapley(head: torch.nn.Module, x: np.ndarray, r: np.ndarray) -> np.ndarray:
    """Exact Shapley values [A,14] of the head at ``x`` with baseline ``r`` (2^14 evals)."""
    n = x.shape[0]
    all_idx = np.arange(1 << n)
    masks = ((all_idx[:, None] >> np.arange(n)[None, :]) & 1).astype(bool)  # row m: bit i = input i
    inputs = np.where(masks, x[None, :], r[None, :])
    with torch.no_grad():
        v = head(torch.from_numpy(inputs)).numpy()  # [2^n, A], v[mask]
    size = masks.sum(1)
    w = np.array([math.factorial(k) * math.factorial(n - k - 1) / math.factorial(n) for k in range(n)])
    phi = np.zeros((v.shape[1], n))
    for i in range(n):
        without = all_idx[(all_idx >> i) & 1 == 0]
        with_i = without | (1 << i)
        phi[:, i] = (w[size[without]][:, None] * (v[with_i] - v[without])).sum(0)
    return phi


def pool_argmax(model: A.Actor, depth: torch.Tensor) -> list[torch.Tensor]:
    """Argmax indices of the three max-pools for ``depth`` [N,1,80,100]."""
    out = []
    x = depth if model.depth_gain is None else depth * model.depth_gain.to(depth.dtype)
    for blk in (model.cnn.block1, model.cnn.block2, model.cnn.block3):
        a = blk.relu(blk.conv(x))
        p = blk.pool
        x, ind = torch.nn.functional.max_pool2d(
            a, p.kernel_size, p.stride, p.padding, p.dilation, p.ceil_mode, return_indices=True
        )
        out.append(ind)
    return out


def deep_shap(model: A.Actor, ref_d, ref_s, xd, xs, dtype):
    """shap.DeepExplainer at pixel and head level; returns numpy arrays (output index first)."""
    import shap

    m = copy.deepcopy(model).to(dtype).eval()
    n_act = m.actions
    rd = torch.from_numpy(ref_d).to(dtype).reshape(1, 1, 80, 100)
    rs = torch.from_numpy(ref_s).to(dtype).reshape(1, 6)
    td = torch.from_numpy(xd).to(dtype).reshape(-1, 1, 80, 100)
    ts = torch.from_numpy(xs).to(dtype).reshape(-1, 6)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # an unrecognised module would silently pass gradients
        e = shap.DeepExplainer(m, [rd, rs])
        sv = e.shap_values([td, ts], check_additivity=False)
    depth_shap = np.moveaxis(np.asarray(sv[0]).reshape(-1, 80, 100, n_act), -1, 1)  # [N,A,80,100]
    state_shap = np.moveaxis(np.asarray(sv[1]), -1, 1)  # [N,A,6]
    with torch.no_grad():
        hx = m.head_features(td, ts)
        hr = m.head_features(rd, rs)
        fx = m(td, ts).numpy()
        fr = m(rd, rs).numpy()[0]
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        eh = shap.DeepExplainer(m.head, hr)
        hv = eh.shap_values(hx, check_additivity=False)
    head_shap = np.moveaxis(np.asarray(hv), -1, 1)  # [N,A,14]
    n = td.shape[0]
    for k, a, want in (("depth", depth_shap, (n, n_act, 80, 100)), ("state", state_shap, (n, n_act, 6)),
                       ("head", head_shap, (n, n_act, A.HEAD_INPUTS))):
        if a.shape != want:
            raise RuntimeError(f"shap {k} attributions have shape {a.shape}, want {want}")
    return {
        "m": m,
        "depth_shap": depth_shap,
        "state_shap": state_shap,
        "head_shap": head_shap,
        "head_features": hx.numpy(),
        "ref_head_features": hr.numpy()[0],
        "action": fx,
        "reference_action": fr,
    }


# ---------------------------------------------------------------- JSON


class Raw(str):
    """A number already rendered as JSON text (written verbatim by :func:`dump`)."""


def f32_list(a: np.ndarray) -> list:
    return [Raw(str(np.float32(v))) for v in np.asarray(a, dtype=np.float32).ravel()]


def f64_list(a: np.ndarray, digits: int) -> list:
    return [Raw(format(float(v), f".{digits}g")) for v in np.asarray(a, dtype=np.float64).ravel()]


def tensor(a: np.ndarray, data: list) -> dict:
    return {"shape": list(np.shape(a)), "data": data}


def dump(doc, path: str) -> None:
    """Compact JSON; pre-rendered numbers (``_F32Text``) are written verbatim."""
    parts: list[str] = []

    def enc(o):
        if isinstance(o, Raw):
            parts.append(str(o))
        elif isinstance(o, dict):
            parts.append("{")
            for i, (k, x) in enumerate(o.items()):
                parts.append(("," if i else "") + json.dumps(k) + ":")
                enc(x)
            parts.append("}")
        elif isinstance(o, (list, tuple)):
            parts.append("[")
            for i, x in enumerate(o):
                if i:
                    parts.append(",")
                enc(x)
            parts.append("]")
        elif isinstance(o, float):
            parts.append(repr(o))
        else:
            parts.append(json.dumps(o))

    enc(doc)
    with open(path, "w") as f:
        f.write("".join(parts))
        f.write("\n")


# ---------------------------------------------------------------- main


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", default=os.path.join(MODELS_DIR, "test-actor.onnx"))
    ap.add_argument("--also-model", default=None, help="another export of the same weights to check against")
    ap.add_argument("--out", default=os.path.join(MODELS_DIR, "golden", "test-actor.json"))
    ap.add_argument("--seed", type=int, default=SEED)
    ap.add_argument("--digits", type=int, default=9, help="significant digits of float64 results")
    args = ap.parse_args()
    torch.set_num_threads(1)

    import shap

    # torch's tie rule, which shap inherits: first maximum in row-major order.
    tie = torch.tensor([[[[1.0, 1.0], [1.0, 1.0]]]])
    assert torch.nn.functional.max_pool2d(tie, 2, 2, return_indices=True)[1].item() == 0

    meta = A.read_meta(args.model)
    ref_d = np.array(meta["reference_depth"], dtype=np.float32).reshape(80, 100)
    ref_s = np.array(meta["reference_state"], dtype=np.float32)
    model = A.load_actor_from_onnx(args.model)
    n_act = model.actions
    if len(meta["actions"]) != n_act:
        print(f"FAIL: {args.model}: {len(meta['actions'])} metadata actions, {n_act} model outputs", file=sys.stderr)
        return 1
    print(f"{os.path.basename(args.model)}: {n_act} actions {[a['name'] for a in meta['actions']]}")

    cases = make_cases(np.random.default_rng(args.seed), ref_d)
    xd = np.stack([c["depth"] for c in cases])
    xs = np.stack([c["state"] for c in cases])
    n = len(cases)
    problems: list[str] = []

    # torch float32 vs onnxruntime
    ort_x = ort_actions(args.model, xd, xs)
    ort_r = ort_actions(args.model, ref_d[None], ref_s[None])[0]
    with torch.no_grad():
        t32 = model(torch.from_numpy(xd).reshape(-1, 1, 80, 100), torch.from_numpy(xs)).numpy()
    e = float(np.abs(t32 - ort_x).max())
    print(f"max |torch f32 - onnxruntime| = {e:.3g}")
    if e > 1e-5:
        problems.append(f"torch and onnxruntime disagree by {e}")
    if args.also_model:
        ort_y = ort_actions(args.also_model, xd, xs)
        e = float(np.abs(ort_y - ort_x).max())
        print(f"max |onnxruntime {os.path.basename(args.model)} - {os.path.basename(args.also_model)}| = {e:.3g}")
        if e > 1e-5:
            problems.append(f"{args.also_model} disagrees with {args.model} by {e}")

    r64 = deep_shap(model, ref_d, ref_s, xd, xs, torch.float64)
    r32 = deep_shap(model, ref_d, ref_s, xd, xs, torch.float32)
    e = float(np.abs(r64["action"] - ort_x).max())
    print(f"max |torch f64 - onnxruntime| = {e:.3g}")

    # max-pool argmax identical in float32 and float64 (else f32 code cannot match f64 golden)
    m64 = r64["m"]
    for name, d in (("cases", xd), ("reference", ref_d[None])):
        with torch.no_grad():
            i32 = pool_argmax(model, torch.from_numpy(d).reshape(-1, 1, 80, 100))
            i64 = pool_argmax(m64, torch.from_numpy(d).double().reshape(-1, 1, 80, 100))
        diff = [int((a != b).sum()) for a, b in zip(i32, i64)]
        print(f"max-pool argmax f32 vs f64 differences ({name}): {diff}")
        if any(diff):
            problems.append(f"max-pool argmax differs between float32 and float64 on {name}: {diff}")

    # local accuracy, relative to max |f(x) - f(ref)| of each case
    delta = r64["action"] - r64["reference_action"][None]  # [N,A]
    scale = np.maximum(np.abs(delta).max(1), 1e-12)  # [N]
    head_sum = r64["head_shap"].sum(2)
    pix_sum = r64["depth_shap"].reshape(n, n_act, -1).sum(2) + r64["state_shap"].sum(2)
    la_head = np.abs(head_sum - delta).max(1) / scale
    la_pix = np.abs(pix_sum - delta).max(1) / scale
    print("local accuracy (max_a |sum shap - (f(x)-f(ref))| / max_a |f(x)-f(ref)|), float64:")
    for i, c in enumerate(cases):
        print(f"  case {i}: head {la_head[i]:.2e}  pixel {la_pix[i]:.2e}  max|delta| {scale[i]:.3e}  ({c['name']})")
    print(f"  worst: head {la_head.max():.2e}, pixel {la_pix.max():.2e}")
    if la_head.max() > 1e-9 or la_pix.max() > 1e-6:
        problems.append(f"local accuracy: head {la_head.max():.2e} pixel {la_pix.max():.2e}")

    # float32 shap vs float64 shap (relative: max abs diff / max abs attribution)
    def rel(a, b):
        return float(np.abs(a - b).max() / max(np.abs(b).max(), 1e-30))

    for k in ("head_shap", "depth_shap", "state_shap"):
        worst = max(rel(r32[k][i], r64[k][i]) for i in range(n) if np.abs(r64[k][i]).max() > 0)
        print(f"shap float32 vs float64, {k}: worst relative {worst:.2e}")
        if worst > 1e-4:
            problems.append(f"float32 and float64 shap differ on {k} by {worst:.2e}")
    # pixel-level state attributions are the head-level ones (state feeds the head directly)
    e = max(rel(r64["state_shap"][i], r64["head_shap"][i][:, 8:]) for i in range(n))
    e2 = float(np.abs(r64["depth_shap"].reshape(n, n_act, -1).sum(2) - r64["head_shap"][:, :, :8].sum(2)).max())
    print(f"state_shap vs head_shap[:, 8:]: worst relative {e:.2e}; |sum depth_shap - sum head cnn| {e2:.2e}")
    if e > 1e-9:
        problems.append(f"state_shap disagrees with head_shap by {e:.2e}")
    zero = float(np.abs(r64["depth_shap"][0]).max())
    print(f"case 0 (reference depth): max |depth_shap| = {zero:.3g}")
    if zero != 0.0:
        problems.append("depth_shap of the reference depth image is not 0")

    # exact Shapley over the 14 head inputs (fidelity of single-pass DeepSHAP)
    head64 = m64.head
    exact = np.stack([exact_head_shapley(head64, r64["head_features"][i], r64["ref_head_features"]) for i in range(n)])
    la_exact = float((np.abs(exact.sum(2) - delta).max(1) / scale).max())
    l2 = [
        np.linalg.norm(r64["head_shap"][i][a] - exact[i][a]) / max(np.linalg.norm(exact[i][a]), 1e-30)
        for i in range(n)
        for a in range(n_act)
    ]
    print(f"exact Shapley: local accuracy {la_exact:.2e}; DeepSHAP vs exact relative L2: "
          f"median {np.median(l2):.1%}, max {np.max(l2):.1%}")

    doc = {
        "model": os.path.basename(args.model),
        "generator": "models/tools/make_golden.py",
        "dtype": "float64",
        "notes": (
            "Inputs (depth, state, reference) are the float32 values fed to the model, written "
            "as shortest float32 decimals. Attributions, actions and head features are "
            "shap.DeepExplainer / torch results on a float64 copy of the model whose weights are "
            f"this file's float32 initializers, rounded to {args.digits} significant digits. "
            "action_onnxruntime is onnxruntime's float32 output. Attribution tensors are output "
            "index first; head order [8 CNN GAP features, 6 state]. head_shapley_exact: exact "
            "Shapley values over the 14 head inputs with the reference's head features as "
            "baseline (not DeepSHAP; a fidelity anchor)."
        ),
        "versions": {
            "shap": shap.__version__,
            "torch": torch.__version__,
            "numpy": np.__version__,
            "onnxruntime": __import__("onnxruntime").__version__,
        },
        "reference": {
            "depth": tensor(ref_d, f32_list(ref_d)),
            "state": tensor(ref_s, f32_list(ref_s)),
        },
        "reference_action": f64_list(r64["reference_action"], args.digits),
        "reference_action_onnxruntime": f32_list(ort_r),
        "reference_head_features": f64_list(r64["ref_head_features"], args.digits),
        "cases": [],
    }
    for i, c in enumerate(cases):
        doc["cases"].append(
            {
                "name": c["name"],
                "depth": tensor(c["depth"], f32_list(c["depth"])),
                "state": tensor(c["state"], f32_list(c["state"])),
                "action": f64_list(r64["action"][i], args.digits),
                "action_onnxruntime": f32_list(ort_x[i]),
                "reference_action": f64_list(r64["reference_action"], args.digits),
                "head_features": f64_list(r64["head_features"][i], args.digits),
                "head_shap": tensor(r64["head_shap"][i], f64_list(r64["head_shap"][i], args.digits)),
                "depth_shap": tensor(r64["depth_shap"][i], f64_list(r64["depth_shap"][i], args.digits)),
                "state_shap": tensor(r64["state_shap"][i], f64_list(r64["state_shap"][i], args.digits)),
                "head_shapley_exact": tensor(exact[i], f64_list(exact[i], args.digits)),
            }
        )
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    dump(doc, args.out)
    print(f"wrote {args.out} ({os.path.getsize(args.out) / 1e6:.2f} MB, {n} cases)")

    if problems:
        for p in problems:
            print(f"FAIL: {p}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
