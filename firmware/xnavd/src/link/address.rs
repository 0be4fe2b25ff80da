//! Link addresses as strings a MAVLink user already knows (rust-mavlink / MAVSDK style).

use std::net::SocketAddr;
use std::path::PathBuf;

/// Where the autopilot is.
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
}

impl std::fmt::Display for Address {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Address::Serial { path, baud } => write!(f, "serial:{}:{baud}", path.display()),
            Address::UdpIn(a) => write!(f, "udpin:{a}"),
            Address::UdpOut(a) => write!(f, "udpout:{a}"),
            Address::TcpOut(a) => write!(f, "tcpout:{a}"),
        }
    }
}

const FORMS: &str = "expected serial:/dev/ttyTHS1:921600, udpin:0.0.0.0:14540, \
                     udpout:127.0.0.1:14550 or tcpout:host:5760";

impl std::str::FromStr for Address {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let s = s.trim();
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
            other => Err(format!("'{s}': unknown scheme '{other}'; {FORMS}")),
        }
    }
}
