//! Where the daemon's log goes: the systemd journal with real priorities and structured
//! fields when it runs under systemd, else formatted lines on stderr.
//!
//! Under systemd (`JOURNAL_STREAM` set, or `--log journald`) events go straight to
//! journald through `tracing-journald`: `warn!` lands as priority 4 (warning), `error!`
//! as 3 (err), `info!` as 6 (info), so `journalctl -u xnavd -p warning` shows exactly the
//! faults. The fields the code logs become journal fields with an `XNAV_` prefix:
//! `XNAV_ADDRESS` (the link), `XNAV_EVENT`, `XNAV_MODE` (handshake mode after a
//! transition), `XNAV_RULE` (safety rule after a change); e.g.
//! `journalctl -u xnavd XNAV_RULE=clearance`. Everywhere else the output stays as it was:
//! lines on stderr, coloured only on a terminal.

use std::ffi::OsStr;

/// The `--log` choice on the command line.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum LogFlag {
    /// journald when started by systemd (`JOURNAL_STREAM` set), else stderr.
    Auto,
    /// The systemd journal, whoever started us.
    Journald,
    /// Formatted lines on stderr.
    Stderr,
}

/// Where the log actually goes.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum LogTarget {
    /// Native journald protocol (priorities, fields).
    Journald,
    /// stderr lines; `journal_stream` drops timestamps (journald adds its own).
    Stderr {
        /// stderr is itself connected to the journal.
        journal_stream: bool,
    },
}

/// The target for `flag` given the `JOURNAL_STREAM` variable systemd sets for a service
/// whose stderr is the journal.
pub fn choose(flag: LogFlag, journal_stream: Option<&OsStr>) -> LogTarget {
    let under_systemd = journal_stream.is_some_and(|v| !v.is_empty());
    match flag {
        LogFlag::Journald => LogTarget::Journald,
        LogFlag::Auto if under_systemd => LogTarget::Journald,
        LogFlag::Auto | LogFlag::Stderr => LogTarget::Stderr {
            journal_stream: under_systemd,
        },
    }
}

/// Journal priorities for tracing levels: warn -> warning (4), error -> err (3), info ->
/// info (6), debug and trace -> debug (7).
pub fn priorities() -> tracing_journald::PriorityMappings {
    use tracing_journald::Priority;
    tracing_journald::PriorityMappings {
        error: Priority::Error,
        warn: Priority::Warning,
        info: Priority::Informational,
        debug: Priority::Debug,
        trace: Priority::Debug,
    }
}

/// Install the global subscriber for `target`; `RUST_LOG` filters (default `info`).
/// When the journal socket cannot be reached, falls back to stderr and says so there;
/// returns the target in use.
pub fn init(target: LogTarget) -> LogTarget {
    use std::io::IsTerminal as _;
    use tracing_subscriber::prelude::*;
    use tracing_subscriber::EnvFilter;
    let filter = || EnvFilter::try_from_default_env().unwrap_or_else(|_| EnvFilter::new("info"));
    let target = match target {
        LogTarget::Journald => match tracing_journald::layer() {
            Ok(layer) => {
                let layer = layer
                    .with_field_prefix(Some("XNAV".into()))
                    .with_syslog_identifier("xnavd".into())
                    .with_priority_mappings(priorities());
                tracing_subscriber::registry()
                    .with(filter())
                    .with(layer)
                    .init();
                return LogTarget::Journald;
            }
            Err(e) => {
                eprintln!("xnavd: journald not reachable ({e}); logging to stderr");
                LogTarget::Stderr {
                    journal_stream: false,
                }
            }
        },
        t => t,
    };
    let builder = tracing_subscriber::fmt()
        .with_env_filter(filter())
        .with_writer(std::io::stderr)
        .with_ansi(std::io::stderr().is_terminal())
        .with_target(false);
    match target {
        LogTarget::Stderr {
            journal_stream: true,
        } => builder.without_time().init(),
        _ => builder.init(),
    }
    target
}

/// Structured fields of a loop event for the journal: the new handshake mode of a
/// `mode`/`pilot_override` event (`"prev -> mode"`), the new rule of a `safety` event
/// (`"prev -> rule: clause"`).
pub fn event_fields<'a>(name: &str, detail: &'a str) -> (Option<&'a str>, Option<&'a str>) {
    let after = || detail.split_once(" -> ").map(|(_, b)| b.trim());
    match name {
        "mode" | "pilot_override" => (after(), None),
        "safety" => (
            None,
            after().map(|b| b.split_once(':').map_or(b, |(r, _)| r).trim()),
        ),
        _ => (None, None),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn journald_under_systemd_or_when_asked_else_stderr() {
        let js = Some(OsStr::new("8:12345"));
        assert_eq!(choose(LogFlag::Auto, js), LogTarget::Journald);
        assert_eq!(
            choose(LogFlag::Auto, None),
            LogTarget::Stderr {
                journal_stream: false
            }
        );
        assert_eq!(
            choose(LogFlag::Auto, Some(OsStr::new(""))),
            LogTarget::Stderr {
                journal_stream: false
            }
        );
        assert_eq!(choose(LogFlag::Journald, None), LogTarget::Journald);
        assert_eq!(
            choose(LogFlag::Stderr, js),
            LogTarget::Stderr {
                journal_stream: true
            }
        );
    }

    #[test]
    fn warn_is_warning_and_error_is_err() {
        let p = priorities();
        assert_eq!(p.error as u8, b'3');
        assert_eq!(p.warn as u8, b'4');
        assert_eq!(p.info as u8, b'6');
        assert_eq!(p.debug as u8, b'7');
    }

    #[test]
    fn mode_and_rule_are_taken_from_event_details() {
        assert_eq!(
            event_fields("mode", "prestream -> navigate"),
            (Some("navigate"), None)
        );
        assert_eq!(
            event_fields("safety", "nominal -> clearance: obstacle at 0.8 m ahead"),
            (None, Some("clearance"))
        );
        assert_eq!(
            event_fields("safety", "clearance -> nominal"),
            (None, Some("nominal"))
        );
        assert_eq!(event_fields("link_lost", "reconnects 1"), (None, None));
    }
}
