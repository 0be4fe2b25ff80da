//! The MAVLink link to the autopilot: one tokio task per link that reads, filters,
//! verifies and decodes the autopilot's frames into a [`VehicleSnapshot`], and writes
//! our frames (setpoints, commands, GCS text, our own 1 Hz HEARTBEAT).
//!
//! The control loop touches it only through allocation-free, non-blocking handles:
//! [`LinkRx::snapshot`] (a `Copy` of the newest vehicle state), [`LinkTx::send_setpoint`]
//! (the tick's typed [`Setpoint`]) and [`LinkTx::try_send`] (copies any other frame into a
//! bounded, preallocated queue; a full queue drops and counts). Setpoints do not queue and
//! are encoded, stamped and signed once, by whoever puts them on the wire: on a UDP link
//! the loop's own thread (no hand-over to the task's wake-up), else the link task, from a
//! one-setpoint slot where the newest wins and one older than one tick period when its
//! turn comes is dropped (both counted), so a slow link never flies an old command.
//!
//! Addresses (see [`Address`]): `serial:/dev/ttyTHS1:921600`, `udpin:0.0.0.0:14540`,
//! `udpout:127.0.0.1:14550`, `udpbcast:192.168.1.255:14550`, `tcpout:host:5760`,
//! `tcpin:0.0.0.0:5760`. When the link goes away (serial device
//! unplugged, TCP closed) the task reconnects every `reconnect_s`; on UDP, peer silence
//! only makes the snapshot's stamps grow old.
//!
//! Only frames from the configured autopilot system/component are used. With MAVLink 2
//! signing configured, every outgoing frame is signed and unsigned or wrongly signed
//! incoming frames are dropped and counted.

mod address;
mod io;
pub mod mark;
mod rx;
mod slot;

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex, OnceLock};
use std::time::Instant;

use anyhow::Context as _;
use serde::{Deserialize, Serialize};

pub use address::Address;
pub use rx::{heading_rate, FrameVerdict, RxState};

use xnav_proto::mav::{Encoder, OutFrame, Setpoint, SigningKey, COMP_ID_ONBOARD_COMPUTER};

/// Frames the writer queue holds; the loop sends ~2 per tick at 60 Hz, so this is
/// several ticks of slack before anything is dropped.
pub const TX_QUEUE_LEN: usize = 32;

/// One tick at 60 Hz: the default age limit of a setpoint at send time.
pub const DEFAULT_SETPOINT_MAX_AGE_US: u64 = 16_667;
/// Default `link.command_max_age_ms`: shorter than the handshake's mode retry (1 s), so a
/// retried request never goes out beside the late first one.
pub const DEFAULT_COMMAND_MAX_AGE_MS: u32 = 500;
/// Default `link.serial_backlog_ms`: three ticks at 60 Hz.
pub const DEFAULT_SERIAL_BACKLOG_MS: u32 = 50;

/// Microseconds on the process-wide monotonic clock: the time base of every stamp in a
/// [`VehicleSnapshot`] (its epoch is the first call in the process).
pub fn mono_us() -> u64 {
    static EPOCH: OnceLock<Instant> = OnceLock::new();
    EPOCH.get_or_init(Instant::now).elapsed().as_micros() as u64
}

/// The `[link]` section of the daemon's configuration.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LinkConfig {
    /// Where the autopilot is: `serial:/dev/ttyTHS1:921600` (Jetson TELEM2),
    /// `udpin:0.0.0.0:14540` (PX4 SITL's offboard port), `udpout:127.0.0.1:14550`,
    /// `tcpout:127.0.0.1:5760` (ArduPilot SITL), `tcpin:0.0.0.0:5760` (one peer connects
    /// to us) or `udpbcast:192.168.1.255:14550` (broadcast, receive on the same port).
    pub address: String,
    /// Our MAVLink system id. A companion shares its vehicle's id, so the default is the
    /// autopilot's usual 1.
    pub system_id: u8,
    /// Our component id: 191 = `MAV_COMP_ID_ONBOARD_COMPUTER`.
    pub component_id: u8,
    /// System id of the autopilot we listen to and command (default 1).
    pub autopilot_system_id: u8,
    /// Component id of the autopilot (default 1 = `MAV_COMP_ID_AUTOPILOT1`).
    pub autopilot_component_id: u8,
    /// Rate of our own HEARTBEAT (Hz); MAVLink expects 1.
    pub heartbeat_hz: f32,
    /// Seconds between reconnect attempts after the link went away.
    pub reconnect_s: f32,
    /// MAVLink 2 message signing; absent = off.
    pub signing: Option<SigningConfig>,
    /// A queued frame (mode request, command, GCS text; not the setpoint, which has its
    /// own one-tick limit) older than this when the writer gets to it is dropped, counted
    /// (`commands_expired`) and logged: a command the link could not carry in time is no
    /// longer the daemon's intent.
    pub command_max_age_ms: u32,
    /// Serial links: at most this many milliseconds of bytes (at the configured baud, 10
    /// bits a byte) wait on their way to the wire. A setpoint is written only while less
    /// than this is outstanding, other frames only while they keep it within half of it;
    /// the rest wait in the queue (where their age limit applies) instead of in the tty's
    /// kernel buffer, where nothing sees them age.
    pub serial_backlog_ms: u32,
}

