//! Link addresses as strings a MAVLink user already knows (rust-mavlink / MAVSDK style):
//! the grammar shared with the harness ([`xnav_proto::address`]). The daemon opens every
//! form but `pty`, the harness's end of a serial link.

pub use xnav_proto::address::Address;

/// `s` as an address the daemon can open.
pub fn parse(s: &str) -> Result<Address, String> {
    match s.parse::<Address>()? {
        Address::Pty(_) => Err(format!(
            "'{}': a pty is the harness's end of a serial link; the daemon opens the other \
             end as serial:PATH:BAUD",
            s.trim()
        )),
        a => Ok(a),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_daemon_refuses_the_harness_end_of_a_pty() {
        let e = parse("pty:/tmp/fc").unwrap_err();
        assert!(e.contains("serial:PATH:BAUD"), "{e}");
        assert_eq!(
            parse("serial:/dev/ttyTHS1:921600").unwrap().to_string(),
            "serial:/dev/ttyTHS1:921600"
        );
    }
}
