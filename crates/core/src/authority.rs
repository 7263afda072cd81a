//! Authorities (`host[:port]`), as a `Host` header, an `Origin` or the
//! configuration names them: parsed strictly, compared as a browser would
//! reach the daemon (an address as an address, a name case-blind). Pure;
//! the HTTP guard and the config's `server.allowed_hosts` share it.

use std::fmt;
use std::net::{IpAddr, Ipv4Addr, Ipv6Addr};

/// The port an authority without one names: the daemon speaks plain HTTP.
const HTTP_PORT: u16 = 80;

/// The host part of a `Host` header, an `Origin` or a configured name.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum HostName {
    /// An address literal; compared as an address, so `[::1]` and
    /// `[0:0::1]` are the same host.
    Ip(IpAddr),
    /// A DNS name, lower-cased.
    Name(String),
}

/// `host[:port]`, as in a `Host` header.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Authority {
    pub host: HostName,
    pub port: Option<u16>,
}

impl Authority {
    /// A DNS name, an IPv4 address or a bracketed IPv6 address, each
    /// optionally followed by `:port`; `None` for anything else (a scheme,
    /// a path, user info, an empty label).
    pub fn parse(text: &str) -> Option<Authority> {
        let (host, port) = match text.strip_prefix('[') {
            Some(rest) => {
                let (ip, after) = rest.split_once(']')?;
                let port = match after {
                    "" => None,
                    p => Some(parse_port(p.strip_prefix(':')?)?),
                };
                (HostName::Ip(IpAddr::V6(ip.parse::<Ipv6Addr>().ok()?)), port)
            }
            None => {
                let (host, port) = match text.split_once(':') {
                    Some((host, port)) => (host, Some(parse_port(port)?)),
                    None => (text, None),
                };
                let host = match host.parse::<Ipv4Addr>() {
                    Ok(ip) => HostName::Ip(IpAddr::V4(ip)),
                    Err(_) => HostName::Name(parse_dns_name(host)?),
                };
                (host, port)
            }
        };
        Some(Authority { host, port })
    }

    /// The port it names, or the one HTTP implies.
    pub fn effective_port(&self) -> u16 {
        self.port.unwrap_or(HTTP_PORT)
    }

    /// Host and port equal (an absent port being HTTP's).
    pub fn same_as(&self, other: &Authority) -> bool {
        self.host == other.host && self.effective_port() == other.effective_port()
    }
}

impl fmt::Display for Authority {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match &self.host {
            HostName::Ip(IpAddr::V6(ip)) => write!(f, "[{ip}]")?,
            HostName::Ip(IpAddr::V4(ip)) => write!(f, "{ip}")?,
            HostName::Name(name) => f.write_str(name)?,
        }
        match self.port {
            Some(port) => write!(f, ":{port}"),
            None => Ok(()),
        }
    }
}

fn parse_port(text: &str) -> Option<u16> {
    if text.is_empty() || !text.bytes().all(|b| b.is_ascii_digit()) {
        return None;
    }
    text.parse().ok()
}

fn parse_dns_name(text: &str) -> Option<String> {
    let valid = text.len() <= 253
        && text.split('.').all(|label| {
            !label.is_empty()
                && label.len() <= 63
                && label
                    .bytes()
                    .all(|b| b.is_ascii_alphanumeric() || b == b'-')
        });
    valid.then(|| text.to_ascii_lowercase())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn host(text: &str) -> Authority {
        Authority::parse(text).unwrap_or_else(|| panic!("{text:?} should parse"))
    }

    #[test]
    fn authorities_parse_as_a_host_header_has_them() {
        assert_eq!(
            host("LabPC.local:80"),
            Authority {
                host: HostName::Name("labpc.local".into()),
                port: Some(80)
            }
        );
        assert_eq!(host("[0:0::1]:7878"), host("[::1]:7878"));
        assert_eq!(host("[::1]:7878").to_string(), "[::1]:7878");
        for bad in [
            "", "http://x", "x/y", "user@x", "x:", "x:99999", "x:+1", "a..b", "[::1", "[::1]x",
            "::1", "x y",
        ] {
            assert_eq!(Authority::parse(bad), None, "{bad:?}");
        }
    }
}