impl Default for LinkConfig {
    fn default() -> Self {
        Self {
            address: "udpin:0.0.0.0:14540".to_string(),
            system_id: 1,
            component_id: COMP_ID_ONBOARD_COMPUTER,
            autopilot_system_id: 1,
            autopilot_component_id: 1,
            heartbeat_hz: 1.0,
            reconnect_s: 1.0,
            signing: None,
            command_max_age_ms: DEFAULT_COMMAND_MAX_AGE_MS,
            serial_backlog_ms: DEFAULT_SERIAL_BACKLOG_MS,
        }
    }
}

/// MAVLink 2 signing: when present, all outgoing frames are signed and incoming frames
/// that are unsigned, wrongly signed or replayed are dropped (and counted).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SigningConfig {
    /// The shared secret: a file holding exactly 32 raw bytes, or 64 hexadecimal
    /// characters (surrounding whitespace ignored) — the same key the autopilot has
    /// (PX4/ArduPilot `SETUP_SIGNING`). Make one with `head -c 32 /dev/urandom > key`; a
    /// key set up with MAVProxy's `signing setup PASSPHRASE` is SHA-256 of the passphrase:
    /// `printf %s PASSPHRASE | sha256sum | cut -c1-64 > key`. It must be readable by the
    /// daemon's user only (`chmod 600`): a key others can read is refused, as is one of
    /// all zero bytes.
    pub key_file: PathBuf,
    /// The link id written into our signatures (0..255); one per physical link.
    #[serde(default)]
    pub link_id: u8,
    /// Where the signing timestamps' high-water mark is kept across restarts and reboots
    /// (MAVLink 2 signing demands timestamps that only grow; a Jetson without RTC or NTP
    /// starts its wall clock back in the past, and its frames would be dropped as replays).
    /// xnavd starts above the stored mark and keeps it [`mark::LEASE`] ahead of what it has
    /// used. A directory that survives reboots: the unit's `StateDirectory`.
    #[serde(default = "default_timestamp_file")]
    pub timestamp_file: PathBuf,
}

fn default_timestamp_file() -> PathBuf {
    PathBuf::from("/var/lib/xnav/signing-timestamp")
}

impl LinkConfig {
    /// Check every field; errors name the field (`link.address: ...`).
    pub fn validate(&self) -> anyhow::Result<()> {
        self.parsed_address()?;
        for (name, v) in [
            ("system_id", self.system_id),
            ("component_id", self.component_id),
            ("autopilot_system_id", self.autopilot_system_id),
            ("autopilot_component_id", self.autopilot_component_id),
        ] {
            if v == 0 {
                anyhow::bail!("link.{name}: 0 is the broadcast id, use 1..255");
            }
        }
        if !(self.heartbeat_hz.is_finite() && (0.2..=10.0).contains(&self.heartbeat_hz)) {
            anyhow::bail!(
                "link.heartbeat_hz: {} is outside 0.2..10 (MAVLink expects 1)",
                self.heartbeat_hz
            );
        }
        if !(self.reconnect_s.is_finite() && (0.05..=60.0).contains(&self.reconnect_s)) {
            anyhow::bail!("link.reconnect_s: {} is outside 0.05..60", self.reconnect_s);
        }
        if !(20..=5000).contains(&self.command_max_age_ms) {
            anyhow::bail!(
                "link.command_max_age_ms: {} is outside 20..5000",
                self.command_max_age_ms
            );
        }
        if !(5..=1000).contains(&self.serial_backlog_ms) {
            anyhow::bail!(
                "link.serial_backlog_ms: {} is outside 5..1000",
                self.serial_backlog_ms
            );
        }
        if let Some(s) = &self.signing {
            load_key(&s.key_file).context("link.signing.key_file")?;
        }
        Ok(())
    }

