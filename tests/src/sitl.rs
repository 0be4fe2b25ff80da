//! Real autopilot firmware in software for the SITL tests (`tests/tests/sitl.rs`): the
//! ArduCopter SITL binary and PX4's SITL with its built-in SIH physics, started once per
//! test in a directory of their own, and the pieces a flight against them needs:
//!
//! - [`Tap`]: the daemon's link goes through it (TCP to ArduCopter, UDP to PX4); it
//!   forwards every byte both ways and records every frame the daemon sent, with its time,
//!   so a check counts setpoints and mode requests on the wire, not in the daemon's log;
//! - [`Gcs`]: the ground station and the pilot: HEARTBEATs, arming, take-off, mode
//!   switches, RC sticks held centred (ArduCopter), the autopilot's mode timeline;
//! - [`Camera`]: `sim-harness fly` in external-pose mode following the autopilot's pose;
//! - [`Daemon`]: one `xnavd` process, stopped with SIGTERM or killed with SIGKILL.
//!
//! Every time is seconds on one clock ([`now_s`]), so "the first setpoint after the
//! heartbeat showed LOITER" compares like with like. The binaries are found in
//! `XNAV_SITL_DIR` or `<workspace>/../shared/sitl` ([`sitl_dir`]).

use crate::*;
use mavlink::dialects::common::{MavCmd, MavMessage, RC_CHANNELS_OVERRIDE_DATA};
use mavlink::{MavlinkVersion, Message};
use std::io::{Read, Write};
use std::net::{SocketAddr, TcpListener, TcpStream, UdpSocket};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use xnav_proto::mav::{Encoder, OutFrame};

/// Seconds since the first call in this process: the one clock of every SITL record.
pub fn now_s() -> f64 {
    static EPOCH: OnceLock<Instant> = OnceLock::new();
    EPOCH.get_or_init(Instant::now).elapsed().as_secs_f64()
}

/// Where the SITL binaries are: `XNAV_SITL_DIR`, else `<workspace>/../shared/sitl`.
pub fn sitl_dir() -> PathBuf {
    match std::env::var_os("XNAV_SITL_DIR") {
        Some(d) if !d.is_empty() => PathBuf::from(d),
        _ => workspace_root().join("../shared/sitl"),
    }
}

/// The ArduCopter SITL binary and its `copter.parm`, or why not.
pub fn arducopter_files() -> Result<(PathBuf, PathBuf), String> {
    let d = sitl_dir();
    let (bin, parm) = (d.join("arducopter"), d.join("copter.parm"));
    if !bin.is_file() || !parm.is_file() {
        return Err(format!(
            "no ArduCopter SITL: {} or {} is missing (set XNAV_SITL_DIR)",
            bin.display(),
            parm.display()
        ));
    }
    Ok((bin, parm))
}

/// PX4's SITL directory (`bin/px4`, `etc/`), or why not.
pub fn px4_files() -> Result<PathBuf, String> {
    let d = sitl_dir().join("px4");
    if !d.join("bin/px4").is_file() || !d.join("etc/init.d-posix/rcS").is_file() {
        return Err(format!(
            "no PX4 SITL: {} or {} is missing (set XNAV_SITL_DIR)",
            d.join("bin/px4").display(),
            d.join("etc/init.d-posix/rcS").display()
        ));
    }
    Ok(d)
}

/// A child process killed (SIGKILL) and reaped when dropped.
pub struct Proc {
    child: Child,
    name: &'static str,
}

impl Proc {
    fn spawn(name: &'static str, cmd: &mut Command) -> Proc {
        let child = cmd
            .spawn()
            .unwrap_or_else(|e| panic!("sitl: cannot start {name}: {e}"));
        Proc { child, name }
    }

    /// The process id.
    pub fn pid(&self) -> u32 {
        self.child.id()
    }

    /// Exited already?
    pub fn try_wait(&mut self) -> Option<ExitStatus> {
        self.child.try_wait().ok().flatten()
    }

    /// Wait at most `timeout` for it to exit.
    pub fn wait_for(&mut self, timeout: Duration) -> Option<ExitStatus> {
        let t0 = Instant::now();
        loop {
            if let Some(st) = self.try_wait() {
                return Some(st);
            }
            if t0.elapsed() > timeout {
                return None;
            }
            std::thread::sleep(Duration::from_millis(20));
        }
    }

    /// Send `signal` (`TERM`, `KILL`, ...) with kill(1).
    pub fn signal(&self, signal: &str) {
        let st = Command::new("kill")
            .arg(format!("-{signal}"))
            .arg(self.pid().to_string())
            .status()
            .expect("run kill");
        assert!(
            st.success(),
            "kill -{signal} {} ({}) failed",
            self.pid(),
            self.name
        );
    }
}

