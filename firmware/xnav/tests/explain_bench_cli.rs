//! `xnav explain` and `xnav bench` as other tools call them: the exact JSON shapes, the
//! accepted tensor shapes, and bad input giving exit != 0 with one line on stderr.

use std::path::{Path, PathBuf};
use std::process::Command;

use serde_json::{json, Value};

fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..")
}

fn model() -> PathBuf {
    root().join("models/test-actor.onnx")
}

fn golden() -> Value {
    let p = root().join("models/golden/test-actor.json");
    serde_json::from_str(&std::fs::read_to_string(p).unwrap()).unwrap()
}

fn xnav(args: &[&str]) -> (i32, String, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_xnav"))
        .args(args)
        .output()
        .expect("run xnav");
    (
        out.status.code().unwrap_or(-1),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

fn write(dir: &Path, name: &str, v: &Value) -> String {
    let p = dir.join(name);
    std::fs::write(&p, v.to_string()).unwrap();
    p.display().to_string()
}

fn shape(v: &Value) -> Vec<u64> {
    v["shape"]
        .as_array()
        .unwrap()
        .iter()
        .map(|d| d.as_u64().unwrap())
        .collect()
}

fn nums(v: &Value) -> Vec<f64> {
    v.as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_f64().unwrap())
        .collect()
}

fn explain(dir: &Path, input: &Value, extra: &[&str]) -> Value {
    let inp = write(dir, "in.json", input);
    let m = model().display().to_string();
    let mut args = vec!["explain", "--model", &m, "--input", &inp];
    args.extend_from_slice(extra);
    let (code, out, err) = xnav(&args);
    assert_eq!(code, 0, "stderr: {err}");
    serde_json::from_str(&out).expect("stdout is JSON")
}

#[test]
fn explain_prints_the_contract_shapes_and_matches_shap() {
    let g = golden();
    let c = &g["cases"][2];
    let dir = tempfile::tempdir().unwrap();
    let input = json!({"depth": c["depth"], "state": c["state"]});
    let out = explain(dir.path(), &input, &[]);
    let results = out["results"].as_array().unwrap();
    assert_eq!(results.len(), 1);
    let r = &results[0];
    assert_eq!(nums(&r["action"]).len(), 3);
    assert_eq!(nums(&r["reference_action"]).len(), 3);
    assert_eq!(nums(&r["head_features"]).len(), 14);
    assert_eq!(shape(&r["head_shap"]), [3, 14]);
    assert_eq!(nums(&r["head_shap"]["data"]).len(), 42);
    assert_eq!(shape(&r["shap_cam"]), [3, 20, 25]);
    assert_eq!(nums(&r["shap_cam"]["data"]).len(), 1500);
    assert!(r["text"].as_str().unwrap().ends_with('.'));
    assert!(r.get("depth_shap").is_none() && r.get("state_shap").is_none());
    for (a, b) in nums(&r["action"]).iter().zip(nums(&c["action"])) {
        assert!((a - b).abs() < 1e-5);
    }
    // --pixels adds the pixel level, equal to shap's.
    let out = explain(dir.path(), &input, &["--pixels"]);
    let r = &out["results"][0];
    assert_eq!(shape(&r["depth_shap"]), [3, 80, 100]);
    assert_eq!(shape(&r["state_shap"]), [3, 6]);
    let ours = nums(&r["depth_shap"]["data"]);
    let want = nums(&c["depth_shap"]["data"]);
    let scale = want.iter().fold(0.0f64, |m, v| m.max(v.abs()));
    let diff = ours
        .iter()
        .zip(&want)
        .fold(0.0f64, |m, (a, b)| m.max((a - b).abs()));
    assert!(
        diff / scale <= 1e-5,
        "depth_shap {:e} relative",
        diff / scale
    );
}

#[test]
fn cases_form_batched_shapes_and_an_explicit_reference() {
    let g = golden();
    let dir = tempfile::tempdir().unwrap();
    let c0 = &g["cases"][1];
    let c1 = &g["cases"][3];
    let batched = |c: &Value| {
        json!({
            "depth": {"shape": [1, 1, 80, 100], "data": c["depth"]["data"]},
            "state": {"shape": [1, 6], "data": c["state"]["data"]},
        })
    };
    let three = json!({"depth": {"shape": [1, 80, 100], "data": c1["depth"]["data"]}, "state": c1["state"]});
    let out = explain(
        dir.path(),
        &json!({"cases": [batched(c0), three, batched(c1)]}),
        &[],
    );
    let rs = out["results"].as_array().unwrap();
    assert_eq!(rs.len(), 3);
    assert_eq!(rs[1]["action"], rs[2]["action"]);
    for (a, b) in nums(&rs[0]["action"]).iter().zip(nums(&c0["action"])) {
        assert!((a - b).abs() < 1e-5);
    }
    // The input as its own reference: nothing to attribute.
    let r = write(dir.path(), "ref.json", &batched(c0));
    let out = explain(dir.path(), &batched(c0), &["--reference", &r, "--pixels"]);
    let r0 = &out["results"][0];
    assert_eq!(r0["action"], r0["reference_action"]);
    assert!(nums(&r0["head_shap"]["data"]).iter().all(|v| *v == 0.0));
    assert!(nums(&r0["depth_shap"]["data"]).iter().all(|v| *v == 0.0));
}

fn assert_refused(args: &[&str], want: &str) {
    let (code, out, err) = xnav(args);
    assert_ne!(code, 0, "{args:?} succeeded: {out}");
    let lines: Vec<&str> = err.lines().collect();
    assert_eq!(
        lines.len(),
        1,
        "{args:?}: stderr must be one line, got {err:?}"
    );
    assert!(
        lines[0].contains(want),
        "{args:?}: {:?} should name {want:?}",
        lines[0]
    );
}

#[test]
fn bad_input_exits_nonzero_with_one_line_naming_the_problem() {
    let g = golden();
    let c = &g["cases"][1];
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let m = model().display().to_string();
    let good = json!({"depth": c["depth"], "state": c["state"]});
    let run = |name: &str, v: &Value, want: &str| {
        let p = write(d, name, v);
        assert_refused(&["explain", "--model", &m, "--input", &p], want);
    };
    run(
        "shape.json",
        &json!({"depth": {"shape": [80, 99], "data": [0.0]}, "state": c["state"]}),
        "[80, 99]",
    );
    run(
        "len.json",
        &json!({"depth": {"shape": [80, 100], "data": [0.0, 1.0]}, "state": c["state"]}),
        "data values",
    );
    run(
        "nostate.json",
        &json!({"depth": c["depth"]}),
        "no \"state\"",
    );
    run(
        "nodepth.json",
        &json!({"cases": [{"state": c["state"]}]}),
        "cases[0] has no \"depth\"",
    );
    run(
        "state7.json",
        &json!({"depth": c["depth"], "state": {"shape": [7], "data": [0.5, 0.5, 0.5, 0.5, 0.5, 0.5, 0.5]}}),
        "state has shape [7]",
    );
    run(
        "nan.json",
        &json!({"depth": c["depth"], "state": {"shape": [6], "data": [0.5, 0.5, "NaN", 0.5, 0.5, 0.5]}}),
        "not a number",
    );
    run(
        "range.json",
        &json!({"depth": c["depth"], "state": {"shape": [6], "data": [0.5, 0.5, 1.5, 0.5, 0.5, 0.5]}}),
        "outside 0..1",
    );
    run("empty.json", &json!({"cases": []}), "empty");
    let junk = d.join("junk.json");
    std::fs::write(&junk, "{not json").unwrap();
    assert_refused(
        &[
            "explain",
            "--model",
            &m,
            "--input",
            &junk.display().to_string(),
        ],
        "not valid JSON",
    );
    // JSON has no NaN literal; a NaN token is a parse error, named as such.
    std::fs::write(&junk, "{\"depth\": {\"shape\": [6], \"data\": [NaN]}}").unwrap();
    assert_refused(
        &[
            "explain",
            "--model",
            &m,
            "--input",
            &junk.display().to_string(),
        ],
        "not valid JSON",
    );
    let gp = write(d, "good.json", &good);
    assert_refused(
        &["explain", "--model", &m, "--input", "/nonexistent/in.json"],
        "cannot read input",
    );
    assert_refused(
        &["explain", "--model", "/nonexistent/m.onnx", "--input", &gp],
        "not found",
    );
    assert_refused(
        &["explain", "--model", &gp, "--input", &gp],
        "not an ONNX model",
    );
    let bad_ref = write(d, "badref.json", &json!({"depth": c["depth"]}));
    assert_refused(
        &[
            "explain",
            "--model",
            &m,
            "--input",
            &gp,
            "--reference",
            &bad_ref,
        ],
        "reference has no \"state\"",
    );
    assert_refused(&["bench", "--model", &m, "--ticks", "0"], "--ticks");
}

#[test]
fn bench_prints_one_json_line_with_every_timing() {
    let m = model().display().to_string();
    let (code, out, err) = xnav(&["bench", "--model", &m, "--ticks", "30"]);
    assert_eq!(code, 0, "{err}");
    let lines: Vec<&str> = out.lines().collect();
    assert_eq!(lines.len(), 1, "{out}");
    let v: Value = serde_json::from_str(lines[0]).unwrap();
    assert_eq!(v["ticks"], 30);
    for k in [
        "tick_ns_median",
        "tick_ns_p99",
        "forward_ns_median",
        "pixel_shap_ns_median",
        "exact_head_ns_median",
    ] {
        assert!(v[k].as_u64().unwrap() > 0, "{k} in {v}");
    }
    // tract's forward only with the `tract` feature (it builds all of tract-onnx).
    if cfg!(feature = "tract") {
        assert!(v["tract_forward_ns_median"].as_u64().unwrap() > 0, "{v}");
    } else {
        assert!(v.get("tract_forward_ns_median").is_none(), "{v}");
    }
    assert_eq!(v["actions"], 3);
    assert!(v["tick_ns_p99"].as_u64() >= v["tick_ns_median"].as_u64());
}

/// `bytes` of an ONNX ModelProto without its top-level field `field` (metadata_props is
/// 14): a plain export as `torch.onnx.export` writes it, without the xnav document.
fn without_field(bytes: &[u8], field: u64) -> Vec<u8> {
    fn varint(b: &[u8], i: &mut usize) -> u64 {
        let mut v = 0u64;
        let mut shift = 0;
        loop {
            let x = b[*i];
            *i += 1;
            v |= ((x & 0x7f) as u64) << shift;
            if x & 0x80 == 0 {
                return v;
            }
            shift += 7;
        }
    }
    let mut out = Vec::with_capacity(bytes.len());
    let mut i = 0;
    while i < bytes.len() {
        let start = i;
        let tag = varint(bytes, &mut i);
        match tag & 7 {
            0 => {
                varint(bytes, &mut i);
            }
            2 => {
                let n = varint(bytes, &mut i) as usize;
                i += n;
            }
            w => panic!("wire type {w} at top level"),
        }
        if tag >> 3 != field {
            out.extend_from_slice(&bytes[start..i]);
        }
    }
    out
}

#[test]
fn a_plain_export_explains_with_a_reference_and_one_stderr_line() {
    let dir = tempfile::tempdir().unwrap();
    let bytes = std::fs::read(model()).unwrap();
    let plain = dir.path().join("plain.onnx");
    std::fs::write(&plain, without_field(&bytes, 14)).unwrap();
    let pm = plain.display().to_string();
    let g = golden();
    let c = &g["cases"][2];
    let input = json!({"depth": c["depth"], "state": c["state"]});
    let inp = write(dir.path(), "in.json", &input);
    // Without --reference: refused, saying what to give.
    let (code, out, err) = xnav(&["explain", "--model", &pm, "--input", &inp]);
    assert_ne!(code, 0);
    assert!(out.is_empty());
    assert!(err.contains("--reference"), "{err}");
    // With the paper's reference: the numbers of the file with metadata.
    let r = write(dir.path(), "ref.json", &g["reference"]);
    let (code, out, err) = xnav(&[
        "explain",
        "--model",
        &pm,
        "--input",
        &inp,
        "--reference",
        &r,
    ]);
    assert_eq!(code, 0, "{err}");
    let notes: Vec<&str> = err
        .lines()
        .filter(|l| l.contains("no xnav metadata"))
        .collect();
    assert_eq!(notes.len(), 1, "one line on stderr: {err}");
    let v: Value = serde_json::from_str(&out).unwrap();
    let with_meta = explain(dir.path(), &input, &[]);
    assert_eq!(
        v["results"][0]["head_shap"],
        with_meta["results"][0]["head_shap"]
    );
    assert_eq!(v["results"][0]["action"], with_meta["results"][0]["action"]);
    // bench times it too.
    let (code, out, err) = xnav(&["bench", "--model", &pm, "--ticks", "20"]);
    assert_eq!(code, 0, "{err}");
    assert!(out.contains("exact_head_ns_median"));
}

#[test]
fn explain_exact_matches_independent_exact_shapley_for_both_action_counts() {
    for (model, gold) in [
        ("models/test-actor.onnx", "models/golden/test-actor.json"),
        (
            "models/test-actor-2a.onnx",
            "models/golden/test-actor-2a.json",
        ),
    ] {
        let g: Value =
            serde_json::from_str(&std::fs::read_to_string(root().join(gold)).unwrap()).unwrap();
        let n = g["reference_action"].as_array().unwrap().len();
        let cases: Vec<Value> = g["cases"]
            .as_array()
            .unwrap()
            .iter()
            .map(|c| json!({"depth": c["depth"], "state": c["state"]}))
            .collect();
        let dir = tempfile::tempdir().unwrap();
        let inp = write(dir.path(), "in.json", &json!({ "cases": cases }));
        let m = root().join(model).display().to_string();
        let (code, out, err) = xnav(&["explain", "--model", &m, "--input", &inp, "--exact"]);
        assert_eq!(code, 0, "{err}");
        let v: Value = serde_json::from_str(&out).unwrap();
        for (r, c) in v["results"]
            .as_array()
            .unwrap()
            .iter()
            .zip(g["cases"].as_array().unwrap())
        {
            let ex = &r["exact_head_shapley"];
            assert_eq!(shape(ex), vec![n as u64, 14]);
            assert_eq!(shape(&r["head_shap"]), vec![n as u64, 14]);
            assert_eq!(r["action"].as_array().unwrap().len(), n);
            let ours = nums(&ex["data"]);
            let want = nums(&c["head_shapley_exact"]["data"]);
            let scale = want.iter().fold(0.0f64, |m, x| m.max(x.abs()));
            let diff = ours
                .iter()
                .zip(&want)
                .fold(0.0f64, |m, (a, b)| m.max((a - b).abs()));
            assert!(
                diff <= 2e-5 * scale.max(1e-6),
                "{model}: {diff} vs scale {scale}"
            );
        }
        if n == 2 {
            let t = v["results"][1]["text"].as_str().unwrap();
            assert_eq!(t.matches("; ").count(), 1, "two clauses: {t}");
            assert!(
                !t.contains("altitude") && !t.contains("climb") && !t.contains("descend"),
                "{t}"
            );
        }
    }
}

#[test]
fn explain_reads_its_input_from_stdin_with_a_dash() {
    use std::io::Write as _;
    let g = golden();
    let c = &g["cases"][1];
    let input = json!({"depth": c["depth"], "state": c["state"]});
    let m = model().display().to_string();
    let mut child = Command::new(env!("CARGO_BIN_EXE_xnav"))
        .args(["explain", "--model", &m, "--input", "-"])
        .stdin(std::process::Stdio::piped())
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    child
        .stdin
        .take()
        .unwrap()
        .write_all(input.to_string().as_bytes())
        .unwrap();
    let out = child.wait_with_output().unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: Value = serde_json::from_slice(&out.stdout).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let from_file = explain(dir.path(), &input, &[]);
    assert_eq!(v, from_file, "stdin and a file give the same answer");
}