    /// The parsed address.
    pub fn parsed_address(&self) -> anyhow::Result<Address> {
        address::parse(&self.address).map_err(|e| anyhow::anyhow!("link.address: {e}"))
    }

    /// The signing key, loaded from the key file, if signing is configured.
    pub fn signing_key(&self) -> anyhow::Result<Option<SigningKey>> {
        match &self.signing {
            None => Ok(None),
            Some(s) => {
                let key = load_key(&s.key_file).context("link.signing.key_file")?;
                Ok(Some(SigningKey::new(key, s.link_id)))
            }
        }
    }

    /// The autopilot's (system id, component id).
    pub fn autopilot(&self) -> (u8, u8) {
        (self.autopilot_system_id, self.autopilot_component_id)
    }
}

/// Read a 32-byte signing key: 32 raw bytes, or 64 hex characters.
///
/// Refused, with the file named: a key file the group or others may read (mode & 0o077):
/// whoever reads the key can sign frames the autopilot obeys, so a leaked key is worse
/// than none; and a key of all zero bytes, which is what an unset or wiped key looks like
/// (and what anyone would try first).
pub fn load_key(path: &Path) -> anyhow::Result<[u8; 32]> {
    #[cfg(unix)]
    {
        use std::os::unix::fs::PermissionsExt;
        let m = std::fs::metadata(path)
            .with_context(|| format!("cannot read key file {}", path.display()))?;
        let mode = m.permissions().mode() & 0o777;
        if mode & 0o077 != 0 {
            anyhow::bail!(
                "key file {}: mode {mode:03o} lets the group or others read the signing key; \
                 chmod 600 it",
                path.display()
            );
        }
    }
    let bytes =
        std::fs::read(path).with_context(|| format!("cannot read key file {}", path.display()))?;
    let key = xnav_proto::mav::parse_key(&bytes)
        .with_context(|| format!("key file {}", path.display()))?;
    if key.iter().all(|&b| b == 0) {
        anyhow::bail!(
            "key file {}: the key is all zero bytes (unset or wiped); make one with \
             head -c 32 /dev/urandom",
            path.display()
        );
    }
    Ok(key)
}

/// Drop the queued frames at the head of `q` that are older than the limit at `now_us`
/// (counted into `commands_expired`, logged at powers of two); how many.
fn expire(
    q: &mut heapless::Deque<(OutFrame, u64), TX_QUEUE_LEN>,
    now_us: u64,
    shared: &Shared,
) -> u64 {
    let mut n = 0;
    while let Some((f, t)) = q.front() {
        let age = now_us.saturating_sub(*t);
        if age <= shared.command_max_age_us {
            break;
        }
        let id = f.msg_id().unwrap_or(u32::MAX);
        q.pop_front();
        n += 1;
        let total = shared.commands_expired.fetch_add(1, Ordering::Relaxed) + 1;
        if total.is_power_of_two() {
            tracing::warn!(
                "{total} queued frames dropped older than link.command_max_age_ms (the last: \
                 message {id}, {} ms old)",
                age / 1000
            );
        }
    }
    n
}

/// `MAV_STATE_ACTIVE`: what our HEARTBEAT says until the loop says otherwise.
const MAV_STATE_ACTIVE: u8 = 4;

/// What the link knows of the autopilot, as plain data (`xnav-logic`, which decides on it).
pub use xnav_logic::vehicle::{
    CommandAck, ExtendedState, HeartbeatInfo, LinkCounters, Rangefinder, RcChannels, StatusText,
    VehicleSnapshot,
};