impl Drop for Proc {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

fn udp_free(port: u16) -> bool {
    UdpSocket::bind(("127.0.0.1", port)).is_ok() && UdpSocket::bind(("0.0.0.0", port)).is_ok()
}

fn tcp_free(port: u16) -> bool {
    TcpListener::bind(("127.0.0.1", port)).is_ok() && TcpListener::bind(("0.0.0.0", port)).is_ok()
}

/// A running ArduCopter SITL (the bare binary, no MAVProxy).
pub struct ArduCopter {
    /// The process.
    pub proc: Proc,
    /// SERIAL0, its TCP server: the daemon's link goes here (through a [`Tap`]).
    pub serial0: SocketAddr,
    /// Its working directory (eeprom.bin, logs/, stdout).
    pub dir: PathBuf,
}

impl ArduCopter {
    /// Start it in a fresh `dir` (instance picked so that no port is taken), with
    /// `copter.parm` and `deploy/sitl-ardupilot.parm`, SERIAL1 sending to `harness_port`
    /// and SERIAL2 to `gcs_port` (both UDP on 127.0.0.1). It waits for a client on SERIAL0
    /// before its clock runs.
    pub fn start(dir: &Path, harness_port: u16, gcs_port: u16) -> ArduCopter {
        let (bin, parm) = arducopter_files().unwrap_or_else(|e| panic!("{e}"));
        let _ = std::fs::remove_dir_all(dir);
        std::fs::create_dir_all(dir).expect("create the ArduCopter dir");
        // -I N adds 10 N to every port: SERIAL0 5760, the physics 9002/9003, RC in 5501.
        let instance = (20..90u16)
            .find(|i| {
                tcp_free(5760 + 10 * i)
                    && [5501, 9002, 9003, 9005]
                        .iter()
                        .all(|p| udp_free(p + 10 * i))
            })
            .expect("a free ArduCopter SITL instance");
        let defaults = format!(
            "{},{}",
            parm.display(),
            workspace_root()
                .join("deploy/sitl-ardupilot.parm")
                .display()
        );
        let out = std::fs::File::create(dir.join("arducopter.out")).expect("stdout file");
        let proc = Proc::spawn(
            "arducopter",
            Command::new(&bin)
                .args(["--model", "+", "--home", "-35.363261,149.165230,584,0"])
                .args(["-I", &instance.to_string(), "--defaults", &defaults])
                .args(["--serial1", &format!("udpclient:127.0.0.1:{harness_port}")])
                .args(["--serial2", &format!("udpclient:127.0.0.1:{gcs_port}")])
                .current_dir(dir)
                .stdin(Stdio::null())
                .stdout(out.try_clone().expect("dup"))
                .stderr(out),
        );
        let serial0: SocketAddr = format!("127.0.0.1:{}", 5760 + 10 * instance)
            .parse()
            .expect("addr");
        // Its TCP server is up within a second.
        let t0 = Instant::now();
        while !std::fs::read_to_string(dir.join("arducopter.out"))
            .unwrap_or_default()
            .contains("Waiting for connection")
        {
            assert!(
                t0.elapsed() < Duration::from_secs(10),
                "ArduCopter SITL did not open SERIAL0 within 10 s: {}",
                dir.join("arducopter.out").display()
            );
            std::thread::sleep(Duration::from_millis(50));
        }
        eprintln!("sitl: ArduCopter SITL instance {instance}, SERIAL0 on {serial0}");
        ArduCopter {
            proc,
            serial0,
            dir: dir.to_path_buf(),
        }
    }
}

/// A running PX4 SITL with SIH (PX4's built-in physics; no Gazebo).
pub struct Px4 {
    /// The px4 server process.
    pub proc: Proc,
    /// The instance (every PX4 port is its base + instance).
    pub instance: u16,
    /// Its working directory.
    pub dir: PathBuf,
    bin: PathBuf,
}

impl Px4 {
    /// The port PX4's offboard link sends to (xnavd's `udpin:0.0.0.0:14540` at instance 0).
    pub fn offboard_remote_port(&self) -> u16 {
        14540 + self.instance
    }

    /// Its MAVLink system id (PX4's SITL start-up sets MAV_SYS_ID to instance + 1).
    pub fn system_id(&self) -> u8 {
        self.instance as u8 + 1
    }

    /// PX4's own end of the offboard link.
    pub fn offboard_local(&self) -> SocketAddr {
        SocketAddr::from(([127, 0, 0, 1], 14580 + self.instance))
    }

    /// PX4's end of the ground-station link (it answers whoever sends to it).
    pub fn gcs_local(&self) -> SocketAddr {
        SocketAddr::from(([127, 0, 0, 1], 18570 + self.instance))
    }

    /// Start PX4 SIH (airframe 10040, quadrotor) in a fresh `dir` on a free instance,
    /// then start the extra MAVLink instance for the harness, as the deploy README has it:
    /// `mavlink start -u <local> -o <harness_port> -m onboard -r 400000`.
    pub fn start(dir: &Path, harness_port: u16) -> Px4 {
        let root = px4_files().unwrap_or_else(|e| panic!("{e}"));
        let _ = std::fs::remove_dir_all(dir);
        let bin = dir.join("bin");
        std::fs::create_dir_all(&bin).expect("create the PX4 dir");
        link_px4_bin(&root.join("bin"), &bin);
        let rootfs = dir.join("rootfs");
        std::fs::create_dir_all(&rootfs).expect("rootfs");
        let instance = (1..10u16)
            .find(|i| {
                [
                    14540, 14580, 18570, 19450, 14280, 13030, 14030, 13280, 19410,
                ]
                .iter()
                .all(|p| udp_free(p + i))
            })
            .expect("a free PX4 instance");
        let out = std::fs::File::create(dir.join("px4.out")).expect("stdout file");
        let proc = Proc::spawn(
            "px4",
            Command::new(bin.join("px4"))
                .args(["-d", "-i", &instance.to_string(), "-w"])
                .arg(&rootfs)
                .arg(root.join("etc"))
                .env("PX4_SYS_AUTOSTART", "10040")
                .env("PX4_SIMULATOR", "sihsim")
                .env("PX4_SIM_MODEL", "sihsim_quadx")
                .env("HEADLESS", "1")
                .current_dir(dir)
                .stdin(Stdio::null())
                .stdout(out.try_clone().expect("dup"))
                .stderr(out),
        );
        let mut px4 = Px4 {
            proc,
            instance,
            dir: dir.to_path_buf(),
            bin,
        };
        let t0 = Instant::now();
        loop {
            let out = std::fs::read_to_string(dir.join("px4.out")).unwrap_or_default();
            if out.contains("Startup script returned successfully") {
                break;
            }
            assert!(
                px4.proc.try_wait().is_none() && t0.elapsed() < Duration::from_secs(20),
                "PX4 SITL did not start: {}",
                dir.join("px4.out").display()
            );
            std::thread::sleep(Duration::from_millis(100));
        }
        let local = (13600..14000u16)
            .find(|p| udp_free(*p))
            .expect("a free UDP port for PX4's extra MAVLink instance");
        px4.shell(&[
            "mavlink",
            "start",
            "-u",
            &local.to_string(),
            "-o",
            &harness_port.to_string(),
            "-m",
            "onboard",
            "-r",
            "400000",
        ]);
        eprintln!(
            "sitl: PX4 SITL instance {instance}; offboard link {} -> {}, harness telemetry -> {harness_port}",
            px4.offboard_local(),
            px4.offboard_remote_port()
        );
        px4
    }

