//! Engagement state that survives a restart of the daemon, so that a restarted xnavd never
//! takes back a vehicle the pilot or the autopilot took away in the same flight.
//!
//! One small JSON file, `engagement.json` in `handshake.state_dir` (default `/run/xnavd`,
//! a tmpfs: it does not outlive the companion's boot). A record names the flight it is
//! about: the companion's boot (`/proc/sys/kernel/random/boot_id`), the autopilot's ids and
//! the autopilot's boot instant on the companion's clock (its `time_boot_ms` subtracted
//! from our uptime; an autopilot reboot moves it). A record of another flight is ignored.
//!
//! Written from a small thread (the loop only posts a `Copy` value into a bounded
//! channel); read once at start-up.

use std::path::{Path, PathBuf};
use std::sync::mpsc::{sync_channel, Receiver, SyncSender, TrySendError};

use anyhow::Context as _;
use serde::{Deserialize, Serialize};

/// The record's content and the same-boot rule (the handshake's, in `xnav-logic`).
pub use xnav_logic::engagement::{Engagement, Status, SAME_BOOT_TOLERANCE_MS};

#[derive(Debug, Serialize, Deserialize)]
struct FileRecord {
    boot_id: String,
    autopilot: (u8, u8),
    #[serde(flatten)]
    engagement: Engagement,
}

/// The store: where the file is and which companion boot and autopilot it is for.
#[derive(Clone, Debug)]
pub struct EngagementStore {
    path: PathBuf,
    boot_id: String,
    autopilot: (u8, u8),
}

/// The SHA-256 of a file (the model: what the engagement record and the logs name).
pub fn file_sha256(path: &Path) -> anyhow::Result<[u8; 32]> {
    use sha2::Digest as _;
    let bytes = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
    Ok(sha2::Sha256::digest(&bytes).into())
}

/// [`Engagement::model_hash`] of a SHA-256: its first 8 bytes, big-endian (never 0, which
/// means unknown).
pub fn model_hash(sha256: &[u8; 32]) -> u64 {
    let mut b = [0u8; 8];
    b.copy_from_slice(&sha256[..8]);
    u64::from_be_bytes(b).max(1)
}

/// The companion's boot id (changes at every boot of the Jetson).
pub fn boot_id() -> anyhow::Result<String> {
    let s = std::fs::read_to_string("/proc/sys/kernel/random/boot_id")
        .context("reading /proc/sys/kernel/random/boot_id")?;
    Ok(s.trim().to_string())
}

/// Seconds since the companion booted, as microseconds (`/proc/uptime`, 10 ms steps).
pub fn uptime_us() -> anyhow::Result<i64> {
    let s = std::fs::read_to_string("/proc/uptime").context("reading /proc/uptime")?;
    let secs: f64 = s
        .split_whitespace()
        .next()
        .and_then(|v| v.parse().ok())
        .context("/proc/uptime: unexpected contents")?;
    Ok((secs * 1e6) as i64)
}

impl EngagementStore {
    /// The store in `dir` for `autopilot` (created, mode 0700, if missing).
    pub fn open(dir: &Path, autopilot: (u8, u8)) -> anyhow::Result<Self> {
        Self::with_boot_id(dir, autopilot, boot_id()?)
    }

    /// The same with a given boot id (tests).
    pub fn with_boot_id(dir: &Path, autopilot: (u8, u8), boot_id: String) -> anyhow::Result<Self> {
        {
            use std::os::unix::fs::DirBuilderExt as _;
            std::fs::DirBuilder::new()
                .recursive(true)
                .mode(0o700)
                .create(dir)
                .with_context(|| format!("creating the state directory {}", dir.display()))?;
        }
        let s = Self {
            path: dir.join("engagement.json"),
            boot_id,
            autopilot,
        };
        // Fail now, not in flight, if the directory is not writable.
        let probe = dir.join(".xnavd-write-test");
        std::fs::write(&probe, b"")
            .with_context(|| format!("state directory {} is not writable", dir.display()))?;
        let _ = std::fs::remove_file(&probe);
        Ok(s)
    }

    /// The file.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// The record of this companion boot and autopilot, if there is one (a missing,
    /// unreadable or foreign file is `None`).
    pub fn load(&self) -> Option<Engagement> {
        let text = std::fs::read_to_string(&self.path).ok()?;
        let r: FileRecord = serde_json::from_str(&text).ok()?;
        (r.boot_id == self.boot_id && r.autopilot == self.autopilot).then_some(r.engagement)
    }

    /// Replace the record (write a temporary file, then rename: never a torn record).
    pub fn save(&self, e: &Engagement) -> anyhow::Result<()> {
        let r = FileRecord {
            boot_id: self.boot_id.clone(),
            autopilot: self.autopilot,
            engagement: *e,
        };
        let tmp = self.path.with_extension("json.tmp");
        std::fs::write(&tmp, serde_json::to_vec(&r)?)
            .with_context(|| format!("writing {}", tmp.display()))?;
        std::fs::rename(&tmp, &self.path)
            .with_context(|| format!("renaming to {}", self.path.display()))?;
        Ok(())
    }
}

/// The loop's end of the writer: posts never block and never allocate.
#[derive(Clone, Debug)]
pub struct EngagementTx(SyncSender<Engagement>);