/// What stamps and sends our frames, shared by the link task and the loop's thread: the
/// one encoder (one sequence, one signing clock), and, while a UDP link is up and knows its
/// peer, that socket. A setpoint then leaves on the thread that made it: no hand-over to the
/// link task, whose wake-up on a busy or sleeping core would be the largest part of the
/// frame-to-setpoint time. Every frame is stamped and sent under this lock, so frames reach
/// the wire in the order they were stamped (a signed link's receiver drops a frame whose
/// timestamp is older than one it has seen).
struct Lane {
    enc: Encoder,
    udp: Option<(std::net::UdpSocket, std::net::SocketAddr)>,
}

/// State shared between the handles and the link task.
struct Shared {
    lane: Mutex<Lane>,
    /// Setpoints the loop's thread wrote itself, and those of them the socket refused
    /// (counted into the snapshot's `tx_frames` and `tx_failed`).
    tx_direct: AtomicU64,
    tx_direct_failed: AtomicU64,
    snapshot: slot::LatestSlot<VehicleSnapshot>,
    /// Queued frames with the [`mono_us`] they were handed over at.
    queue: Mutex<heapless::Deque<(OutFrame, u64), TX_QUEUE_LEN>>,
    wake: tokio::sync::Notify,
    tx_dropped_full: AtomicU64,
    /// A queued frame older than this (µs) when the writer gets to it is dropped.
    command_max_age_us: u64,
    commands_expired: AtomicU64,
    /// Frames the serial writer held back because the backlog was at its bound.
    tx_deferred: AtomicU64,
    closed: std::sync::atomic::AtomicBool,
    closed_wake: tokio::sync::Notify,
    /// The link task's heartbeat: bumped at least every [`io::BEAT_EVERY`] while it serves.
    beats: AtomicU64,
    /// The newest setpoint not yet written and when it was handed over ([`mono_us`]):
    /// latest wins; the writer encodes it as it leaves.
    setpoint: Mutex<Option<(Setpoint, u64)>>,
    /// A setpoint older than this (µs) when the writer gets to it is dropped.
    setpoint_max_age_us: AtomicU64,
    setpoints_superseded: AtomicU64,
    setpoints_expired: AtomicU64,
    /// `MAV_STATE` our HEARTBEAT reports, as the loop last set it.
    system_status: std::sync::atomic::AtomicU8,
}

impl Shared {
    /// Take the setpoint out of the slot (the writer).
    fn take_setpoint(&self) -> Option<(Setpoint, u64)> {
        self.setpoint
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner)
            .take()
    }

    /// Whether a setpoint waits in the slot.
    fn has_setpoint(&self) -> bool {
        self.setpoint
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner)
            .is_some()
    }

    /// The lane, waited for (the link task: it holds it only to stamp and send one frame).
    fn lane(&self) -> std::sync::MutexGuard<'_, Lane> {
        self.lane
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner)
    }
}

/// Ends the link task when the last handle is gone.
struct Guard(Arc<Shared>);

impl Drop for Guard {
    fn drop(&mut self) {
        self.0.closed.store(true, Ordering::SeqCst);
        self.0.closed_wake.notify_one();
    }
}

/// Receiving handle: the newest vehicle state.
#[derive(Clone)]
pub struct LinkRx {
    shared: Arc<Shared>,
    _guard: Arc<Guard>,
}

impl LinkRx {
    /// The link task's heartbeat counter (see [`xnav_logic::ports::FlightLink::io_beats`]).
    pub fn task_beats(&self) -> u64 {
        self.shared.beats.load(Ordering::Relaxed)
    }

    /// The link task's beat counter, read without keeping the link open (the systemd
    /// watchdog feeder's probe; 0 once the link is gone).
    pub fn beat_probe(&self) -> impl Fn() -> u64 + Send + 'static {
        let weak = Arc::downgrade(&self.shared);
        move || {
            weak.upgrade()
                .map_or(0, |s| s.beats.load(Ordering::Relaxed))
        }
    }

    /// A copy of the newest vehicle state. Never blocks on I/O and never allocates.
    pub fn snapshot(&self) -> VehicleSnapshot {
        let mut s = self.shared.snapshot.read();
        s.counters.tx_dropped_full = self.shared.tx_dropped_full.load(Ordering::Relaxed);
        s.counters.setpoints_superseded = self.shared.setpoints_superseded.load(Ordering::Relaxed);
        s.counters.setpoints_expired = self.shared.setpoints_expired.load(Ordering::Relaxed);
        s.counters.commands_expired = self.shared.commands_expired.load(Ordering::Relaxed);
        s.counters.tx_deferred = self.shared.tx_deferred.load(Ordering::Relaxed);
        let direct = self.shared.tx_direct.load(Ordering::Relaxed);
        let failed = self.shared.tx_direct_failed.load(Ordering::Relaxed);
        s.counters.tx_frames += direct - failed;
        s.counters.tx_failed += failed;
        s
    }

    /// Setpoints the loop's thread wrote to a UDP link itself (see
    /// [`LinkTx::send_setpoint`]).
    pub fn setpoints_written_directly(&self) -> u64 {
        self.shared.tx_direct.load(Ordering::Relaxed)
    }
}