    /// Run one PX4 shell command (`px4-<cmd> --instance N args...`, the pxh command).
    pub fn shell(&mut self, args: &[&str]) -> String {
        let out = Command::new(self.bin.join(format!("px4-{}", args[0])))
            .arg("--instance")
            .arg(self.instance.to_string())
            .args(&args[1..])
            .current_dir(&self.dir)
            .output()
            .expect("run a px4 client command");
        let text = String::from_utf8_lossy(&out.stdout).into_owned()
            + &String::from_utf8_lossy(&out.stderr);
        assert!(out.status.success(), "px4 {args:?} failed: {text}");
        text
    }
}

/// PX4's `bin/` holds `px4` and one `px4-<module>` alias per module, which are symlinks
/// to `px4` in a build tree (a copy may have turned them into 3-byte files saying "px4"):
/// make a `bin/` of real symlinks in `to`.
fn link_px4_bin(from: &Path, to: &Path) {
    for e in std::fs::read_dir(from).expect("read PX4 bin").flatten() {
        let name = e.file_name();
        let dst = to.join(&name);
        let src = e.path();
        let is_alias = name.to_string_lossy().starts_with("px4-")
            && (std::fs::read_link(&src).is_ok() || std::fs::read(&src).is_ok_and(|b| b == b"px4"));
        let r = if is_alias {
            std::os::unix::fs::symlink("px4", &dst)
        } else {
            std::os::unix::fs::symlink(std::fs::canonicalize(&src).expect("canonical"), &dst)
        };
        r.unwrap_or_else(|e| panic!("symlink {}: {e}", dst.display()));
    }
}

/// One frame the daemon sent, as it crossed the tap.
#[derive(Clone, Debug)]
pub struct Sent {
    /// When ([`now_s`]).
    pub t: f64,
    /// The message.
    pub msg: MavMessage,
}

impl Sent {
    /// A SET_POSITION_TARGET_LOCAL_NED.
    pub fn is_setpoint(&self) -> bool {
        matches!(self.msg, MavMessage::SET_POSITION_TARGET_LOCAL_NED(_))
    }

    /// A mode request (COMMAND_LONG DO_SET_MODE or SET_MODE): (main / custom mode, sub mode).
    #[allow(deprecated)]
    pub fn mode_request(&self) -> Option<(u32, u32)> {
        match &self.msg {
            MavMessage::COMMAND_LONG(c) if c.command == MavCmd::MAV_CMD_DO_SET_MODE => {
                Some((c.param2 as u32, c.param3 as u32))
            }
            MavMessage::SET_MODE(m) => Some((m.custom_mode, 0)),
            _ => None,
        }
    }

    /// The text of a STATUSTEXT.
    pub fn statustext(&self) -> Option<String> {
        match &self.msg {
            MavMessage::STATUSTEXT(s) => Some(c_str(&s.text[..])),
            _ => None,
        }
    }
}

fn c_str(b: &[u8]) -> String {
    let n = b.iter().position(|&c| c == 0).unwrap_or(b.len());
    String::from_utf8_lossy(&b[..n]).into_owned()
}

/// Frames from a byte stream or a datagram: complete MAVLink 2 frames whose CRC checks
/// are decoded; a frame of a message the common dialect does not know is skipped whole
/// (the tap and the ground station read clean loopback links).
#[derive(Default)]
struct Frames {
    buf: Vec<u8>,
}

impl Frames {
    fn push(&mut self, data: &[u8], out: &mut impl FnMut(u8, u8, MavMessage)) {
        self.buf.extend_from_slice(data);
        let mut i = 0;
        while i < self.buf.len() {
            let b = &self.buf[i..];
            if b[0] != 0xFD {
                i += 1;
                continue;
            }
            if b.len() < 10 {
                break;
            }
            let len = b[1] as usize;
            let total = 12 + len + if b[2] & 1 != 0 { 13 } else { 0 };
            if b.len() < total {
                break;
            }
            let id = u32::from_le_bytes([b[7], b[8], b[9], 0]);
            let crc = u16::from_le_bytes([b[10 + len], b[11 + len]]);
            let known = MavMessage::default_message_from_id(id).is_some();
            if known && mavlink::calculate_crc(&b[1..10 + len], MavMessage::extra_crc(id)) == crc {
                if let Ok(m) = MavMessage::parse(MavlinkVersion::V2, id, &b[10..10 + len]) {
                    out(b[5], b[6], m);
                }
                i += total;
            } else if !known {
                i += total;
            } else {
                i += 1;
            }
        }
        self.buf.drain(..i);
    }

