//! Where the view's server may listen: loopback unless asked otherwise.
//!
//! The view shows privileged truth and takes connections without
//! authentication; serving it beyond this machine is a decision a user makes
//! explicitly (`allow_remote`), never a default or a typo.

use std::net::{IpAddr, ToSocketAddrs};

/// Why a bind address was refused.
#[derive(Debug, thiserror::Error, PartialEq, Eq)]
pub enum BindError {
    #[error(
        "host {host:?} is not a loopback address: the view serves privileged truth without \
         authentication, so it listens on loopback only (127.0.0.1, ::1, localhost) unless \
         allow_remote:=true is given"
    )]
    NotLoopback { host: String },
    #[error("host {host:?} does not resolve: {why}")]
    Unresolved { host: String, why: String },
    #[error("port {port}: must be in 0..=65535 (0 = any free port)")]
    Port { port: i64 },
}

/// Checks `host` and `port`; returns them as the server wants them.
pub fn check(host: &str, port: i64, allow_remote: bool) -> Result<(String, u16), BindError> {
    let port = u16::try_from(port).map_err(|_| BindError::Port { port })?;
    if allow_remote {
        return Ok((host.to_string(), port));
    }
    let addrs: Vec<IpAddr> = match host.parse::<IpAddr>() {
        Ok(ip) => vec![ip],
        Err(_) => (host, port)
            .to_socket_addrs()
            .map_err(|e| BindError::Unresolved {
                host: host.to_string(),
                why: e.to_string(),
            })?
            .map(|a| a.ip())
            .collect(),
    };
    if addrs.is_empty() || addrs.iter().any(|ip| !ip.is_loopback()) {
        return Err(BindError::NotLoopback {
            host: host.to_string(),
        });
    }
    Ok((host.to_string(), port))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn loopback_only_unless_allowed() {
        assert_eq!(
            check("127.0.0.1", 8765, false).unwrap(),
            ("127.0.0.1".into(), 8765)
        );
        assert!(check("::1", 0, false).is_ok());
        assert!(check("localhost", 0, false).is_ok());
        for host in ["0.0.0.0", "192.168.1.4", "::"] {
            let e = check(host, 8765, false).unwrap_err();
            assert!(e.to_string().contains("allow_remote:=true"), "{e}");
            assert!(check(host, 8765, true).is_ok());
        }
        assert_eq!(
            check("127.0.0.1", 70000, false),
            Err(BindError::Port { port: 70000 })
        );
        assert_eq!(
            check("127.0.0.1", -1, false),
            Err(BindError::Port { port: -1 })
        );
    }
}
