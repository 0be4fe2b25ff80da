"""The paper's actor (``CustomPolicyVGGBigV3``) in PyTorch, and its export to ONNX.

Why this file exists: the firmware (``xnav-policy``) loads exactly this network from ONNX,
and the golden vectors that pin its DeepSHAP are computed by ``shap.DeepExplainer`` on it.
Both need one definition of the network, written the way shap can explain it:

* every nonlinearity is its own, non-inplace ``nn.Module`` used once (shap hooks modules
  and keeps per-module state; a shared or in-place ReLU silently gives wrong attributions);
* the global average pool is an ``nn.AdaptiveAvgPool2d`` (a linear module shap knows) and
  the flatten / concat are plain tensor functions, so shap sees no module it does not know.

Shapes (the firmware's compile-time constants):
depth ``[1,1,80,100]`` -> 3 x [conv3x3 pad 1, 8 ch, ReLU, MaxPool2d(2,2,ceil)]
(80x100 -> 40x50 -> 20x25 -> 10x13) -> GAP -> 8 CNN features; concat state ``[1,6]`` -> 14
-> Linear 64 -> ReLU -> Linear 32 -> ReLU -> Linear 3 -> Tanh -> action ``[1,3]``.

The ONNX files carry the ``xnav`` metadata document (``xnav_policy::ModelMeta``) under
``metadata_props``; :func:`make_meta` builds it with exactly that struct's field names
(the Rust side uses ``deny_unknown_fields``).
"""

from __future__ import annotations

import json
import math
from typing import Any, Sequence

import torch
from torch import nn

DEPTH_H = 80
DEPTH_W = 100
STATE_LEN = 6
CNN_FEATURES = 8
HEAD_INPUTS = CNN_FEATURES + STATE_LEN
HIDDEN1 = 64
HIDDEN2 = 32
ACTIONS = 3

#: The paper's reference state: d_xy 70 m (-> 1.0), d_z 0 (-> 0.5), xi 0 (-> 0.5),
#: v_xy 0 (-> 0.0), v_z 0 (-> 0.5), yaw rate 0 (-> 0.5).
REFERENCE_STATE = [1.0, 0.5, 0.5, 0.0, 0.5, 0.5]

#: Physical action ranges (simulation model of the paper): forward speed, vertical speed
#: (UP positive), yaw rate (positive = clockwise seen from above = turn right).
ACTION_SPECS = [
    {"name": "v_xy", "unit": "m/s", "low": 0.0, "high": 4.0, "text_delta": 0.1},
    {"name": "v_z", "unit": "m/s", "low": -1.0, "high": 1.0, "text_delta": 0.1},
    {"name": "yaw_rate", "unit": "rad/s", "low": -1.0472, "high": 1.0472, "text_delta": 0.1},
]

#: Input scaling of the six state features (``xnav_policy::StateScale``).
STATE_SCALE = {
    "d_xy_max": 70.0,
    "d_z_span": 10.0,
    "d_z_clip": 5.0,
    "v_xy_max": 4.0,
    "v_z_max": 1.0,
    "yaw_rate_max": 1.0472,
}

DEPTH_MAX_M = 10.0
META_FORMAT = "xnav-actor/1"
META_KEY = "xnav"
OPSET = 18


class ConvBlock(nn.Module):
    """conv 3x3 (stride 1, 'same' padding) -> ReLU -> max-pool 2x2 stride 2 (ceil)."""

    def __init__(self, c_in: int, c_out: int) -> None:
        super().__init__()
        self.conv = nn.Conv2d(c_in, c_out, kernel_size=3, stride=1, padding=1)
        self.relu = nn.ReLU(inplace=False)
        self.pool = nn.MaxPool2d(kernel_size=2, stride=2, ceil_mode=True)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.pool(self.relu(self.conv(x)))


class Cnn(nn.Module):
    """The three conv blocks and the global average pool: depth -> 8 CNN features."""

    def __init__(self) -> None:
        super().__init__()
        self.block1 = ConvBlock(1, CNN_FEATURES)
        self.block2 = ConvBlock(CNN_FEATURES, CNN_FEATURES)
        self.block3 = ConvBlock(CNN_FEATURES, CNN_FEATURES)
        self.gap = nn.AdaptiveAvgPool2d(1)

    def last_conv_map(self, depth: torch.Tensor) -> torch.Tensor:
        """The last conv block's activation (after ReLU, before its pool): [N,8,20,25].

        This is the map SHAP-CAM weights.
        """
        x = self.block2(self.block1(depth))
        return self.block3.relu(self.block3.conv(x))

    def forward(self, depth: torch.Tensor) -> torch.Tensor:
        x = self.block3(self.block2(self.block1(depth)))
        return torch.flatten(self.gap(x), 1)