    fn datagram(&mut self, data: &[u8], out: &mut impl FnMut(u8, u8, MavMessage)) {
        self.buf.clear();
        self.push(data, out);
        self.buf.clear();
    }
}

/// Between the daemon and the autopilot: forwards every byte both ways and records
/// every frame the daemon sent.
pub struct Tap {
    /// The daemon's `[link] address` that reaches this tap.
    pub daemon_address: String,
    sent: Arc<Mutex<Vec<Sent>>>,
    heard: Arc<Mutex<Vec<Sent>>>,
    connections: Arc<Mutex<u32>>,
    stop: Arc<AtomicBool>,
}

impl Drop for Tap {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
    }
}

impl Tap {
    /// A TCP tap in front of `upstream` (ArduCopter's SERIAL0): each daemon connection gets
    /// its own upstream connection, closed when the daemon's closes (the SITL then takes
    /// the next client), as if the daemon were connected directly.
    pub fn tcp(upstream: SocketAddr) -> Tap {
        let listener = TcpListener::bind("127.0.0.1:0").expect("bind the tap");
        let port = listener.local_addr().expect("addr").port();
        listener.set_nonblocking(true).expect("nonblocking");
        let tap = Tap {
            daemon_address: format!("tcpout:127.0.0.1:{port}"),
            sent: Arc::default(),
            heard: Arc::default(),
            connections: Arc::default(),
            stop: Arc::default(),
        };
        let (sent, heard, conns, stop) = (
            tap.sent.clone(),
            tap.heard.clone(),
            tap.connections.clone(),
            tap.stop.clone(),
        );
        std::thread::spawn(move || {
            while !stop.load(Ordering::Relaxed) {
                let Ok((down, _)) = listener.accept() else {
                    std::thread::sleep(Duration::from_millis(20));
                    continue;
                };
                down.set_nonblocking(false).expect("blocking");
                let up = (0..100)
                    .find_map(|_| {
                        TcpStream::connect(upstream)
                            .map_err(|_| std::thread::sleep(Duration::from_millis(50)))
                            .ok()
                    })
                    .expect("the tap cannot reach the SITL's SERIAL0");
                *conns.lock().unwrap() += 1;
                let _ = down.set_nodelay(true);
                let _ = up.set_nodelay(true);
                let (mut d2, mut u2) = (down.try_clone().unwrap(), up.try_clone().unwrap());
                let (stop2, heard) = (stop.clone(), heard.clone());
                std::thread::spawn(move || {
                    let mut buf = [0u8; 4096];
                    let mut frames = Frames::default();
                    loop {
                        match u2.read(&mut buf) {
                            Ok(0) | Err(_) => break,
                            Ok(n) => {
                                let t = now_s();
                                let mut h = heard.lock().unwrap();
                                frames.push(&buf[..n], &mut |_, comp, msg| {
                                    if comp == 1 {
                                        h.push(Sent { t, msg })
                                    }
                                });
                                drop(h);
                                if d2.write_all(&buf[..n]).is_err() {
                                    break;
                                }
                            }
                        }
                        if stop2.load(Ordering::Relaxed) {
                            break;
                        }
                    }
                    let _ = d2.shutdown(std::net::Shutdown::Both);
                    let _ = u2.shutdown(std::net::Shutdown::Both);
                });
                let (sent, stop) = (sent.clone(), stop.clone());
                let (mut down, mut up) = (down, up);
                std::thread::spawn(move || {
                    let mut frames = Frames::default();
                    let mut buf = [0u8; 4096];
                    loop {
                        match down.read(&mut buf) {
                            Ok(0) | Err(_) => break,
                            Ok(n) => {
                                let t = now_s();
                                let mut s = sent.lock().unwrap();
                                frames.push(&buf[..n], &mut |_, _, msg| s.push(Sent { t, msg }));
                                drop(s);
                                if up.write_all(&buf[..n]).is_err() {
                                    break;
                                }
                            }
                        }
                        if stop.load(Ordering::Relaxed) {
                            break;
                        }
                    }
                    let _ = down.shutdown(std::net::Shutdown::Both);
                    let _ = up.shutdown(std::net::Shutdown::Both);
                });
            }
        });
        tap
    }

