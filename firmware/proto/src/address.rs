//! Link addresses as strings a MAVLink user already knows (rust-mavlink / MAVSDK style):
//! the one grammar of the daemon's `link.address` and of the harness's emulator and
//! external links. Each side then accepts the forms it can open: the daemon every form but
//! `pty` (the harness's end of a serial link), the harness `udpin`, `udpout`, `tcpin`,
//! `udpbcast` and `pty`.

use std::net::SocketAddr;
use std::path::PathBuf;

/// Where a MAVLink link lives.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Address {
    /// `serial:/dev/ttyTHS1:921600`: a UART (tokio-serial), 8N1, no flow control.
    Serial {
        /// Device path.
        path: PathBuf,
        /// Baud rate.
        baud: u32,
    },
    /// `udpin:0.0.0.0:14540`: listen; reply to whoever the autopilot's frames come from.
    UdpIn(SocketAddr),
    /// `udpout:127.0.0.1:14550`: send to this address (resolved at connect), read replies.
    UdpOut(String),
    /// `tcpout:host:5760`: connect as a TCP client; reconnect when it closes.
    TcpOut(String),
    /// `tcpin:0.0.0.0:5760`: listen for one TCP peer (a SITL or a router connecting to
    /// us); while it is connected nobody else can; when it leaves, listen again.
    TcpIn(SocketAddr),
    /// `udpbcast:192.168.1.255:14550`: send to a broadcast address and receive on the
    /// same port (bound on all interfaces, shared with other listeners on the host), for
    /// a radio bridge or a GCS that finds the vehicle by broadcast.
    UdpBcast(SocketAddr),
    /// `pty` or `pty:/tmp/fc`: make a pseudo-terminal pair and serve its master (the
    /// harness's end of a serial link; the daemon opens the slave as `serial:PATH:BAUD`);
    /// with a path, a symlink to the slave is made there.
    Pty(Option<PathBuf>),
}

impl std::fmt::Display for Address {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Address::Serial { path, baud } => write!(f, "serial:{}:{baud}", path.display()),
            Address::UdpIn(a) => write!(f, "udpin:{a}"),
            Address::UdpOut(a) => write!(f, "udpout:{a}"),
            Address::TcpOut(a) => write!(f, "tcpout:{a}"),
            Address::TcpIn(a) => write!(f, "tcpin:{a}"),
            Address::UdpBcast(a) => write!(f, "udpbcast:{a}"),
            Address::Pty(None) => write!(f, "pty"),
            Address::Pty(Some(p)) => write!(f, "pty:{}", p.display()),
        }
    }
}

const FORMS: &str = "expected serial:/dev/ttyTHS1:921600, udpin:0.0.0.0:14540, \
                     udpout:127.0.0.1:14550, udpbcast:192.168.1.255:14550, \
                     tcpout:host:5760, tcpin:0.0.0.0:5760 or pty[:PATH]";

impl Address {
    /// The scheme word (`serial`, `udpin`, ..., `pty`), for a side that opens only some.
    pub fn scheme(&self) -> &'static str {
        match self {
            Address::Serial { .. } => "serial",
            Address::UdpIn(_) => "udpin",
            Address::UdpOut(_) => "udpout",
            Address::TcpOut(_) => "tcpout",
            Address::TcpIn(_) => "tcpin",
            Address::UdpBcast(_) => "udpbcast",
            Address::Pty(_) => "pty",
        }
    }
}