impl EngagementTx {
    /// Queue `e` for writing; `false` if the writer is behind (4 records) or gone.
    pub fn post(&self, e: Engagement) -> bool {
        !matches!(
            self.0.try_send(e),
            Err(TrySendError::Full(_) | TrySendError::Disconnected(_))
        )
    }
}

impl xnav_logic::ports::EngagementSink for EngagementTx {
    fn post(&self, e: Engagement) -> bool {
        EngagementTx::post(self, e)
    }
}

/// Start the writer thread for `store`; it ends when every [`EngagementTx`] is dropped.
pub fn spawn_writer(store: EngagementStore) -> std::io::Result<EngagementTx> {
    let (tx, rx): (SyncSender<Engagement>, Receiver<Engagement>) = sync_channel(4);
    std::thread::Builder::new()
        .name("xnav-state".into())
        .spawn(move || {
            for e in rx {
                match store.save(&e) {
                    Ok(()) => tracing::info!(
                        "engagement state {:?} saved to {}",
                        e.status,
                        store.path().display()
                    ),
                    Err(err) => tracing::error!("engagement state not saved: {err:#}"),
                }
            }
        })?;
    Ok(EngagementTx(tx))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rec(status: Status, boot: i64) -> Engagement {
        Engagement {
            status,
            autopilot_boot_ms: boot,
            home_ned: [1.0, 2.0, -3.0],
            goal_ned: [70.0, 2.0, -3.0],
            model_hash: 0x1234,
        }
    }

    #[test]
    fn a_record_is_read_back_only_for_the_same_boot_and_autopilot() {
        let dir = tempfile::tempdir().unwrap();
        let d = dir.path().join("state");
        let s = EngagementStore::with_boot_id(&d, (1, 1), "boot-a".into()).unwrap();
        assert_eq!(s.load(), None, "nothing yet");
        s.save(&rec(Status::Engaged, 5_000)).unwrap();
        assert_eq!(s.load(), Some(rec(Status::Engaged, 5_000)));
        s.save(&rec(Status::Released, 5_000)).unwrap();
        assert_eq!(s.load().unwrap().status, Status::Released);
        // Another companion boot, or another autopilot: not ours.
        let other_boot = EngagementStore::with_boot_id(&d, (1, 1), "boot-b".into()).unwrap();
        assert_eq!(other_boot.load(), None);
        let other_ap = EngagementStore::with_boot_id(&d, (2, 1), "boot-a".into()).unwrap();
        assert_eq!(other_ap.load(), None);
        // A torn or foreign file is no record, not an error.
        std::fs::write(s.path(), b"{\"boot_id\":").unwrap();
        assert_eq!(s.load(), None);
        // The directory is private.
        use std::os::unix::fs::PermissionsExt as _;
        let mode = std::fs::metadata(&d).unwrap().permissions().mode() & 0o777;
        assert_eq!(mode, 0o700);
    }

    #[test]
    fn the_model_hash_is_the_files_sha256_prefix() {
        let dir = tempfile::tempdir().unwrap();
        let f = dir.path().join("m.onnx");
        std::fs::write(&f, b"abc").unwrap();
        let h = file_sha256(&f).unwrap();
        // SHA-256("abc"), FIPS 180-2's example.
        assert_eq!(h[..4], [0xba, 0x78, 0x16, 0xbf]);
        assert_eq!(model_hash(&h), 0xba78_16bf_8f01_cfea);
        assert_eq!(model_hash(&[0; 32]), 1, "never the 'unknown' 0");
        // A record without the field (an older writer) reads as unknown.
        let r: Engagement = serde_json::from_str(
            r#"{"status":"engaged","autopilot_boot_ms":5,"home_ned":[0,0,0],"goal_ned":[0,0,0]}"#,
        )
        .unwrap();
        assert_eq!(r.model_hash, 0);
    }

    #[test]
    fn the_autopilot_boot_instant_matches_within_the_tolerance() {
        let e = rec(Status::Engaged, 100_000);
        assert!(e.same_boot(100_000 + SAME_BOOT_TOLERANCE_MS));
        assert!(e.same_boot(100_000 - 1_500));
        assert!(
            !e.same_boot(100_000 + SAME_BOOT_TOLERANCE_MS + 1),
            "rebooted"
        );
    }

    #[test]
    fn an_unwritable_state_directory_is_refused_at_open() {
        let dir = tempfile::tempdir().unwrap();
        let file = dir.path().join("not-a-dir");
        std::fs::write(&file, b"x").unwrap();
        let e = EngagementStore::with_boot_id(&file, (1, 1), "b".into()).unwrap_err();
        assert!(format!("{e:#}").contains("state directory"), "{e:#}");
    }

    #[test]
    fn the_writer_thread_saves_what_the_loop_posts() {
        let dir = tempfile::tempdir().unwrap();
        let s = EngagementStore::with_boot_id(dir.path(), (1, 1), "b".into()).unwrap();
        let tx = spawn_writer(s.clone()).unwrap();
        assert!(tx.post(rec(Status::Released, 7)));
        for _ in 0..200 {
            if s.load().is_some() {
                break;
            }
            std::thread::sleep(std::time::Duration::from_millis(5));
        }
        assert_eq!(s.load(), Some(rec(Status::Released, 7)));
        assert!(boot_id().unwrap().len() >= 32);
        assert!(uptime_us().unwrap() > 0);
    }
}