    /// A UDP tap for PX4's offboard link: it takes PX4's datagrams on `listen_port` (the
    /// port PX4 sends to) and hands them to the daemon (`udpout:` to this tap), and sends
    /// the daemon's datagrams on to `autopilot` from `listen_port`.
    pub fn udp(listen_port: u16, autopilot: SocketAddr) -> Tap {
        let ap_side = UdpSocket::bind(("127.0.0.1", listen_port)).expect("bind the tap");
        let daemon_side = UdpSocket::bind("127.0.0.1:0").expect("bind the tap");
        let port = daemon_side.local_addr().expect("addr").port();
        for s in [&ap_side, &daemon_side] {
            s.set_read_timeout(Some(Duration::from_millis(100)))
                .expect("timeout");
        }
        let tap = Tap {
            daemon_address: format!("udpout:127.0.0.1:{port}"),
            sent: Arc::default(),
            heard: Arc::default(),
            connections: Arc::default(),
            stop: Arc::default(),
        };
        let daemon: Arc<Mutex<Option<SocketAddr>>> = Arc::default();
        {
            let (ap_side, daemon_side) = (
                ap_side.try_clone().unwrap(),
                daemon_side.try_clone().unwrap(),
            );
            let (daemon, stop, heard) = (daemon.clone(), tap.stop.clone(), tap.heard.clone());
            std::thread::spawn(move || {
                let mut buf = [0u8; 65536];
                let mut frames = Frames::default();
                while !stop.load(Ordering::Relaxed) {
                    if let Ok((n, _)) = ap_side.recv_from(&mut buf) {
                        let t = now_s();
                        let mut h = heard.lock().unwrap();
                        frames.datagram(&buf[..n], &mut |_, comp, msg| {
                            if comp == 1 {
                                h.push(Sent { t, msg })
                            }
                        });
                        drop(h);
                        if let Some(d) = *daemon.lock().unwrap() {
                            let _ = daemon_side.send_to(&buf[..n], d);
                        }
                    }
                }
            });
        }
        let (sent, conns, stop) = (tap.sent.clone(), tap.connections.clone(), tap.stop.clone());
        std::thread::spawn(move || {
            let mut buf = [0u8; 65536];
            let mut frames = Frames::default();
            while !stop.load(Ordering::Relaxed) {
                let Ok((n, from)) = daemon_side.recv_from(&mut buf) else {
                    continue;
                };
                let t = now_s();
                {
                    let mut d = daemon.lock().unwrap();
                    if *d != Some(from) {
                        *conns.lock().unwrap() += 1;
                        *d = Some(from);
                    }
                }
                let mut s = sent.lock().unwrap();
                frames.datagram(&buf[..n], &mut |_, _, msg| s.push(Sent { t, msg }));
                drop(s);
                let _ = ap_side.send_to(&buf[..n], autopilot);
            }
        });
        tap
    }

    /// Every frame the daemon sent in `[from, to)`.
    pub fn sent_between(&self, from: f64, to: f64) -> Vec<Sent> {
        let s = self.sent.lock().unwrap();
        s.iter()
            .filter(|x| x.t >= from && x.t < to)
            .cloned()
            .collect()
    }

    /// Setpoints the daemon sent in `[from, to)`.
    pub fn setpoints_between(&self, from: f64, to: f64) -> Vec<Sent> {
        let mut v = self.sent_between(from, to);
        v.retain(Sent::is_setpoint);
        v
    }

    /// Mode requests the daemon sent in `[from, to)`.
    pub fn mode_requests_between(&self, from: f64, to: f64) -> Vec<Sent> {
        let mut v = self.sent_between(from, to);
        v.retain(|s| s.mode_request().is_some());
        v
    }

    /// Every frame the autopilot (system 1, component 1) sent the daemon in `[from, to)`.
    pub fn heard_between(&self, from: f64, to: f64) -> Vec<Sent> {
        let s = self.heard.lock().unwrap();
        s.iter()
            .filter(|x| x.t >= from && x.t < to)
            .cloned()
            .collect()
    }

    /// Daemon connections (TCP) or daemon endpoints (UDP) seen.
    pub fn connections(&self) -> u32 {
        *self.connections.lock().unwrap()
    }
}

/// What the ground station heard from the autopilot.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Heard {
    /// When ([`now_s`]).
    pub t: f64,
    /// HEARTBEAT `base_mode`.
    pub base_mode: u8,
    /// HEARTBEAT `custom_mode`.
    pub custom_mode: u32,
}

impl Heard {
    /// Armed (`MAV_MODE_FLAG_SAFETY_ARMED`).
    pub fn armed(&self) -> bool {
        self.base_mode & 0x80 != 0
    }
}

#[derive(Default)]
struct GcsLog {
    heartbeats: Vec<Heard>,
    acks: Vec<(f64, MavCmd, u8)>,
    texts: Vec<(f64, String)>,
    local: Option<(f64, [f32; 3])>,
}

/// The ground station (and the pilot's sticks) on the autopilot's GCS link.
pub struct Gcs {
    sock: UdpSocket,
    peer: Arc<Mutex<Option<SocketAddr>>>,
    enc: Mutex<Encoder>,
    log: Arc<Mutex<GcsLog>>,
    rc_throttle: Arc<std::sync::atomic::AtomicU16>,
    manual: Arc<AtomicBool>,
    stop: Arc<AtomicBool>,
    autopilot: u8,
}

impl Drop for Gcs {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
    }
}

