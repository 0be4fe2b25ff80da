//! Nothing MAVLink-shaped is declared outside this crate: message and command ids come from
//! `xnav_proto::mav::{msg, cmd}` (the `mavlink` dialect's typed constants), mode numbers
//! from `xnav_proto::modes`. A second declaration of a number would let the daemon and the
//! harness's emulator, which judges it, drift apart without a test noticing.
//!
//! The check reads every Rust source of the workspace (and of the fuzz workspace) outside
//! `firmware/proto` and refuses:
//! - a `const MSG_…`, or a `const` named after an id of `mav::msg` / `mav::cmd` that is set
//!   to a number;
//! - a message id compared with a number (`msg_id() == Some(84)`, `msg_id == 30`) or
//!   passed as one (`encode_payload(76, …)`);
//! - a mode number of one autopilot written out (`const PX4_…: u32 = 6 << 16`,
//!   `const APM_…`, `const ARDUPILOT_…`).

use std::path::{Path, PathBuf};

/// Names declared as `pub const NAME` in one of this crate's source files.
fn declared_names(src: &str) -> Vec<String> {
    src.lines()
        .filter_map(|l| l.trim_start().strip_prefix("pub const "))
        .filter_map(|rest| rest.split(':').next())
        .map(|n| n.trim().to_string())
        .collect()
}

/// Name, type and the text after `=` of a `const NAME: T = …;` line, if `line` declares
/// a const.
fn const_decl(line: &str) -> Option<(&str, &str, &str)> {
    let t = line.trim_start();
    let t = t.strip_prefix("pub ").unwrap_or(t);
    let t = t
        .strip_prefix("pub(crate) ")
        .or_else(|| t.strip_prefix("pub(super) "))
        .unwrap_or(t);
    let rest = t.strip_prefix("const ")?;
    let (name, rest) = rest.split_once(':')?;
    let (ty, value) = rest.split_once('=')?;
    Some((name.trim(), ty.trim(), value.trim()))
}

fn starts_with_digit(s: &str) -> bool {
    s.trim_start_matches(['(', ' '])
        .starts_with(|c: char| c.is_ascii_digit())
}

/// Why `line` declares MAVLink numbers of its own, if it does.
fn offence(line: &str, ids: &[String]) -> Option<&'static str> {
    let code = line.split("//").next().unwrap_or("");
    if let Some((name, ty, value)) = const_decl(code) {
        if name.starts_with("MSG_") {
            return Some("a message id declared outside xnav_proto::mav::msg");
        }
        let mode_typed = ty == "u8" || ty == "u32";
        if mode_typed
            && starts_with_digit(value)
            && ["PX4_", "APM_", "ARDUPILOT_"]
                .iter()
                .any(|p| name.starts_with(p))
        {
            return Some("a mode constant outside xnav_proto::modes");
        }
        let bare = name.strip_suffix("_ID").unwrap_or(name);
        if ids.iter().any(|id| id == bare) && starts_with_digit(value) {
            return Some("a MAVLink id written as a number outside xnav_proto::mav");
        }
    }
    for call in ["encode_payload(", "encode_payload_with("] {
        if let Some(at) = code.find(call) {
            if starts_with_digit(&code[at + call.len()..]) {
                return Some("a message id passed as a number");
            }
        }
    }
    for key in ["msg_id()", "msg_id", "message_id()"] {
        let mut rest = code;
        while let Some(at) = rest.find(key) {
            let after = rest[at + key.len()..].trim_start();
            let cmp = after
                .strip_prefix("==")
                .or_else(|| after.strip_prefix("!="));
            if let Some(v) = cmp {
                let v = v.trim_start();
                let v = v.strip_prefix("Some").unwrap_or(v);
                if starts_with_digit(v) {
                    return Some("a message id compared with a number");
                }
            }
            rest = &rest[at + key.len()..];
        }
    }
    None
}

fn rust_files(dir: &Path, out: &mut Vec<PathBuf>) {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return;
    };
    for e in entries.flatten() {
        let p = e.path();
        let name = e.file_name();
        let name = name.to_string_lossy();
        if p.is_dir() {
            if name.starts_with('.') || name == "target" || name == "corpus" {
                continue;
            }
            rust_files(&p, out);
        } else if name.ends_with(".rs") {
            out.push(p);
        }
    }
}

#[test]
fn no_mavlink_numbers_outside_proto() {
    let proto = Path::new(env!("CARGO_MANIFEST_DIR"));
    let root = proto.join("../..");
    let mut ids = declared_names(include_str!("../src/mav/msg.rs"));
    ids.extend(declared_names(include_str!("../src/mav/cmd.rs")));
    assert!(ids.len() >= 20, "id tables not found: {ids:?}");

    let mut files = Vec::new();
    for dir in ["firmware", "sim-harness", "tests", "fuzz"] {
        rust_files(&root.join(dir), &mut files);
    }
    assert!(
        files.len() > 50,
        "workspace sources not found under {root:?}"
    );
    let proto = proto.canonicalize().unwrap();
    let mut found = Vec::new();
    for f in &files {
        if f.canonicalize().unwrap().starts_with(&proto) {
            continue;
        }
        let text = std::fs::read_to_string(f).unwrap();
        for (n, line) in text.lines().enumerate() {
            if let Some(why) = offence(line, &ids) {
                found.push(format!("{}:{}: {why}: {}", f.display(), n + 1, line.trim()));
            }
        }
    }
    assert!(found.is_empty(), "{}", found.join("\n"));
}

#[test]
fn the_check_catches_what_it_is_for() {
    let ids = vec!["HEARTBEAT".to_string(), "DO_SET_MODE".to_string()];
    for bad in [
        "const MSG_ATTITUDE: u32 = 30;",
        "pub const MSG_X: u32 = msg::ATTITUDE;",
        "const DO_SET_MODE: u16 = 176;",
        "pub(crate) const HEARTBEAT_ID: u32 = 0;",
        "const PX4_MAIN_AUTO: u32 = 4;",
        "pub const PX4_OFFBOARD: u32 = 6 << 16;",
        "if frame.msg_id() == Some(84) {",
        "if f.msg_id() != Some( 84) {",
        "while raw.msg_id == 30 {",
        "let n = b.enc.encode_payload(76, &p, None, &mut buf);",
    ] {
        assert!(offence(bad, &ids).is_some(), "not caught: {bad}");
    }
    for fine in [
        "const DO_SET_MODE: u16 = MavCmd::MAV_CMD_DO_SET_MODE as u16;",
        "if frame.msg_id() == Some(msg::SET_POSITION_TARGET_LOCAL_NED) {",
        "let n = msg_id as usize; // msg_id == 0 is HEARTBEAT",
        "const VIEW_H: u32 = 400;",
        "const PX4_SEED: u64 = 1;",
        "pub const PX4_OFFBOARD: u32 = px4::custom_mode(px4::OFFBOARD, 0);",
        "pub const TX_QUEUE_LEN: usize = 32;",
    ] {
        assert_eq!(offence(fine, &ids), None, "wrongly caught: {fine}");
    }
}