class Head(nn.Module):
    """The MLP head: 14 inputs (8 CNN features, 6 state) -> 64 -> 32 -> 3, tanh.

    Also the submodel that ``shap.DeepExplainer`` explains at head level.
    """

    def __init__(self, actions: int = ACTIONS) -> None:
        super().__init__()
        self.fc1 = nn.Linear(HEAD_INPUTS, HIDDEN1)
        self.relu1 = nn.ReLU(inplace=False)
        self.fc2 = nn.Linear(HIDDEN1, HIDDEN2)
        self.relu2 = nn.ReLU(inplace=False)
        self.fc3 = nn.Linear(HIDDEN2, actions)
        self.tanh = nn.Tanh()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.tanh(self.fc3(self.relu2(self.fc2(self.relu1(self.fc1(x))))))


class Actor(nn.Module):
    """The paper's actor: ``forward(depth [N,1,80,100], state [N,6]) -> action [N,A]``, A 3 or 2.

    ``depth_gain`` (optional, ``[80,100]``): a fixed per-pixel factor applied to the depth
    input before the first conv, exported as ``Mul(depth, depth_gain)``. The global average
    pool makes the CNN's features blind to *where* in the image something is (a shift by 8
    pixels gives the same features); a gain of -1 on the left half and +1 on the right
    lets one conv channel see the left half and another the right half, with the network
    otherwise the paper's.
    """

    def __init__(self, actions: int = ACTIONS, depth_gain: torch.Tensor | None = None) -> None:
        super().__init__()
        self.cnn, self.actions = Cnn(), actions  # actions: 3 (v_xy, v_z, yaw_rate) or 2 (no v_z)
        self.head = Head(actions)
        if depth_gain is not None:
            g = torch.as_tensor(depth_gain, dtype=torch.float32).reshape(1, 1, DEPTH_H, DEPTH_W)
            self.register_buffer("depth_gain", g.clone())
        else:
            self.depth_gain = None

    def head_features(self, depth: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
        """The 14 head inputs [N,14]: 8 CNN features then the 6 state features."""
        if self.depth_gain is not None:
            depth = depth * self.depth_gain
        return torch.cat([self.cnn(depth), state], dim=1)

    def forward(self, depth: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
        return self.head(self.head_features(depth, state))


def he_init(model: nn.Module, generator: torch.Generator, bias_scale: float = 0.05) -> None:
    """He (Kaiming normal, fan-in, ReLU gain) weights; small non-zero random biases.

    Non-zero biases keep the ReLUs from being trivially all-active on a 0..1 input, so the
    test model exercises both sides of every ReLU and real max-pool decisions.
    """
    with torch.no_grad():
        for m in model.modules():
            if isinstance(m, (nn.Conv2d, nn.Linear)):
                fan_in = m.weight[0].numel()
                std = math.sqrt(2.0 / fan_in)
                m.weight.copy_(torch.randn(m.weight.shape, generator=generator) * std)
                m.bias.copy_((torch.rand(m.bias.shape, generator=generator) * 2 - 1) * bias_scale)


def signed_halves_gain() -> torch.Tensor:
    """The depth gain that tells the halves apart: -1 on the left 50 columns, +1 on the right."""
    g = torch.ones(DEPTH_H, DEPTH_W)
    g[:, : DEPTH_W // 2] = -1.0
    return g


#: The 2-action model (the paper's real-flight network): forward speed and yaw rate; the
#: height is held by a controller (``hold_height_m`` in the metadata), not by the network.
ACTION_SPECS_2 = [ACTION_SPECS[0], ACTION_SPECS[2]]


def make_meta(
    reference_depth: Sequence[float],
    reference_state: Sequence[float] = REFERENCE_STATE,
    provenance: dict[str, Any] | None = None,
    actions: list[dict[str, Any]] | None = None,
    hold_height_m: float | None = None,
) -> dict[str, Any]:
    """The ``xnav`` metadata document, exactly the fields of ``xnav_policy::ModelMeta``.

    ``hold_height_m`` (2-action models only): the height the controller holds; written as
    the last top-level field, left out entirely when ``None`` (3-action models)."""
    ref_depth = [float(v) for v in reference_depth]
    ref_state = [float(v) for v in reference_state]
    if len(ref_depth) != DEPTH_H * DEPTH_W:
        raise ValueError(f"reference_depth has {len(ref_depth)} values, want {DEPTH_H * DEPTH_W}")
    if len(ref_state) != STATE_LEN:
        raise ValueError(f"reference_state has {len(ref_state)} values, want {STATE_LEN}")
    meta = {
        "format": META_FORMAT,
        "actions": [dict(a) for a in (actions or ACTION_SPECS)],
        "depth_max_m": DEPTH_MAX_M,
        "state_scale": dict(STATE_SCALE),
        "reference_depth": ref_depth,
        "reference_state": ref_state,
        "provenance": dict(provenance or {}),
    }
    if hold_height_m is not None:
        meta["hold_height_m"] = float(hold_height_m)
    return meta


def _f32_json(doc: Any) -> str:
    """JSON with every float written as the shortest decimal that round-trips as float32.

    The metadata is parsed into f32 by the firmware; shortest-f32 text keeps the file small
    and the parsed values bit-identical to the float32 values used here.
    """
    import numpy as np

    parts: list[str] = []

    def enc(o: Any) -> None:
        if isinstance(o, bool) or o is None or isinstance(o, (int, str)):
            parts.append(json.dumps(o))
        elif isinstance(o, float):
            if not math.isfinite(o):
                raise ValueError(f"non-finite number {o} in metadata")
            parts.append(str(np.float32(o)))
        elif isinstance(o, dict):
            parts.append("{")
            for i, (k, x) in enumerate(o.items()):
                parts.append(("," if i else "") + json.dumps(str(k)) + ":")
                enc(x)
            parts.append("}")
        elif isinstance(o, (list, tuple)):
            parts.append("[")
            for i, x in enumerate(o):
                if i:
                    parts.append(",")
                enc(x)
            parts.append("]")
        else:
            raise TypeError(f"cannot serialise {type(o).__name__} in metadata")

    enc(doc)
    return "".join(parts)


def meta_json(meta: dict[str, Any]) -> str:
    """Serialise a metadata document compactly, floats as shortest float32 text."""
    return _f32_json(meta)


def export_onnx(model: Actor, path: str, exporter: str, meta: dict[str, Any]) -> None:
    """Export ``model`` to ``path`` with the legacy or dynamo exporter (opset 18).

    Inputs are named ``depth`` [1,1,80,100] and ``state`` [1,6], the output ``action``
    [1,3]; the ``xnav`` metadata document is stored under ``metadata_props``. The file is
    checked with ``onnx.checker`` and must keep those names (asserted here, since the
    dynamo exporter has changed naming between releases).
    """
    import onnx

    model = model.eval()
    n_act = getattr(model, "actions", ACTIONS)
    if len(meta.get("actions", [])) != n_act:
        raise ValueError(f"metadata has {len(meta.get('actions', []))} actions, the model {n_act}")
    args = (torch.zeros(1, 1, DEPTH_H, DEPTH_W), torch.full((1, STATE_LEN), 0.5))
    names = dict(input_names=["depth", "state"], output_names=["action"])
    if exporter == "legacy":
        torch.onnx.export(
            model, args, path, opset_version=OPSET, dynamo=False, do_constant_folding=True, **names
        )
    elif exporter == "dynamo":
        program = torch.onnx.export(
            model, args, dynamo=True, opset_version=OPSET, optimize=True, **names
        )
        program.save(path, external_data=False)
    else:
        raise ValueError(f"exporter must be 'legacy' or 'dynamo', not {exporter!r}")

    m = onnx.load(path)
    got_in = [i.name for i in m.graph.input]
    got_out = [o.name for o in m.graph.output]
    if got_in != ["depth", "state"] or got_out != ["action"]:
        raise RuntimeError(f"{exporter} export has inputs {got_in} outputs {got_out}")
    del m.metadata_props[:]
    entry = m.metadata_props.add()
    entry.key = META_KEY
    entry.value = meta_json(meta)
    m.producer_name = m.producer_name or "pytorch"
    onnx.checker.check_model(m, full_check=True)
    onnx.save(m, path)


def node_op_types(path: str) -> list[str]:
    """The op types of the graph's nodes in order (for reports and tests)."""
    import onnx

    return [n.op_type for n in onnx.load(path).graph.node]


def load_actor_from_onnx(path: str) -> Actor:
    """Rebuild the torch actor from an exported file's initializers (named as the
    ``state_dict`` keys by both exporters), so golden vectors are computed from the very
    weights in the file. Refuses a file whose initializers do not cover the actor.
    """
    import onnx
    from onnx import numpy_helper

    m = onnx.load(path)
    inits = {i.name: numpy_helper.to_array(i) for i in m.graph.initializer}
    # PyTorch's exporter writes identical weights once and aliases the copies by Identity.
    for n in m.graph.node:
        if n.op_type == "Identity" and len(n.input) == 1 and n.input[0] in inits:
            inits[n.output[0]] = inits[n.input[0]]
    fc3 = inits.get("head.fc3.weight")
    gain = inits.get("depth_gain")
    model = Actor(int(fc3.shape[0]) if fc3 is not None else ACTIONS,
                  None if gain is None else torch.from_numpy(gain.copy()))
    state = model.state_dict()
    for name, tensor in state.items():
        if name not in inits:
            raise ValueError(f"{path}: no initializer {name!r} (have {sorted(inits)})")
        arr = inits[name]
        if tuple(arr.shape) != tuple(tensor.shape):
            raise ValueError(f"{path}: {name} has shape {arr.shape}, want {tuple(tensor.shape)}")
        state[name] = torch.from_numpy(arr.copy())
    model.load_state_dict(state)
    return model.eval()


def read_meta(path: str) -> dict[str, Any]:
    """The ``xnav`` metadata document of an ONNX file (or its ``.xnav.json`` sidecar)."""
    import os

    import onnx

    m = onnx.load(path)
    for e in m.metadata_props:
        if e.key == META_KEY:
            return json.loads(e.value)
    for sidecar in (os.path.splitext(path)[0] + ".xnav.json", path + ".xnav.json"):
        if os.path.exists(sidecar):
            with open(sidecar) as f:
                return json.load(f)
    raise ValueError(f"{path}: no '{META_KEY}' metadata_props entry and no .xnav.json sidecar")