impl Gcs {
    /// Listen on `port` (the autopilot sends to it, e.g. ArduCopter's `--serial2
    /// udpclient:`) or, with `peer`, send to the autopilot's GCS port first (PX4 answers
    /// whoever sends to it). Sends a GCS HEARTBEAT at 1 Hz, and with
    /// [`Gcs::hold_sticks_centred`] RC_CHANNELS_OVERRIDE at 10 Hz.
    pub fn start(port: u16, peer: Option<SocketAddr>, autopilot: u8) -> Gcs {
        let sock = UdpSocket::bind(("127.0.0.1", port)).expect("bind the GCS socket");
        sock.set_read_timeout(Some(Duration::from_millis(50)))
            .expect("timeout");
        let g = Gcs {
            sock,
            peer: Arc::new(Mutex::new(peer)),
            enc: Mutex::new(Encoder::new(255, 190, (autopilot, 1), None)),
            log: Arc::default(),
            rc_throttle: Arc::default(),
            manual: Arc::default(),
            stop: Arc::default(),
            autopilot,
        };
        let (sock, peer, log, stop) = (
            g.sock.try_clone().unwrap(),
            g.peer.clone(),
            g.log.clone(),
            g.stop.clone(),
        );
        std::thread::spawn(move || {
            let mut buf = [0u8; 65536];
            let mut frames = Frames::default();
            while !stop.load(Ordering::Relaxed) {
                let Ok((n, from)) = sock.recv_from(&mut buf) else {
                    continue;
                };
                let t = now_s();
                let mut learned = false;
                let mut l = log.lock().unwrap();
                frames.datagram(&buf[..n], &mut |sys, comp, msg| {
                    if sys != autopilot || comp != 1 {
                        return;
                    }
                    learned = true;
                    match msg {
                        MavMessage::HEARTBEAT(h) => l.heartbeats.push(Heard {
                            t,
                            base_mode: h.base_mode.bits(),
                            custom_mode: h.custom_mode,
                        }),
                        MavMessage::COMMAND_ACK(a) => l.acks.push((t, a.command, a.result as u8)),
                        MavMessage::STATUSTEXT(s) => l.texts.push((t, c_str(&s.text[..]))),
                        MavMessage::LOCAL_POSITION_NED(p) => l.local = Some((t, [p.x, p.y, p.z])),
                        _ => {}
                    }
                });
                drop(l);
                if learned {
                    let mut p = peer.lock().unwrap();
                    if p.is_none() {
                        *p = Some(from);
                    }
                }
            }
        });
        let me = Gcs {
            sock: g.sock.try_clone().unwrap(),
            peer: g.peer.clone(),
            enc: Mutex::new(Encoder::new(255, 190, (autopilot, 1), None)),
            log: g.log.clone(),
            rc_throttle: g.rc_throttle.clone(),
            manual: g.manual.clone(),
            stop: g.stop.clone(),
            autopilot,
        };
        std::thread::spawn(move || {
            let mut i = 0u32;
            while !me.stop.load(Ordering::Relaxed) {
                if i % 10 == 0 {
                    me.send(&MavMessage::HEARTBEAT(
                        mavlink::dialects::common::HEARTBEAT_DATA {
                            custom_mode: 0,
                            mavtype: mavlink::dialects::common::MavType::MAV_TYPE_GCS,
                            autopilot:
                                mavlink::dialects::common::MavAutopilot::MAV_AUTOPILOT_INVALID,
                            base_mode: mavlink::dialects::common::MavModeFlag::empty(),
                            system_status: mavlink::dialects::common::MavState::MAV_STATE_ACTIVE,
                            mavlink_version: 3,
                        },
                    ));
                }
                let throttle = me.rc_throttle.load(Ordering::Relaxed);
                if throttle > 0 {
                    me.send(&MavMessage::RC_CHANNELS_OVERRIDE(
                        RC_CHANNELS_OVERRIDE_DATA {
                            chan1_raw: 1500,
                            chan2_raw: 1500,
                            chan3_raw: throttle,
                            chan4_raw: 1500,
                            target_system: me.autopilot,
                            target_component: 1,
                            ..Default::default()
                        },
                    ));
                }
                if me.manual.load(Ordering::Relaxed) {
                    me.send(&MavMessage::MANUAL_CONTROL(
                        mavlink::dialects::common::MANUAL_CONTROL_DATA {
                            x: 0,
                            y: 0,
                            z: 500,
                            r: 0,
                            buttons: 0,
                            target: me.autopilot,
                            ..Default::default()
                        },
                    ));
                }
                i += 1;
                std::thread::sleep(Duration::from_millis(100));
            }
        });
        g
    }

    /// The pilot's radio as RC_CHANNELS_OVERRIDE at 10 Hz: roll, pitch and yaw centred
    /// (1500), the throttle at `throttle` us: low (1000) on the ground (ArduCopter refuses
    /// to arm with it higher), centred in the air (with no RC at all, ArduCopter's LOITER
    /// reads zero throttle and drops the copter).
    pub fn hold_sticks(&self, throttle: u16) {
        self.rc_throttle.store(throttle, Ordering::Relaxed);
    }

    /// Send the sticks centred as MANUAL_CONTROL at 10 Hz (PX4 takes it as the pilot's
    /// radio: POSCTL needs one).
    pub fn hold_manual_control(&self) {
        self.manual.store(true, Ordering::Relaxed);
    }

    fn send(&self, msg: &MavMessage) {
        let Some(peer) = *self.peer.lock().unwrap() else {
            return;
        };
        let mut out = OutFrame::default();
        self.enc.lock().unwrap().encode_message(msg, &mut out);
        let _ = self.sock.send_to(out.as_bytes(), peer);
    }

    /// Send COMMAND_LONG `cmd` until the autopilot acknowledges it (at most `timeout`);
    /// the ACK's result (`MAV_RESULT`), or None.
    pub fn command(&self, cmd: MavCmd, params: [f32; 7], timeout: Duration) -> Option<u8> {
        let t0 = now_s();
        let deadline = Instant::now() + timeout;
        while Instant::now() < deadline {
            let mut out = OutFrame::default();
            self.enc
                .lock()
                .unwrap()
                .command_long(cmd, params, 0, &mut out);
            if let Some(peer) = *self.peer.lock().unwrap() {
                let _ = self.sock.send_to(out.as_bytes(), peer);
            }
            let wait = Instant::now() + Duration::from_millis(500);
            while Instant::now() < wait {
                if let Some(r) = self
                    .log
                    .lock()
                    .unwrap()
                    .acks
                    .iter()
                    .find(|(t, c, _)| *t >= t0 && *c == cmd)
                {
                    return Some(r.2);
                }
                std::thread::sleep(Duration::from_millis(20));
            }
        }
        None
    }

