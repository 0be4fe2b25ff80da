"""The `xnav` package's Policy (also `xnav_gym.Policy`) against `xnav explain` on the shipped
example input (no torch needed), batches, and shap's own plots of its `shap.Explanation`."""
import json
import os
import pathlib
import subprocess

import numpy as np
import pytest

import xnav_gym

ROOT = pathlib.Path(__file__).resolve().parents[3]
EXAMPLE = ROOT / "models/examples/input.json"
MODELS = [ROOT / "models/xnav-actor.onnx", ROOT / "models/xnav-trees.onnx", ROOT / "models/test-actor.onnx"]


def xnav_bin():
    """The `xnav` tool `cargo test --workspace` built (scripts/test.sh runs that first)."""
    env = os.environ.get("XNAV_BIN")
    if env:
        return env
    target = pathlib.Path(os.environ.get("CARGO_TARGET_DIR", ROOT / "target"))
    if not target.is_absolute():
        target = ROOT / target
    for profile in ["debug", "release"]:
        p = target / profile / "xnav"
        if p.exists():
            return str(p)
    pytest.skip("no xnav binary built (cargo build -p xnav, or set XNAV_BIN)")


def example():
    v = json.loads(EXAMPLE.read_text())
    depth = np.array(v["depth"]["data"], np.float32).reshape(v["depth"]["shape"])
    state = np.array(v["state"]["data"], np.float32).reshape(v["state"]["shape"])
    return depth, state


def tensor(t):
    return np.array(t["data"], np.float32).reshape(t["shape"])


@pytest.mark.parametrize("model", MODELS, ids=lambda p: p.name)
def test_same_numbers_as_xnav_explain(model):
    out = subprocess.run([xnav_bin(), "explain", "--model", str(model), "--input", str(EXAMPLE),
                          "--pixels"], check=True, capture_output=True, text=True).stdout
    want = json.loads(out)["results"][0]
    depth, state = example()
    p = xnav_gym.Policy(str(model))
    n = p.n_actions
    assert n == len(want["action"])
    np.testing.assert_array_equal(p.act(depth, state), np.float32(want["action"]))
    e = p.explain(depth, state)
    np.testing.assert_array_equal(e["action"], np.float32(want["action"]))
    np.testing.assert_array_equal(e["reference_action"], np.float32(want["reference_action"]))
    np.testing.assert_array_equal(e["head_features"], np.float32(want["head_features"]))
    np.testing.assert_array_equal(e["head_shap"], tensor(want["head_shap"]))
    np.testing.assert_array_equal(e["shap_cam"], tensor(want["shap_cam"]))
    assert e["text"] == want["text"] and e["text"]
    px = p.explain_pixels(depth[None, None], state[None])
    assert len(px) == n
    ds, ss = tensor(want["depth_shap"]), tensor(want["state_shap"])
    for a in range(n):
        assert px[a][0].shape == (1, 1, 80, 100) and px[a][1].shape == (1, 6)
        np.testing.assert_array_equal(px[a][0][0, 0], ds[a])
        np.testing.assert_array_equal(px[a][1][0], ss[a])
        # Local accuracy: all attributions of an action sum to action - reference action.
        total = px[a][0].sum(dtype=np.float64) + px[a][1].sum(dtype=np.float64)
        assert abs(total - (e["action"][a] - e["reference_action"][a])) < 1e-3


def test_shapes_follow_the_input_and_batches_go_row_by_row():
    depth, state = example()
    p = xnav_gym.Policy(str(MODELS[0]))
    one = p.explain_pixels(depth, state)
    assert one[0][0].shape == (80, 100) and one[0][1].shape == (6,)
    batch_d = np.stack([depth, np.zeros_like(depth)])[:, None]
    batch_s = np.stack([state, np.full(6, 0.5, np.float32)])
    b = p.explain_pixels(batch_d, batch_s)
    assert b[0][0].shape == (2, 1, 80, 100) and b[0][1].shape == (2, 6)
    np.testing.assert_array_equal(b[1][0][0, 0], one[1][0])
    assert not np.array_equal(b[1][0][1], b[1][0][0])


