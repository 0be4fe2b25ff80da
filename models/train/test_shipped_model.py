"""Checks of the shipped `models/xnav-actor.onnx` against the model contract (run with the
models venv: `models/.venv/bin/python -m pytest -q models/train/test_shipped_model.py`;
needs torch, onnx, onnxruntime and the xnav_gym module, so CI does not run it).

Why: the firmware refuses a model whose shapes or metadata differ, and DeepSHAP explains
against the metadata's reference input: these must be exactly what the harness renders and
what `actor.py` declares, or every explanation is against the wrong baseline."""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

HERE = Path(__file__).resolve().parent
MODEL = HERE.parent / "xnav-actor.onnx"
sys.path.insert(0, str(HERE.parent / "tools"))
import actor as A  # noqa: E402


@pytest.fixture(scope="module")
def meta():
    return A.read_meta(str(MODEL))


def test_graph_is_the_paper_actor_with_the_contract_names(meta):
    import onnx

    m = onnx.load(str(MODEL))
    assert [i.name for i in m.graph.input] == ["depth", "state"]
    assert [o.name for o in m.graph.output] == ["action"]
    dims = lambda v: [d.dim_value for d in v.type.tensor_type.shape.dim]  # noqa: E731
    assert dims(m.graph.input[0]) == [1, 1, 80, 100]
    assert dims(m.graph.input[1]) == [1, 6]
    assert dims(m.graph.output[0]) == [1, 3]
    # The paper actor, with the depth gain in front of conv 1.
    # (Identity nodes: the exporter aliases identical weights, here conv 3's to conv 2's.)
    ops = [op for op in A.node_op_types(str(MODEL)) if op != "Identity"]
    assert ops == ["Mul"] + A.node_op_types(str(HERE.parent / "test-actor.onnx"))
    from onnx import numpy_helper

    gain = {i.name: numpy_helper.to_array(i) for i in m.graph.initializer}["depth_gain"].reshape(80, 100)
    g = meta["provenance"]["gains"]
    cut = int(round(g["cut"]))
    # Above row `cut`: -1 on the left half, +1 on the right.
    assert set(np.unique(gain[:cut, :50])) == {-1.0} and set(np.unique(gain[:cut, 50:])) == {1.0}
    # From row `cut` down: a checkerboard, each row scaled by 1 / (n_ground + lb_m), with
    # n_ground the row's nearness in the reference image (the ground seen from the held height;
    # the gain's was rendered at that height rounded to the millimetre).
    ref = np.asarray(meta["reference_depth"], np.float32).reshape(80, 100)
    r, c = np.mgrid[cut:80, 0:100]
    want = (-1.0) ** (r - cut + c) / (ref[cut:].mean(axis=1, keepdims=True) + g["lb_m"])
    np.testing.assert_allclose(gain[cut:], want, rtol=1e-3)


def test_metadata_matches_actor_py(meta):
    assert meta["format"] == A.META_FORMAT
    assert meta["actions"] == A.ACTION_SPECS
    assert meta["state_scale"] == pytest.approx(A.STATE_SCALE)
    assert meta["depth_max_m"] == A.DEPTH_MAX_M
    prov = meta["provenance"]
    # The explanation baseline is cruising at the held height: d_z is the held one.
    want = list(A.REFERENCE_STATE)
    want[1] = 0.5 + prov["gains"]["hold_dz"] / A.STATE_SCALE["d_z_span"]
    assert meta["reference_state"] == pytest.approx(want)
    for key in ("trainer", "training_commit", "date", "gains", "selection"):
        assert key in prov, key
    assert len(prov["training_commit"].split("-")[0]) == 40


def test_reference_depth_is_the_harness_render(meta):
    import xnav_gym

    h = 2.0 + meta["provenance"]["gains"]["hold_dz"]
    ref = xnav_gym.XnavEnv(world="stones", config={"world": {"flight_height_m": h}}).reference_depth().reshape(-1)
    got = np.asarray(meta["reference_depth"], dtype=np.float32)
    assert got.shape == ref.shape
    assert np.array_equal(got, ref), "metadata reference depth must be bit-identical to the render"


def test_onnxruntime_matches_torch_rebuilt_from_the_file(meta):
    import onnxruntime as ort
    import torch

    actor = A.load_actor_from_onnx(str(MODEL))
    sess = ort.InferenceSession(str(MODEL), providers=["CPUExecutionProvider"])
    g = np.random.default_rng(7)
    ref = np.asarray(meta["reference_depth"], np.float32).reshape(1, 1, 80, 100)
    cases = [(ref, np.asarray([meta["reference_state"]], np.float32))]
    cases += [(g.random((1, 1, 80, 100), np.float32), g.random((1, 6), np.float32)) for _ in range(3)]
    for d, s in cases:
        want = actor(torch.from_numpy(d), torch.from_numpy(s)).detach().numpy()
        got = sess.run(["action"], {"depth": d, "state": s})[0]
        assert np.abs(want - got).max() < 1e-5
        assert np.all(np.abs(got) <= 1.0)