    /// Send COMMAND_LONG `cmd` until it is accepted (`MAV_RESULT_ACCEPTED`), retrying
    /// refusals, for at most `timeout`; the last result.
    pub fn command_accepted(&self, cmd: MavCmd, params: [f32; 7], timeout: Duration) -> Option<u8> {
        let deadline = Instant::now() + timeout;
        let mut last = None;
        while Instant::now() < deadline {
            last = self.command(cmd, params, Duration::from_secs(2));
            if last == Some(0) {
                break;
            }
            std::thread::sleep(Duration::from_millis(500));
        }
        last
    }

    /// PARAM_SET a float parameter.
    pub fn param_set(&self, name: &str, value: f32) {
        let mut id = [0u8; 16];
        id[..name.len()].copy_from_slice(name.as_bytes());
        self.send(&MavMessage::PARAM_SET(
            mavlink::dialects::common::PARAM_SET_DATA {
                param_value: value,
                target_system: self.autopilot,
                target_component: 1,
                param_id: id.into(),
                param_type: mavlink::dialects::common::MavParamType::MAV_PARAM_TYPE_REAL32,
            },
        ));
    }

    /// Every HEARTBEAT heard, in order.
    pub fn heartbeats(&self) -> Vec<Heard> {
        self.log.lock().unwrap().heartbeats.clone()
    }

    /// The newest HEARTBEAT.
    pub fn last(&self) -> Option<Heard> {
        self.log.lock().unwrap().heartbeats.last().copied()
    }

    /// The first HEARTBEAT at or after `from` that satisfies `pred`, waiting at most
    /// `timeout` for it.
    pub fn wait_heartbeat(
        &self,
        from: f64,
        timeout: Duration,
        pred: impl Fn(&Heard) -> bool,
    ) -> Option<Heard> {
        let deadline = Instant::now() + timeout;
        loop {
            if let Some(h) = self
                .log
                .lock()
                .unwrap()
                .heartbeats
                .iter()
                .find(|h| h.t >= from && pred(h))
            {
                return Some(*h);
            }
            if Instant::now() > deadline {
                return None;
            }
            std::thread::sleep(Duration::from_millis(20));
        }
    }

    /// The autopilot's newest LOCAL_POSITION_NED position.
    pub fn local_ned(&self) -> Option<[f32; 3]> {
        self.log.lock().unwrap().local.map(|l| l.1)
    }

    /// The STATUSTEXTs the autopilot sent since `from`, each with when it was heard.
    pub fn texts_timed_since(&self, from: f64) -> Vec<(f64, String)> {
        let l = self.log.lock().unwrap();
        l.texts
            .iter()
            .filter(|(t, _)| *t >= from)
            .cloned()
            .collect()
    }

    /// The STATUSTEXTs the autopilot sent since `from`.
    pub fn texts_since(&self, from: f64) -> Vec<String> {
        let l = self.log.lock().unwrap();
        l.texts
            .iter()
            .filter(|(t, _)| *t >= from)
            .map(|(_, s)| s.clone())
            .collect()
    }
}

/// `sim-harness fly` in external-pose mode: the depth camera following the autopilot.
pub struct Camera {
    proc: Proc,
    dir: PathBuf,
}

/// One external-pose episode's files, read back.
pub struct CameraRun {
    /// The summary line (`fly`'s JSON).
    pub summary: serde_json::Value,
    /// `episode-0.json`: pose updates, parser counters, take-over time.
    pub episode: serde_json::Value,
    /// Its stderr.
    pub stderr: String,
}

impl CameraRun {
    /// The episode's outcome: `success`, `crash`, `out_of_area` or `timeout` (the
    /// summary's count that is not zero).
    pub fn outcome(&self) -> String {
        ["success", "crash", "out_of_area", "timeout"]
            .into_iter()
            .find(|k| self.summary[*k].as_u64().is_some_and(|n| n > 0))
            .unwrap_or("none")
            .to_string()
    }
}

impl Camera {
    /// The fly config of an external-pose episode: `world` (TOML lines of `[world]`),
    /// `seed`, telemetry on `telemetry_port`, depth to `depth_port`.
    pub fn config(
        seed: u64,
        world: &str,
        telemetry_port: u16,
        depth_port: u16,
        duration_s: f64,
        stop_on_outcome: bool,
        run_dir: &Path,
    ) -> String {
        format!(
            "episodes = 1\nseed = {seed}\nduration_s = {duration_s}\nstop_on_outcome = {stop_on_outcome}\n\
             run_dir = \"{}\"\n\n[world]\n{world}\n\n[link]\ndepth = \"127.0.0.1:{depth_port}\"\n\n\
             [external]\nlink = \"udpin:127.0.0.1:{telemetry_port}\"\norigin_ned = [0.0, 0.0, 0.0]\n\
             autopilot_system_id = 0\n\n[xnavd]\nmode = \"none\"\n",
            run_dir.display()
        )
    }

    /// `sim-harness fly --config <cfg> --print-goal`: the goal frames as JSON.
    pub fn print_goal(cfg: &Path) -> serde_json::Value {
        let out = Command::new(harness_bin())
            .args(["fly", "--print-goal", "--config"])
            .arg(cfg)
            .output()
            .expect("run sim-harness fly --print-goal");
        assert!(
            out.status.success(),
            "--print-goal: {}",
            String::from_utf8_lossy(&out.stderr)
        );
        serde_json::from_slice(&out.stdout).expect("print-goal JSON")
    }

