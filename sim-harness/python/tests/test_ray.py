"""The Ray path on a local instance of 2 CPUs: sharded eval merges to one run's summary,
and a Tune sweep over the Gymnasium env reports every trial."""
import json
import math
import os
import pathlib
import subprocess
import sys

import pytest

pytest.importorskip("ray", reason="ray[tune] is not installed (scripts/test.sh installs it)")

ROOT = pathlib.Path(__file__).resolve().parents[3]
COUNTS = ["episodes", "success", "crash", "timeout", "out_of_area", "near_ticks",
          "near_cnn_led_ticks"]
EXACT = ["success_rate", "crash_rate", "min_obstacle_m", "near_cnn_led_share"]
MEANS = ["mean_time_s", "mean_path_m"]


def sim_harness():
    """The `sim-harness` binary `cargo test --workspace` built (scripts/test.sh runs that first)."""
    env = os.environ.get("XNAV_SIM_HARNESS")
    if env:
        return env
    target = pathlib.Path(os.environ.get("CARGO_TARGET_DIR", ROOT / "target"))
    if not target.is_absolute():
        target = ROOT / target
    for profile in ["debug", "release"]:
        p = target / profile / "sim-harness"
        if p.exists():
            return str(p)
    raise AssertionError(f"no sim-harness binary under {target} "
                         "(cargo build -p sim-harness, or set XNAV_SIM_HARNESS)")


def last_json(stdout: str):
    return json.loads(stdout.strip().splitlines()[-1])


def test_sharded_eval_is_one_eval():
    binary = sim_harness()
    flags = ["--seed", "40", "--world", "stones", "--model", "models/test-actor.onnx"]
    one = subprocess.run([binary, "eval", "--episodes", "8", *flags], cwd=ROOT,
                         capture_output=True, text=True, check=True)
    r = subprocess.run([sys.executable, "scripts/ray_eval.py", "--num-cpus", "2",
                        "--sim-harness", binary, "--episodes", "8", "--shard-episodes", "2",
                        *flags], cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    want, got = last_json(one.stdout), last_json(r.stdout)
    assert list(got) == list(want), "same fields in the same order"
    assert r.stderr.count("[ray_eval] shard ") == 4
    for k in COUNTS + EXACT:
        assert got[k] == want[k], (k, got[k], want[k])
    for k in MEANS:
        assert math.isclose(got[k], want[k], rel_tol=1e-9), (k, got[k], want[k])
    assert got["steps_per_s"] > 0


def test_tune_sweep_reports_every_trial(tmp_path):
    r = subprocess.run([sys.executable, "scripts/ray_tune.py", "--num-cpus", "2",
                        "--trials", "2", "--episodes", "2", "--max-steps", "30",
                        "--storage", str(tmp_path)],
                       cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    out = last_json(r.stdout)
    trials = out["trials"]
    assert len(trials) == 2
    assert trials[0]["speed"] != trials[1]["speed"], "Tune sampled two parameter sets"
    for t in trials:
        assert 1 <= t["episodes"] <= 2  # ASHA may stop one after its first episode
        assert 0.0 <= t["success_rate"] <= 1.0 and 0.0 <= t["crash_rate"] <= 1.0
    assert out["best"] in trials


def test_training_seed_sweep_trains_one_learner_per_seed(tmp_path):
    r = subprocess.run([sys.executable, "scripts/ray_train_sweep.py", "--num-cpus", "2",
                        "--seeds", "2", "--iterations", "2", "--population", "3", "--elite", "2",
                        "--episodes", "1", "--val-episodes", "2", "--max-steps", "30",
                        "--storage", str(tmp_path)],
                       cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    out = last_json(r.stdout)
    trials = out["trials"]
    assert [t["train_seed"] for t in trials] == [0, 1], "one trial per training seed"
    for t in trials:
        assert [c["iteration"] for c in t["curve"]] == [1, 2], "a learning curve per trial"
        for c in t["curve"]:
            assert 0.0 <= c["val_success_rate"] <= 1.0 and 0.0 <= c["val_crash_rate"] <= 1.0
            assert math.isfinite(c["train_return"])
        assert 0.3 <= t["final"]["speed"] <= 1.0 and 0.0 <= t["final"]["brake"] <= 1.0
    assert trials[0]["final"] != trials[1]["final"], "different seeds, different learners"
    finals = [t["curve"][-1]["val_success_rate"] for t in trials]
    assert out["final_val_success"]["min"] == min(finals)


def test_training_seed_sweep_refuses_overlapping_seed_sets():
    r = subprocess.run([sys.executable, "scripts/ray_train_sweep.py", "--seeds", "2",
                        "--train-seed", "100", "--val-seed", "105"],
                       cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "overlap the held-out seeds" in r.stderr, r.stderr