def test_bad_inputs_are_clear_errors():
    p = xnav_gym.Policy(str(MODELS[0]))
    depth, state = example()
    with pytest.raises(ValueError, match="shape"):
        p.act(depth[:10], state)
    with pytest.raises(ValueError, match="outside 0..1"):
        p.act(depth, state + 2.0)
    with pytest.raises(ValueError, match="nope.onnx"):
        xnav_gym.Policy("/nonexistent/nope.onnx")


def test_shap_plots_take_the_pixel_values():
    shap = _pinned("shap")
    matplotlib = _pinned("matplotlib")
    matplotlib.use("Agg")
    depth, state = example()
    p = xnav_gym.Policy(str(MODELS[0]))
    d = np.stack([depth, depth * 0.5])[:, None]
    s = np.stack([state, state])
    sv = p.explain_pixels(d, s)
    # image_plot wants channels last: [B, H, W, C] per output.
    shap.image_plot([v[0].transpose(0, 2, 3, 1) for v in sv], d.transpose(0, 2, 3, 1), show=False)
    shap.summary_plot([v[1] for v in sv], s, show=False)


def _pinned(module):
    """A package scripts/test.sh pins: a failure there when missing, a skip elsewhere."""
    if os.environ.get("XNAV_TEST_ENV") == "1":
        return __import__(module)
    return pytest.importorskip(module)


def batch_inputs():
    depth, state = example()
    d = np.stack([depth, depth * 0.5, np.zeros_like(depth)])[:, None]
    s = np.stack([state, np.full(6, 0.5, np.float32), state[::-1].copy()])
    return d, s


def test_the_xnav_package_explains_a_batch_in_one_call_row_for_row():
    import xnav
    assert xnav_gym.Policy is xnav.Policy, "the Gym package uses the same explainer"
    p = xnav.Policy(str(MODELS[1]))
    d, s = batch_inputs()
    eb = p.explain(d, s)
    n = p.n_actions
    assert eb["action"].shape == (3, n) and eb["head_shap"].shape == (3, n, 14)
    assert eb["shap_cam"].shape == (3, n, 20, 25) and len(eb["text"]) == 3
    for i in range(3):
        one = p.explain(d[i], s[i])
        for k in ["action", "head_features", "head_shap", "shap_cam"]:
            np.testing.assert_array_equal(eb[k][i], one[k], err_msg=k)
        assert eb["text"][i] == one["text"]
    np.testing.assert_array_equal(p.act(d, s), eb["action"])
    # Results are numpy arrays of their own (moved out of Rust, not views of bytes).
    assert eb["head_shap"].dtype == np.float32 and eb["head_shap"].flags.c_contiguous
    with pytest.raises(ValueError, match="batch of 3"):
        p.explain(d[:2], s)


def test_shap_explanation_is_drawn_by_shaps_own_plots():
    shap = _pinned("shap")
    matplotlib = _pinned("matplotlib")
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import xnav
    p = xnav.Policy(str(MODELS[0]))
    d, s = batch_inputs()
    ex = p.shap_explanation(d, s)
    assert isinstance(ex, shap.Explanation)
    n = p.n_actions
    assert ex.values.shape == (3, 14, n) and ex.base_values.shape == (3, n)
    assert ex.data.shape == (3, 14) and list(ex.feature_names)[8:] == [
        "d_xy", "d_z", "xi", "v_xy", "v_z", "yaw_rate"]
    # Local accuracy per sample and output: base + sum(values) = the action.
    acts = p.act(d, s)
    np.testing.assert_allclose(ex.base_values + ex.values.sum(axis=1), acts, atol=1e-4)
    shap.plots.waterfall(ex[0, :, 0], show=False)
    plt.close("all")
    shap.plots.beeswarm(ex[:, :, 2], show=False)
    plt.close("all")
    shap.plots.bar(ex[:, :, 1], show=False)
    plt.close("all")
