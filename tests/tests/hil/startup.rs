//! Start-up failures: a corrupt model file and bad configs. The daemon must exit non-zero
//! with one clear message naming what to fix, panic never, and send nothing to the
//! autopilot.

use std::net::UdpSocket;
use std::path::Path;
use std::time::Duration;

use xnav_hil::{run_daemon, Flight};

use crate::models;

/// A config for a direct run: the shipped sim config, the link pointed at `port`, the
/// recorder in `dir`, plus `extra` (merged).
fn config(dir: &Path, port: u16, model: &Path, extra: &str) -> std::path::PathBuf {
    let base = std::fs::read_to_string(xnav_hil::workspace_root().join("deploy/xnavd-sim.toml"))
        .expect("read sim config");
    let mut t: toml::Table = base.parse().expect("toml");
    let over: toml::Table = format!(
        "model = {:?}\n[link]\naddress = \"udpout:127.0.0.1:{port}\"\n[depth]\nsource = \"sim\"\n[depth.sim]\nbind = \"127.0.0.1:{}\"\n[recorder]\ndir = {:?}\n",
        model.display().to_string(),
        xnav_hil::free_udp_port(),
        dir.join("rec").display().to_string()
    )
    .parse()
    .expect("toml");
    xnav_hil::merge(&mut t, over);
    let mut text = toml::to_string(&t).expect("toml");
    text.push_str(extra);
    let p = dir.join("xnavd.toml");
    std::fs::write(&p, text).expect("write");
    p
}

struct Case {
    name: &'static str,
    /// Appended to the config text (may break it on purpose).
    extra: &'static str,
    /// `None`: the shipped test model.
    model: Option<&'static Path>,
    /// Exit code.
    code: i32,
    /// The one error line must contain all of these.
    says: &'static [&'static str],
}

fn check(c: &Case) {
    let dir = xnav_hil::runs_dir().join(format!("startup_{}", c.name));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).expect("dir");
    let link = UdpSocket::bind("127.0.0.1:0").expect("bind");
    let port = link.local_addr().expect("addr").port();
    let test_model = models::test_actor();
    let model = c.model.unwrap_or(test_model.as_path());
    let cfg = config(&dir, port, model, c.extra);
    let r = run_daemon(&cfg, &link, Duration::from_secs(20));
    let st = r
        .status
        .unwrap_or_else(|| panic!("{}: xnavd still running after 20 s: {}", c.name, r.stderr));
    assert_eq!(
        st.code(),
        Some(c.code),
        "{}: exit status {st}; stderr:\n{}",
        c.name,
        r.stderr
    );
    assert!(!r.stderr.contains("panicked"), "{}: {}", c.name, r.stderr);
    assert_eq!(
        r.link_bytes, 0,
        "{}: sent {} bytes to the autopilot",
        c.name, r.link_bytes
    );
    let errors: Vec<&str> = r
        .stderr
        .lines()
        .filter(|l| l.starts_with("xnavd: ") || l.contains("ERROR"))
        .collect();
    assert_eq!(
        errors.len(),
        1,
        "{}: want exactly one error message, got:\n{}",
        c.name,
        r.stderr
    );
    // The message may go on for a few lines (a TOML error shows the offending line).
    for w in c.says {
        assert!(
            r.stderr.contains(w),
            "{}: the message does not say {w:?}: {}",
            c.name,
            r.stderr
        );
    }
    assert!(
        r.stdout.is_empty(),
        "{}: stdout not empty: {}",
        c.name,
        r.stdout
    );
    std::fs::write(dir.join("stderr.txt"), &r.stderr).expect("write");
    eprintln!("hil[startup_{}]: exit {} — {}", c.name, c.code, errors[0]);
}

#[test]
fn corrupt_model_file_exits_with_one_message_and_sends_nothing() {
    check(&Case {
        name: "corrupt_model",
        extra: "",
        model: Some(models::truncated()),
        code: 1,
        says: &["model", "truncated.onnx"],
    });
}

#[test]
fn missing_model_file_exits_with_one_message() {
    check(&Case {
        name: "missing_model",
        extra: "",
        model: Some(Path::new("/nonexistent/xnav/actor.onnx")),
        code: 2,
        says: &["/nonexistent/xnav/actor.onnx"],
    });
}

#[test]
fn bad_configs_exit_2_naming_the_field() {
    for c in [
        Case {
            name: "misspelt_key",
            extra: "\n[control]\nrate_hx = 60.0\n",
            model: None,
            code: 2,
            says: &["rate_hx"],
        },
        Case {
            name: "out_of_range",
            extra: "\n[limits]\nmax_v_xy = -1.0\n",
            model: None,
            code: 2,
            says: &["limits.max_v_xy"],
        },
        Case {
            name: "not_toml",
            extra: "\nthis is [not toml\n",
            model: None,
            code: 2,
            says: &["xnavd.toml"],
        },
        Case {
            name: "unknown_section",
            extra: "\n[camera]\nfps = 30\n",
            model: None,
            code: 2,
            says: &["camera"],
        },
    ] {
        check(&c);
    }
}

#[test]
fn corrupt_model_through_the_harness_the_vehicle_sees_nothing() {
    let mut fl = Flight::new("startup_corrupt_model_fly", models::truncated(), 15.0);
    fl.startup_timeout_s = 4.0;
    fl.duration_s = 2.0;
    let f = fl.fly();
    assert!(f.status.success(), "harness: {}", f.harness_log);
    assert_eq!(f.summary["daemon_exit_codes"], serde_json::json!([1]));
    assert_eq!(f.count("episodes_without_daemon"), 1);
    assert_eq!(f.count("setpoints_received"), 0);
    let fc = &f.episode["fc"];
    assert_eq!(fc["companion_heartbeats"], 0, "{fc}");
    assert_eq!(fc["commands"], 0, "{fc}");
    assert_eq!(f.count("daemon_panics"), 0);
    assert!(!f.daemon_log.contains("panicked"));
}
