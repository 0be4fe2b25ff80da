//! The signing timestamps' high-water mark, kept in a file across restarts and reboots.
//!
//! MAVLink 2 signing requires every timestamp on a link to be newer than the last one the
//! receiver accepted; a receiver drops older ones as replays, silently. Our timestamps come
//! from the wall clock, which on a Jetson without RTC or NTP starts in the past after a
//! reboot. So the link keeps a mark [`LEASE`] ahead of the newest timestamp it has used,
//! rewritten (atomically: a temporary file, then a rename) whenever what it has used gets
//! within half a lease of it, and a new run starts above the stored mark. A run that is
//! killed can therefore never have used a timestamp beyond the mark. A wall clock behind the
//! mark at start, or a jump of the wall clock against the monotonic clock while running, is
//! logged as a warning.

use std::path::Path;

use xnav_proto::mav::{signing_timestamp_now, SigningKey};

/// How far ahead of the newest used timestamp the stored mark is (signing units of 10 µs):
/// 30 s. Short, because a restart starts up to this far ahead of the wall clock, and a
/// receiver refuses a new stream more than a minute behind the newest timestamp it saw.
pub const LEASE: u64 = 3_000_000;

/// A wall-clock step against the monotonic clock larger than this (µs) is logged.
pub const JUMP_US: i64 = 1_000_000;

/// The stored mark, if the file holds one (a decimal number of signing units).
pub fn read(file: &Path) -> Option<u64> {
    std::fs::read_to_string(file).ok()?.trim().parse().ok()
}

/// Store `mark` in `file` atomically.
pub fn write(file: &Path, mark: u64) -> std::io::Result<()> {
    let tmp = file.with_extension("tmp");
    std::fs::write(&tmp, format!("{mark}\n"))?;
    std::fs::rename(&tmp, file)
}

/// Before the first frame: start `key` above the stored mark (the wall clock may be behind
/// it: logged) and store a fresh mark a lease ahead. A file that cannot be read or written
/// is logged, not fatal: signing then rests on the wall clock alone.
pub fn start_above(key: &mut SigningKey, file: &Path) {
    let wall = signing_timestamp_now();
    match read(file) {
        Some(stored) => {
            if wall < stored {
                tracing::warn!(
                    "the wall clock is {:.1} s behind the signing timestamps' stored mark ({}): \
                     no RTC or NTP? signing continues above the mark",
                    (stored - wall) as f64 / 1e5,
                    file.display()
                );
            }
            key.advance_to(stored);
        }
        None if file.exists() => tracing::warn!(
            "signing timestamp mark {} is unreadable: starting from the wall clock",
            file.display()
        ),
        None => tracing::info!(
            "no signing timestamp mark at {} yet: starting from the wall clock",
            file.display()
        ),
    }
    let start = key.last_timestamp().max(wall);
    key.advance_to(start);
    if let Err(e) = write(file, start + LEASE) {
        tracing::warn!(
            "cannot store the signing timestamp mark in {}: {e}; after a restart with the wall \
             clock behind, the autopilot may drop our frames as replays",
            file.display()
        );
    }
}

/// Keeps the stored mark ahead of the used timestamps and watches the wall clock.
#[derive(Debug)]
pub struct Keeper {
    mark: u64,
    /// Wall clock minus monotonic clock (µs) when last looked at.
    offset_us: i64,
    failed: bool,
}

impl Keeper {
    /// After [`start_above`]: `used` is the key's last timestamp, `offset_us` the wall
    /// clock minus the monotonic clock now.
    pub fn new(used: u64, offset_us: i64) -> Self {
        Self {
            mark: used + LEASE,
            offset_us,
            failed: false,
        }
    }

    /// A new mark to store, if `used` came within half a lease of the stored one.
    pub fn due(&self, used: u64) -> Option<u64> {
        (used + LEASE / 2 >= self.mark).then_some(used + LEASE)
    }

    /// The mark was stored (`Ok`) or not.
    pub fn stored(&mut self, mark: u64, r: std::io::Result<()>, file: &Path) {
        match r {
            Ok(()) => {
                self.mark = mark;
                self.failed = false;
            }
            Err(e) => {
                if !self.failed {
                    tracing::warn!(
                        "cannot store the signing timestamp mark in {}: {e}",
                        file.display()
                    );
                }
                // The old mark stands, so it is due again at the next look.
                self.failed = true;
            }
        }
    }

    /// The wall clock against the monotonic one: `Some(step in µs)` if it jumped by more
    /// than [`JUMP_US`] since the last look (logged by the caller).
    pub fn clock_step(&mut self, offset_us: i64) -> Option<i64> {
        let step = offset_us - self.offset_us;
        self.offset_us = offset_us;
        (step.abs() > JUMP_US).then_some(step)
    }
}

/// Wall clock minus [`super::mono_us`] (µs).
pub fn wall_offset_us() -> i64 {
    let wall = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_micros() as i64);
    wall - super::mono_us() as i64
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_restart_starts_above_the_stored_mark_even_with_the_clock_behind() {
        let dir = tempfile::tempdir().unwrap();
        let file = dir.path().join("signing-timestamp");
        let now = signing_timestamp_now();
        // A mark an hour ahead of the wall clock (the clock was set back, no RTC).
        let ahead = now + 360_000_000;
        write(&file, ahead).unwrap();
        let mut key = SigningKey::new([7; 32], 0);
        start_above(&mut key, &file);
        assert!(key.last_timestamp() >= ahead);
        // The new mark is a lease above where this run starts.
        assert_eq!(read(&file), Some(key.last_timestamp() + LEASE));
        // No file: from the wall clock, and one is written.
        let file2 = dir.path().join("fresh");
        let mut key = SigningKey::new([7; 32], 0);
        start_above(&mut key, &file2);
        let used = key.last_timestamp();
        assert!(used >= now && used < now + 100_000_000);
        assert_eq!(read(&file2), Some(used + LEASE));
        // An unwritable place: logged, signing goes on from the wall clock.
        let mut key = SigningKey::new([7; 32], 0);
        start_above(&mut key, Path::new("/nonexistent/dir/mark"));
        assert!(key.last_timestamp() >= now);
    }

    #[test]
    fn the_mark_is_renewed_half_a_lease_before_it_is_used_up() {
        let mut k = Keeper::new(1_000, 0);
        assert_eq!(k.due(1_000), None);
        assert_eq!(k.due(1_000 + LEASE / 2 - 1), None);
        let m = k.due(1_000 + LEASE / 2).expect("due");
        assert_eq!(m, 1_000 + LEASE / 2 + LEASE);
        k.stored(m, Ok(()), Path::new("x"));
        assert_eq!(k.due(1_000 + LEASE / 2 + 1), None);
        // A failed store is retried at the next look.
        let used = m - LEASE / 2;
        let m2 = k.due(used).expect("due");
        k.stored(m2, Err(std::io::Error::other("full")), Path::new("x"));
        assert_eq!(k.due(used), Some(m2));
    }

    #[test]
    fn a_wall_clock_step_is_seen_either_way() {
        let mut k = Keeper::new(0, 5_000_000);
        assert_eq!(k.clock_step(5_000_400), None);
        assert_eq!(k.clock_step(2_000_000), Some(-3_000_400));
        assert_eq!(k.clock_step(62_000_000), Some(60_000_000));
    }
}