    /// Start `sim-harness fly --config <cfg>` (its files under `dir`).
    pub fn start(cfg: &Path, dir: &Path) -> Camera {
        let proc = Proc::spawn(
            "sim-harness",
            Command::new(harness_bin())
                .args(["fly", "--config"])
                .arg(cfg)
                .stdin(Stdio::null())
                .stdout(std::fs::File::create(dir.join("summary.json")).expect("summary"))
                .stderr(std::fs::File::create(dir.join("harness.err")).expect("stderr")),
        );
        Camera {
            proc,
            dir: dir.to_path_buf(),
        }
    }

    /// Exited (the episode ended)?
    pub fn done(&mut self) -> bool {
        self.proc.try_wait().is_some()
    }

    /// Wait at most `timeout` for the episode to end; its files.
    pub fn finish(mut self, timeout: Duration) -> CameraRun {
        let st = self.proc.wait_for(timeout);
        let stderr = std::fs::read_to_string(self.dir.join("harness.err")).unwrap_or_default();
        assert!(
            st.is_some_and(|s| s.success()),
            "sim-harness fly did not end cleanly within {timeout:?} ({st:?}): {stderr}"
        );
        let summary = std::fs::read_to_string(self.dir.join("summary.json")).expect("summary");
        let summary: serde_json::Value =
            serde_json::from_str(summary.lines().last().expect("a summary line"))
                .expect("summary JSON");
        let episode = std::fs::read_to_string(self.dir.join("harness/episode-0.json"))
            .ok()
            .and_then(|s| serde_json::from_str(&s).ok())
            .unwrap_or_default();
        CameraRun {
            summary,
            episode,
            stderr,
        }
    }
}

/// One `xnavd` process.
pub struct Daemon {
    /// The process.
    pub proc: Proc,
    /// When it was started ([`now_s`]).
    pub started: f64,
    /// Its stderr file.
    pub log: PathBuf,
}

impl Daemon {
    /// `xnavd --config <cfg>`, stderr to `log` (appended).
    pub fn start(cfg: &Path, log: &Path) -> Daemon {
        let err = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(log)
            .expect("daemon log");
        let started = now_s();
        let proc = Proc::spawn(
            "xnavd",
            Command::new(xnavd_bin())
                .arg("--config")
                .arg(cfg)
                .stdin(Stdio::null())
                .stdout(Stdio::null())
                .stderr(err),
        );
        Daemon {
            proc,
            started,
            log: log.to_path_buf(),
        }
    }

    /// SIGTERM, then wait at most `timeout`: its exit status (None: still running, killed).
    pub fn terminate(mut self, timeout: Duration) -> Option<ExitStatus> {
        self.proc.signal("TERM");
        self.proc.wait_for(timeout)
    }

    /// SIGKILL (a crash, a watchdog kill).
    pub fn kill(mut self) {
        self.proc.signal("KILL");
        let _ = self.proc.wait_for(Duration::from_secs(5));
    }

    /// Its stderr so far.
    pub fn stderr(&self) -> String {
        std::fs::read_to_string(&self.log).unwrap_or_default()
    }
}

/// The shipped SITL config `deploy/xnavd-sitl-<ap>.toml` made ready for a test flight:
/// the model absolute, the link through `link_address`, the camera on `depth_port`, the
/// goal in local NED, its own recorder and state directories under `dir`.
pub fn daemon_config(
    ap: &str,
    dir: &Path,
    link_address: &str,
    autopilot_system_id: u8,
    depth_port: u16,
    goal_ned: [f64; 3],
    model: &Path,
) -> PathBuf {
    let base = workspace_root().join(format!("deploy/xnavd-sitl-{ap}.toml"));
    let text = std::fs::read_to_string(&base).expect("the shipped SITL config");
    let mut t: toml::Table = text.parse().expect("SITL config TOML");
    t.insert("model".into(), model.display().to_string().into());
    let table = |t: &mut toml::Table, k: &str| -> toml::Table {
        t.get(k)
            .and_then(|v| v.as_table())
            .cloned()
            .unwrap_or_default()
    };
    let mut link = table(&mut t, "link");
    link.insert("address".into(), link_address.into());
    link.insert(
        "autopilot_system_id".into(),
        i64::from(autopilot_system_id).into(),
    );
    t.insert("link".into(), link.into());
    let mut depth = table(&mut t, "depth");
    let mut sim = toml::Table::new();
    sim.insert("bind".into(), format!("127.0.0.1:{depth_port}").into());
    depth.insert("sim".into(), sim.into());
    t.insert("depth".into(), depth.into());
    let mut goal = table(&mut t, "goal");
    goal.insert("frame".into(), "ned".into());
    goal.insert(
        "position".into(),
        toml::Value::Array(goal_ned.iter().map(|&v| v.into()).collect()),
    );
    t.insert("goal".into(), goal.into());
    let mut rec = table(&mut t, "recorder");
    rec.insert(
        "dir".into(),
        dir.join("recorder").display().to_string().into(),
    );
    t.insert("recorder".into(), rec.into());
    let mut hs = table(&mut t, "handshake");
    hs.insert(
        "state_dir".into(),
        dir.join("state").display().to_string().into(),
    );
    t.insert("handshake".into(), hs.into());
    let path = dir.join("xnavd.toml");
    std::fs::write(&path, toml::to_string(&t).expect("TOML")).expect("write xnavd.toml");
    path
}

/// Poll `f` every 50 ms until it returns Some, at most `timeout`.
pub fn wait_for<T>(timeout: Duration, mut f: impl FnMut() -> Option<T>) -> Option<T> {
    let deadline = Instant::now() + timeout;
    loop {
        if let Some(v) = f() {
            return Some(v);
        }
        if Instant::now() > deadline {
            return None;
        }
        std::thread::sleep(Duration::from_millis(50));
    }
}