impl std::str::FromStr for Address {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let s = s.trim();
        if s == "pty" {
            return Ok(Address::Pty(None));
        }
        let Some((scheme, rest)) = s.split_once(':') else {
            return Err(format!("'{s}': no scheme; {FORMS}"));
        };
        match scheme {
            "serial" => {
                let Some((path, baud)) = rest.rsplit_once(':') else {
                    return Err(format!("'{s}': serial needs a baud rate; {FORMS}"));
                };
                if path.is_empty() {
                    return Err(format!("'{s}': empty serial device path"));
                }
                let baud: u32 = baud
                    .parse()
                    .map_err(|_| format!("'{s}': baud rate '{baud}' is not a number"))?;
                if !(1200..=20_000_000).contains(&baud) {
                    return Err(format!(
                        "'{s}': baud rate {baud} out of range 1200..20000000"
                    ));
                }
                Ok(Address::Serial {
                    path: PathBuf::from(path),
                    baud,
                })
            }
            "udpin" => rest
                .parse::<SocketAddr>()
                .map(Address::UdpIn)
                .map_err(|_| format!("'{s}': '{rest}' is not an ip:port to listen on")),
            "tcpin" => match rest.parse::<SocketAddr>() {
                Ok(a) if a.port() != 0 => Ok(Address::TcpIn(a)),
                _ => Err(format!(
                    "'{s}': '{rest}' is not an ip:port (port 1..65535) to listen on"
                )),
            },
            "udpbcast" => match rest.parse::<SocketAddr>() {
                Ok(SocketAddr::V4(a)) if a.port() != 0 && !a.ip().is_unspecified() => {
                    Ok(Address::UdpBcast(SocketAddr::V4(a)))
                }
                Ok(SocketAddr::V6(_)) => Err(format!(
                    "'{s}': IPv6 has no broadcast; give an IPv4 broadcast address"
                )),
                _ => Err(format!(
                    "'{s}': '{rest}' is not a broadcast ipv4:port (e.g. 192.168.1.255:14550)"
                )),
            },
            "udpout" | "tcpout" => {
                let Some((host, port)) = rest.rsplit_once(':') else {
                    return Err(format!("'{s}': needs host:port"));
                };
                if host.is_empty() {
                    return Err(format!("'{s}': empty host"));
                }
                match port.parse::<u16>() {
                    Ok(p) if p != 0 => {}
                    _ => return Err(format!("'{s}': port '{port}' is not 1..65535")),
                }
                Ok(if scheme == "udpout" {
                    Address::UdpOut(rest.to_string())
                } else {
                    Address::TcpOut(rest.to_string())
                })
            }
            "pty" if rest.is_empty() => Err(format!("'{s}': empty pty symlink path")),
            "pty" => Ok(Address::Pty(Some(PathBuf::from(rest)))),
            other => Err(format!("'{s}': unknown scheme '{other}'; {FORMS}")),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_form_parses_and_prints_back() {
        for a in [
            "serial:/dev/ttyTHS1:921600",
            "udpin:0.0.0.0:14540",
            "udpout:127.0.0.1:14550",
            "tcpout:localhost:5760",
            "tcpin:0.0.0.0:5760",
            "tcpin:[::1]:5760",
            "udpbcast:192.168.1.255:14550",
            "udpbcast:127.255.255.255:14555",
            "pty",
            "pty:/tmp/xnav-fc",
        ] {
            let p: Address = a.parse().unwrap_or_else(|e| panic!("{a}: {e}"));
            assert_eq!(p.to_string(), a);
        }
        assert_eq!(
            "tcpin:0.0.0.0:5760".parse::<Address>(),
            Ok(Address::TcpIn("0.0.0.0:5760".parse().unwrap()))
        );
    }

    #[test]
    fn bad_tcpin_and_udpbcast_say_why() {
        for (a, want) in [
            ("tcpin:localhost:5760", "ip:port"),
            ("tcpin:0.0.0.0:0", "port 1..65535"),
            ("udpbcast:[ff02::1]:14550", "IPv6 has no broadcast"),
            ("udpbcast:0.0.0.0:14550", "broadcast ipv4:port"),
            ("udpbcast:192.168.1.255", "broadcast ipv4:port"),
            ("udpbcast:192.168.1.255:0", "broadcast ipv4:port"),
        ] {
            let e = a.parse::<Address>().unwrap_err();
            assert!(e.contains(want), "{a}: {e}");
        }
        assert!("pty:".parse::<Address>().unwrap_err().contains("empty pty"));
        let e = "tcpserver:1".parse::<Address>().unwrap_err();
        assert!(
            e.contains("tcpin:0.0.0.0:5760") && e.contains("udpbcast"),
            "{e}"
        );
    }
}