/// Sending handle: queue frames for the writer.
#[derive(Clone)]
pub struct LinkTx {
    shared: Arc<Shared>,
    _guard: Arc<Guard>,
    ids: (u8, u8),
    target: (u8, u8),
}

impl LinkTx {
    /// Queue `frame` (a command, a GCS message; setpoints go through
    /// [`LinkTx::send_setpoint`]) for writing, stamped with its hand-over time. Never
    /// blocks: if the queue is full of frames still within `link.command_max_age_ms` (or
    /// momentarily contended) the new frame is refused, counted, and `false` returned;
    /// expired ones at its head are dropped (counted) to make room first.
    ///
    /// The writer re-stamps the frame (sequence number, CRC, signature) before writing.
    pub fn try_send(&self, frame: &OutFrame) -> bool {
        if frame.is_empty() {
            return false;
        }
        // Both sides hold this lock only to copy one frame; spin briefly rather than park.
        for _ in 0..64 {
            if let Ok(mut q) = self.shared.queue.try_lock() {
                let now = mono_us();
                if q.is_full() {
                    expire(&mut q, now, &self.shared);
                }
                let ok = q.push_back((*frame, now)).is_ok();
                drop(q);
                if ok {
                    self.shared.wake.notify_one();
                } else {
                    self.shared.tx_dropped_full.fetch_add(1, Ordering::Relaxed);
                }
                return ok;
            }
            std::hint::spin_loop();
        }
        self.shared.tx_dropped_full.fetch_add(1, Ordering::Relaxed);
        false
    }

    /// Hand over the tick's setpoint; it is encoded, stamped and signed once, by whoever
    /// writes it. Never blocks. On a UDP link whose peer is known it is written here, on
    /// the caller's thread (a non-blocking `send_to`); when the socket would block, the
    /// link task holds the lane or there is no such link, it takes the latest-wins slot,
    /// replacing (and counting) one not yet written. `false` only if the slot stayed
    /// contended (counted as `tx_dropped_full`).
    pub fn send_setpoint(&self, sp: &Setpoint) -> bool {
        if let Some(sent) = self.send_setpoint_directly(sp) {
            return sent;
        }
        let now = mono_us();
        for _ in 0..64 {
            if let Ok(mut slot) = self.shared.setpoint.try_lock() {
                if slot.replace((*sp, now)).is_some() {
                    self.shared
                        .setpoints_superseded
                        .fetch_add(1, Ordering::Relaxed);
                }
                drop(slot);
                self.shared.wake.notify_one();
                return true;
            }
            std::hint::spin_loop();
        }
        self.shared.tx_dropped_full.fetch_add(1, Ordering::Relaxed);
        false
    }

    /// A setpoint encoded and sent straight onto a UDP link from this thread: `None` when
    /// it must take the slot instead (no UDP peer, the lane busy, the socket full).
    fn send_setpoint_directly(&self, sp: &Setpoint) -> Option<bool> {
        for _ in 0..64 {
            if let Ok(mut lane) = self.shared.lane.try_lock() {
                let lane = &mut *lane;
                let (sock, peer) = lane.udp.as_ref()?;
                // Encoded under the lane's lock, so the wire order is the stamp order.
                let mut f = OutFrame::new();
                lane.enc.setpoint(sp, &mut f);
                let ok = match sock.send_to(f.as_bytes(), peer) {
                    Ok(_) => true,
                    Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => return None,
                    // As the writer: UDP is lossy, an error (an ICMP refusal) costs the frame.
                    Err(_) => false,
                };
                // One waiting in the slot is older than this one: never send it after.
                if self.shared.take_setpoint().is_some() {
                    self.shared
                        .setpoints_superseded
                        .fetch_add(1, Ordering::Relaxed);
                }
                self.shared.tx_direct.fetch_add(1, Ordering::Relaxed);
                if !ok {
                    self.shared.tx_direct_failed.fetch_add(1, Ordering::Relaxed);
                }
                return Some(true);
            }
            std::hint::spin_loop();
        }
        None
    }

