//! Domain id, network scope and the `ros2-client` context.

use std::net::{IpAddr, Ipv4Addr};

use ros2_client::Context;
use rustdds::DomainParticipantBuilder;

/// The largest domain id ROS 2 allows (RTPS port arithmetic on Linux).
pub const MAX_DOMAIN_ID: u16 = 232;

/// A bad `ROS_DOMAIN_ID` or `VISDYN_DDS_NETWORK`, or a participant that could not start.
#[derive(Debug, thiserror::Error)]
pub enum DomainError {
    /// `ROS_DOMAIN_ID` is not a number in 0..=232.
    #[error("ROS_DOMAIN_ID={value:?} is not a domain id (an integer in 0..={MAX_DOMAIN_ID})")]
    BadDomainId {
        /// The value found.
        value: String,
    },
    /// `VISDYN_DDS_NETWORK` is neither `loopback`, `all` nor a list of addresses.
    #[error("VISDYN_DDS_NETWORK={value:?}: expected \"loopback\", \"all\" or comma-separated IP addresses")]
    BadNetwork {
        /// The value found.
        value: String,
    },
    /// RustDDS could not create the participant.
    #[error("cannot create a DDS participant on domain {domain_id}: {reason}")]
    Participant {
        /// The domain asked for.
        domain_id: u16,
        /// RustDDS's reason.
        reason: String,
    },
}

/// The domain id from `ROS_DOMAIN_ID`, 0 when unset or empty (as ROS 2 does).
pub fn domain_id_from_env() -> Result<u16, DomainError> {
    parse_domain_id(std::env::var("ROS_DOMAIN_ID").ok().as_deref())
}

/// Parses a `ROS_DOMAIN_ID` value; `None` or empty means domain 0.
pub fn parse_domain_id(value: Option<&str>) -> Result<u16, DomainError> {
    let Some(v) = value.map(str::trim).filter(|v| !v.is_empty()) else {
        return Ok(0);
    };
    match v.parse::<u16>() {
        Ok(d) if d <= MAX_DOMAIN_ID => Ok(d),
        _ => Err(DomainError::BadDomainId {
            value: v.to_string(),
        }),
    }
}

/// Which network interfaces DDS may use.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum NetworkScope {
    /// Loopback only: nothing leaves the machine (the default).
    Loopback,
    /// RustDDS's default: every interface, with multicast discovery.
    All,
    /// Only the interfaces with these addresses.
    Addresses(Vec<IpAddr>),
}

impl NetworkScope {
    /// The scope from `VISDYN_DDS_NETWORK` (`loopback` when unset).
    pub fn from_env() -> Result<Self, DomainError> {
        Self::parse(std::env::var("VISDYN_DDS_NETWORK").ok().as_deref())
    }

    /// Parses `loopback`, `all`, or comma-separated IP addresses.
    pub fn parse(value: Option<&str>) -> Result<Self, DomainError> {
        let v = value.map(str::trim).unwrap_or("");
        match v {
            "" | "loopback" | "lo" => Ok(Self::Loopback),
            "all" => Ok(Self::All),
            list => list
                .split(',')
                .map(|a| a.trim().parse::<IpAddr>())
                .collect::<Result<Vec<_>, _>>()
                .map(Self::Addresses)
                .map_err(|_| DomainError::BadNetwork {
                    value: list.to_string(),
                }),
        }
    }
}

/// A `ros2-client` context on `domain_id`, restricted to `scope`.
pub fn make_context(domain_id: u16, scope: &NetworkScope) -> Result<Context, DomainError> {
    let builder = DomainParticipantBuilder::new(domain_id);
    let builder = match scope {
        NetworkScope::Loopback => builder.with_only_networks([Ipv4Addr::LOCALHOST]),
        NetworkScope::All => builder,
        NetworkScope::Addresses(addrs) => builder.with_only_networks(addrs.clone()),
    };
    let participant = builder.build().map_err(|e| DomainError::Participant {
        domain_id,
        reason: e.to_string(),
    })?;
    Context::from_domain_participant(participant).map_err(|e| DomainError::Participant {
        domain_id,
        reason: format!("{e:?}"),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_unset_or_empty_domain_id_means_domain_zero() {
        assert_eq!(parse_domain_id(None).unwrap(), 0);
        assert_eq!(parse_domain_id(Some(" ")).unwrap(), 0);
    }

    #[test]
    fn a_valid_domain_id_is_taken() {
        assert_eq!(parse_domain_id(Some("42")).unwrap(), 42);
        assert_eq!(parse_domain_id(Some("232")).unwrap(), 232);
    }

    #[test]
    fn an_out_of_range_or_garbled_domain_id_is_an_error_naming_the_value() {
        for bad in ["233", "-1", "abc", "1.5"] {
            let err = parse_domain_id(Some(bad)).unwrap_err();
            assert!(err.to_string().contains(bad), "{err}");
        }
    }

    #[test]
    fn the_network_scope_defaults_to_loopback() {
        assert_eq!(NetworkScope::parse(None).unwrap(), NetworkScope::Loopback);
        assert_eq!(NetworkScope::parse(Some("all")).unwrap(), NetworkScope::All);
        assert_eq!(
            NetworkScope::parse(Some("127.0.0.1, ::1")).unwrap(),
            NetworkScope::Addresses(vec!["127.0.0.1".parse().unwrap(), "::1".parse().unwrap()])
        );
        assert!(NetworkScope::parse(Some("eth0")).is_err());
    }
}
