"""xnav's explainer from Python: the firmware's policy engine, numpy in and out.

    import xnav
    p = xnav.Policy("models/xnav-trees.onnx")
    e = p.explain(depth, state)                    # one input: the tick's explanation
    eb = p.explain(depth_batch, state_batch)       # a batch, run in Rust
    ex = p.shap_explanation(depth_batch, state_batch)
    shap.plots.waterfall(ex[0, :, 0]); shap.plots.beeswarm(ex[:, :, 0]); shap.plots.bar(ex[:, :, 0])

The ONNX actor runs and is explained by the same Rust code as ``xnavd`` and ``xnav
explain`` (no torch, no onnxruntime), so the numbers are the ones the vehicle logs. Inputs
are network units, float32 (other dtypes are converted; float32 C-contiguous arrays are
read in place): ``depth`` 80 x 100 values in 0..1, near = 1 (``[80, 100]``,
``[1, 80, 100]`` or ``[1, 1, 80, 100]``), ``state`` the 6 features in 0..1 (``[6]``). A
batch is ``depth`` ``[B, 1, 80, 100]`` or ``[B, 80, 100]`` with ``state`` ``[B, 6]``: the
state's shape says which (``[6]`` one input, ``[B, 6]`` a batch).
"""
from __future__ import annotations

import json
from typing import Any

import numpy as np

from ._native import HEAD_INPUT_NAMES, NativePolicy

__all__ = ["Policy", "HEAD_INPUT_NAMES"]

_DEPTH_SHAPES = [(80, 100), (1, 80, 100), (1, 1, 80, 100)]


def _f4(a: Any) -> np.ndarray:
    return np.ascontiguousarray(a, dtype=np.float32)


def _inputs(depth: Any, state: Any) -> tuple[np.ndarray, np.ndarray, bool]:
    """(depth, state, batched), the shapes checked."""
    d, s = _f4(depth), _f4(state)
    if s.shape == (6,) or s.shape == (1, 6) and d.shape in _DEPTH_SHAPES:
        if d.shape not in _DEPTH_SHAPES:
            raise ValueError(f"depth has shape {d.shape}, expected one of {_DEPTH_SHAPES}")
        return d, s, False
    if s.ndim != 2 or s.shape[1] != 6:
        raise ValueError(f"state has shape {s.shape}, expected (6,) or a batch (B, 6)")
    b = s.shape[0]
    if d.shape not in [(b, 1, 80, 100), (b, 80, 100)]:
        raise ValueError(f"depth has shape {d.shape} for a batch of {b} states, "
                         f"expected ({b}, 1, 80, 100) or ({b}, 80, 100)")
    return d, s, True


class Policy:
    """An actor ONNX file, explained as on the vehicle.

    ``reference=(depth, state)`` replaces the model's own DeepSHAP reference (and is
    required for a plain export without xnav metadata).
    """

    def __init__(self, path: str, reference: tuple[Any, Any] | None = None) -> None:
        ref = None
        if reference is not None:
            d, s, batched = _inputs(*reference)
            if batched:
                raise ValueError("reference: one input, not a batch")
            ref = (d, s)
        self._native = NativePolicy(str(path), ref)
        self.n_actions: int = self._native.n_actions()
        #: The model metadata (actions with names, units and ranges; reference state).
        self.meta: dict[str, Any] = json.loads(self._native.meta_json())
        names = [a.get("name") for a in self.meta.get("actions", [])]
        #: Names of the outputs (``v_xy``, ``v_z``, ``yaw_rate``, or the model's own).
        self.action_names: list[str] = (names if len(names) == self.n_actions and all(names)
                                        else [f"action{i}" for i in range(self.n_actions)])

    def act(self, depth: Any, state: Any) -> np.ndarray:
        """Actions in tanh units (-1..1): float32 ``[n]``, or ``[B, n]`` for a batch."""
        d, s, batched = _inputs(depth, state)
        a = self._native.act(d, s)
        return a if batched else a[0]

    def explain(self, depth: Any, state: Any) -> dict[str, Any]:
        """The tick's explanation: ``action`` [n], ``reference_action`` [n],
        ``head_features`` [14] (8 CNN features, 6 state), ``head_shap`` [n, 14] (DeepSHAP of
        the head inputs; a row sums to action - reference_action), ``shap_cam`` [n, 20, 25]
        (SHAP-CAM over the last conv layer) and ``text`` (the sentence sent to the GCS).
        For a batch every entry but ``reference_action`` gets a leading ``B`` axis and
        ``text`` is a list."""
        d, s, batched = _inputs(depth, state)
        a, r, h, hs, cam, texts = self._native.explain(d, s)
        out = {"action": a, "reference_action": r, "head_features": h, "head_shap": hs,
               "shap_cam": cam, "text": texts}
        if not batched:
            out = {k: (v if k == "reference_action" else v[0]) for k, v in out.items()}
        return out

    def explain_pixels(self, depth: Any, state: Any) -> list[list[np.ndarray]]:
        """Pixel-level DeepSHAP, shaped like ``shap.DeepExplainer(...).shap_values([depth,
        state])`` in shap's list-per-output form: ``out[a] = [depth_shap, state_shap]`` for
        action ``a``, each shaped like the given ``depth`` / ``state`` (a batch too)."""
        d, s, batched = _inputs(depth, state)
        ds, ss = self._native.explain_pixels(d, s)
        if not batched:
            return [[ds[0, a].reshape(d.shape), ss[0, a].reshape(s.shape)]
                    for a in range(self.n_actions)]
        return [[ds[:, a].reshape(d.shape), ss[:, a]] for a in range(self.n_actions)]

    def shap_explanation(self, depth: Any, state: Any):
        """The head-level DeepSHAP of a batch as a ``shap.Explanation`` that shap's plots
        draw directly: ``values`` [B, 14, n] (samples, the 14 head inputs, outputs),
        ``base_values`` [B, n] (the reference action), ``data`` [B, 14] (the head inputs),
        ``feature_names`` the head inputs' names and ``output_names`` the actions'. One
        output of one sample is ``ex[i, :, k]`` (``shap.plots.waterfall``), of all samples
        ``ex[:, :, k]`` (``beeswarm``, ``bar``). Per sample and output, the values sum to
        action - reference action. Needs the ``shap`` package."""
        import shap

        d, s, batched = _inputs(depth, state)
        if not batched:
            d, s = d.reshape(1, 80, 100), s.reshape(1, 6)
        a, r, h, hs, _cam, _texts = self._native.explain(d, s)
        b = a.shape[0]
        return shap.Explanation(
            values=np.transpose(hs, (0, 2, 1)),
            base_values=np.broadcast_to(r, (b, self.n_actions)).copy(),
            data=h,
            feature_names=list(HEAD_INPUT_NAMES),
            output_names=list(self.action_names),
        )