    /// The `MAV_STATE` our HEARTBEAT reports from now on (one relaxed store).
    pub fn set_system_status(&self, status: u8) {
        self.shared.system_status.store(status, Ordering::Relaxed);
    }

    /// The age limit of a setpoint at send time (µs): the loop's tick period.
    pub fn set_setpoint_max_age_us(&self, us: u64) {
        self.shared.setpoint_max_age_us.store(us, Ordering::Relaxed);
    }

    /// An encoder with our ids addressed to the autopilot, for frames sent through
    /// [`LinkTx::try_send`] (its sequence numbers and any signing are replaced by the
    /// writer's, so it never signs itself).
    pub fn encoder(&self) -> Encoder {
        Encoder::new(self.ids.0, self.ids.1, self.target, None)
    }

    /// The autopilot's (system id, component id).
    pub fn target(&self) -> (u8, u8) {
        self.target
    }
}

/// Start the link task on `rt`. Fails only on a bad configuration (address, key file);
/// an absent device or peer is retried in the background.
pub fn spawn(cfg: &LinkConfig, rt: &tokio::runtime::Handle) -> anyhow::Result<(LinkRx, LinkTx)> {
    cfg.validate()?;
    let address = cfg.parsed_address()?;
    let mut signing = cfg.signing_key()?;
    mono_us();
    let mark_file = cfg.signing.as_ref().map(|s| s.timestamp_file.clone());
    if let (Some(key), Some(file)) = (signing.as_mut(), &mark_file) {
        mark::start_above(key, file);
    }
    let shared = Arc::new(Shared {
        // The one encoder that stamps everything we write: one sequence, one signing clock.
        lane: Mutex::new(Lane {
            enc: Encoder::new(
                cfg.system_id,
                cfg.component_id,
                cfg.autopilot(),
                signing.clone(),
            ),
            udp: None,
        }),
        tx_direct: AtomicU64::new(0),
        tx_direct_failed: AtomicU64::new(0),
        snapshot: slot::LatestSlot::new(VehicleSnapshot::default()),
        queue: Mutex::new(heapless::Deque::new()),
        wake: tokio::sync::Notify::new(),
        tx_dropped_full: AtomicU64::new(0),
        command_max_age_us: u64::from(cfg.command_max_age_ms) * 1000,
        commands_expired: AtomicU64::new(0),
        tx_deferred: AtomicU64::new(0),
        closed: std::sync::atomic::AtomicBool::new(false),
        closed_wake: tokio::sync::Notify::new(),
        beats: AtomicU64::new(0),
        setpoint: Mutex::new(None),
        setpoint_max_age_us: AtomicU64::new(DEFAULT_SETPOINT_MAX_AGE_US),
        setpoints_superseded: AtomicU64::new(0),
        setpoints_expired: AtomicU64::new(0),
        system_status: std::sync::atomic::AtomicU8::new(MAV_STATE_ACTIVE),
    });
    let guard = Arc::new(Guard(shared.clone()));
    if signing.is_none() {
        if matches!(address, Address::Serial { .. }) {
            tracing::warn!(
                "MAVLink signing is OFF (no [link.signing]): any device on this link can send \
                 frames as the autopilot; provision a key on both sides (deploy/README.md)"
            );
        } else {
            // A network link: anyone who can reach the port is heard, and behind a router
            // everything shares one endpoint.
            tracing::error!(
                "MAVLink signing is OFF on a network link ({}): anyone who can reach it can \
                 send frames as the autopilot and take the first pin; fly with \
                 [link.signing] (deploy/README.md: signing on PX4 and ArduPilot)",
                cfg.address
            );
        }
    }
    let task = io::LinkTask::new(cfg, address, signing, mark_file);
    rt.spawn(task.run(shared.clone()));
    Ok((
        LinkRx {
            shared: shared.clone(),
            _guard: guard.clone(),
        },
        LinkTx {
            shared,
            _guard: guard,
            ids: (cfg.system_id, cfg.component_id),
            target: cfg.autopilot(),
        },
    ))
}
