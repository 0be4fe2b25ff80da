"""The firmware's policy engine from Python: act, explain, pixel-level DeepSHAP.

Runs the actor ONNX file with the same Rust code as ``xnavd`` and ``xnav explain`` (no
torch, no onnxruntime), so the numbers are the ones the vehicle logs. Inputs are network
units: ``depth`` 80 x 100 values in 0..1 (any of the shapes ``[80, 100]``,
``[1, 80, 100]``, ``[1, 1, 80, 100]``), ``state`` 6 values in 0..1 (``[6]`` or ``[1, 6]``).

``explain_pixels`` returns what ``shap.DeepExplainer(model, [ref_depth, ref_state])
.shap_values([depth, state])`` returns for this two-input, n-output model in shap's
list-per-output form: a list with one ``[depth_shap, state_shap]`` pair per action, each
array shaped like the input it explains (a batch ``[B, 1, 80, 100]`` / ``[B, 6]`` is
explained row by row), so ``shap.image_plot`` and ``shap.summary_plot`` take them.
"""
from __future__ import annotations

import json
from typing import Any

import numpy as np

from .xnav_gym_native import NativePolicy

__all__ = ["Policy"]

_DEPTH_SHAPES = [(80, 100), (1, 80, 100), (1, 1, 80, 100)]


def _f4(a: Any) -> np.ndarray:
    return np.ascontiguousarray(np.asarray(a, dtype=np.float32), dtype="<f4")


def _one(depth: Any, state: Any) -> tuple[bytes, bytes]:
    d, s = _f4(depth), _f4(state)
    if d.shape not in _DEPTH_SHAPES:
        raise ValueError(f"depth has shape {d.shape}, expected one of {_DEPTH_SHAPES}")
    if s.shape not in [(6,), (1, 6)]:
        raise ValueError(f"state has shape {s.shape}, expected (6,) or (1, 6)")
    return d.tobytes(), s.tobytes()


def _vec(b: bytes, *shape: int) -> np.ndarray:
    return np.frombuffer(b, dtype="<f4").astype(np.float32).reshape(shape)


class Policy:
    """An actor ONNX file, explained as on the vehicle.

    ``reference=(depth, state)`` replaces the model's own DeepSHAP reference (and is
    required for a plain export without xnav metadata).
    """

    def __init__(self, path: str, reference: tuple[Any, Any] | None = None) -> None:
        ref = _one(*reference) if reference is not None else None
        self._native = NativePolicy(str(path), ref)
        self.n_actions: int = self._native.n_actions()
        #: The model metadata (actions with names, units and ranges; reference state).
        self.meta: dict[str, Any] = json.loads(self._native.meta_json())

    def act(self, depth: Any, state: Any) -> np.ndarray:
        """Actions in tanh units (-1..1), float32 [n_actions]."""
        return _vec(self._native.act(*_one(depth, state)), self.n_actions)

    def explain(self, depth: Any, state: Any) -> dict[str, Any]:
        """The tick's explanation: ``action`` [n], ``reference_action`` [n],
        ``head_features`` [14] (8 CNN features, 6 state), ``head_shap`` [n, 14] (DeepSHAP of
        the head inputs; a row sums to action - reference_action), ``shap_cam`` [n, 20, 25]
        (SHAP-CAM over the last conv layer) and ``text`` (the sentence sent to the GCS)."""
        a, r, h, hs, cam, text = self._native.explain(*_one(depth, state))
        n = self.n_actions
        return {
            "action": _vec(a, n),
            "reference_action": _vec(r, n),
            "head_features": _vec(h, 14),
            "head_shap": _vec(hs, n, 14),
            "shap_cam": _vec(cam, n, 20, 25),
            "text": text,
        }

    def explain_pixels(self, depth: Any, state: Any) -> list[list[np.ndarray]]:
        """Pixel-level DeepSHAP, shaped like ``shap.DeepExplainer(...).shap_values([depth,
        state])``: ``out[a] = [depth_shap, state_shap]`` for action ``a``, each shaped like
        the given ``depth`` / ``state``. A batch (``depth`` [B, 1, 80, 100] or [B, 80, 100]
        with ``state`` [B, 6]) is explained row by row."""
        d, s = _f4(depth), _f4(state)
        batched = s.ndim == 2 and (d.ndim == 4 or (d.ndim == 3 and d.shape[0] == s.shape[0]
                                                   and d.shape[0] != 1))
        if not batched:
            db, sb = self._native.explain_pixels(*_one(d, s))
            ds, ss = _vec(db, self.n_actions, 80, 100), _vec(sb, self.n_actions, 6)
            return [[ds[a].reshape(d.shape), ss[a].reshape(s.shape)] for a in range(self.n_actions)]
        if d.shape[0] != s.shape[0]:
            raise ValueError(f"depth batch {d.shape[0]} != state batch {s.shape[0]}")
        if d.shape[1:] not in [(1, 80, 100), (80, 100)]:
            raise ValueError(f"depth batch has shape {d.shape}, expected (B, 1, 80, 100)")
        out = [[np.zeros(d.shape, np.float32), np.zeros(s.shape, np.float32)]
               for _ in range(self.n_actions)]
        for b in range(d.shape[0]):
            db, sb = self._native.explain_pixels(d[b].tobytes(), s[b].tobytes())
            ds, ss = _vec(db, self.n_actions, 80, 100), _vec(sb, self.n_actions, 6)
            for a in range(self.n_actions):
                out[a][0][b] = ds[a].reshape(d.shape[1:])
                out[a][1][b] = ss[a]
        return out
