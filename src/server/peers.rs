//! Which client a request comes from, and how much each client holds.
//!
//! Owns: a connection's client (its IPv4 address, or its IPv6 /64), the client a reverse
//! proxy of `[server] trusted_proxies` names (`Forwarded`, else `X-Forwarded-For`; from
//! those proxies only: anyone else could name any address), and the per-client tables
//! (connections held, live streams held). Must not touch: what a request does.

use std::collections::HashMap;
use std::net::{IpAddr, Ipv6Addr, SocketAddr};
use std::sync::{Arc, Mutex};

use axum::http::HeaderMap;

use super::lock;

/// The TCP peer of the connection a request came on (set by the accept loop).
#[derive(Debug, Clone, Copy)]
pub(super) struct Peer(pub SocketAddr);

/// Which client a peer address is: an IPv4 address, or an IPv6 /64 (one host's share of
/// a network; an IPv4 address mapped into IPv6 is that IPv4 address).
pub(super) fn client_of(ip: IpAddr) -> IpAddr {
    match ip.to_canonical() {
        IpAddr::V6(v6) => {
            let bits = u128::from(v6) & !((1u128 << 64) - 1);
            IpAddr::V6(Ipv6Addr::from(bits))
        }
        v4 => v4,
    }
}

/// Whether `ip` is one of the trusted proxies.
pub(super) fn is_trusted(ip: IpAddr, trusted: &[IpAddr]) -> bool {
    let ip = ip.to_canonical();
    trusted.iter().any(|t| t.to_canonical() == ip)
}

/// The client a request came from. From a trusted proxy, the hop its forwarding header
/// names nearest the server that is not itself a trusted proxy (a chain of proxies), or
/// the proxy itself when the header is absent or that hop is not an address (`unknown`,
/// an obfuscated name); from anyone else, the peer, whatever its headers say.
pub(super) fn request_client(peer: IpAddr, headers: &HeaderMap, trusted: &[IpAddr]) -> IpAddr {
    if !is_trusted(peer, trusted) {
        return client_of(peer);
    }
    let hops = forwarded_hops(headers);
    match hops
        .iter()
        .rev()
        .find(|h| !h.is_some_and(|ip| is_trusted(ip, trusted)))
    {
        Some(Some(ip)) => client_of(*ip),
        Some(None) => client_of(peer),
        // Every hop a trusted proxy: the first of them is the client.
        None => hops
            .first()
            .copied()
            .flatten()
            .map_or(client_of(peer), client_of),
    }
}

/// The hops a request passed, farthest first (`None`: a hop that is not an address), from
/// `Forwarded` (RFC 7239) if present, else `X-Forwarded-For`.
fn forwarded_hops(headers: &HeaderMap) -> Vec<Option<IpAddr>> {
    let values = |name: &str| -> Vec<String> {
        headers
            .get_all(name)
            .iter()
            .map(|v| String::from_utf8_lossy(v.as_bytes()).into_owned())
            .collect()
    };
    let forwarded = values("forwarded");
    if !forwarded.is_empty() {
        return forwarded
            .iter()
            .flat_map(|v| v.split(','))
            .map(|element| {
                element.split(';').find_map(|pair| {
                    let (k, v) = pair.split_once('=')?;
                    k.trim().eq_ignore_ascii_case("for").then(|| node(v))
                })
            })
            .map(Option::flatten)
            .collect();
    }
    values("x-forwarded-for")
        .iter()
        .flat_map(|v| v.split(','))
        .map(node)
        .collect()
}

/// A forwarded node: `1.2.3.4`, `1.2.3.4:80`, `[2001:db8::1]:80`, `2001:db8::1`, quoted
/// or not; `None` for anything else.
fn node(v: &str) -> Option<IpAddr> {
    let v = v.trim().trim_matches('"');
    if let Ok(ip) = v.parse() {
        return Some(ip);
    }
    if let Some(rest) = v.strip_prefix('[') {
        return rest.split_once(']')?.0.parse().ok();
    }
    v.parse::<SocketAddr>().ok().map(|s| s.ip())
}

/// How many of a thing (connections, live streams) each client holds.
#[derive(Default)]
pub(crate) struct PerClient(Mutex<HashMap<IpAddr, usize>>);

/// One of a client's holdings; given back on drop.
pub(crate) struct ClientSlot {
    table: Arc<PerClient>,
    client: IpAddr,
}

impl PerClient {
    /// A slot for `client`, if it holds fewer than `max`.
    pub(super) fn take(self: &Arc<Self>, client: IpAddr, max: usize) -> Option<ClientSlot> {
        let mut t = lock(&self.0);
        let n = t.entry(client).or_insert(0);
        if *n >= max {
            return None;
        }
        *n += 1;
        Some(ClientSlot {
            table: self.clone(),
            client,
        })
    }
}

impl Drop for ClientSlot {
    fn drop(&mut self) {
        let mut t = lock(&self.table.0);
        if let Some(n) = t.get_mut(&self.client) {
            *n = n.saturating_sub(1);
            if *n == 0 {
                t.remove(&self.client);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn headers(pairs: &[(&'static str, &str)]) -> HeaderMap {
        let mut h = HeaderMap::new();
        for (k, v) in pairs {
            h.append(*k, v.parse().unwrap());
        }
        h
    }

    fn ip(s: &str) -> IpAddr {
        s.parse().unwrap()
    }

    #[test]
    fn forwarding_headers_name_the_client_from_trusted_proxies_only() {
        let trusted = [ip("127.0.0.1")];
        let xff = headers(&[("x-forwarded-for", "10.0.0.7")]);
        assert_eq!(
            request_client(ip("127.0.0.1"), &xff, &trusted),
            ip("10.0.0.7")
        );
        // An untrusted peer names itself, whatever it sends.
        assert_eq!(
            request_client(ip("127.0.0.2"), &xff, &trusted),
            ip("127.0.0.2")
        );
        assert_eq!(request_client(ip("127.0.0.1"), &xff, &[]), ip("127.0.0.1"));
        // An IPv4-mapped peer is its IPv4 address.
        assert_eq!(
            request_client(ip("::ffff:127.0.0.1"), &xff, &trusted),
            ip("10.0.0.7")
        );
        // No header: the proxy itself.
        assert_eq!(
            request_client(ip("127.0.0.1"), &HeaderMap::new(), &trusted),
            ip("127.0.0.1")
        );
    }

    #[test]
    fn the_client_is_the_nearest_hop_that_is_not_a_trusted_proxy() {
        let trusted = [ip("127.0.0.1"), ip("10.0.0.1")];
        // A client may put anything first; the nearest untrusted hop is who connected.
        let chain = headers(&[("x-forwarded-for", "6.6.6.6, 192.0.2.9, 10.0.0.1")]);
        assert_eq!(
            request_client(ip("127.0.0.1"), &chain, &trusted),
            ip("192.0.2.9")
        );
        // Two header lines are one list, in order.
        let two = headers(&[
            ("x-forwarded-for", "192.0.2.9"),
            ("x-forwarded-for", "10.0.0.1"),
        ]);
        assert_eq!(
            request_client(ip("127.0.0.1"), &two, &trusted),
            ip("192.0.2.9")
        );
        // Only proxies: the first of them.
        let proxies = headers(&[("x-forwarded-for", "10.0.0.1")]);
        assert_eq!(
            request_client(ip("127.0.0.1"), &proxies, &trusted),
            ip("10.0.0.1")
        );
    }

    #[test]
    fn forwarded_takes_precedence_and_is_parsed_as_rfc_7239_writes_it() {
        let trusted = [ip("127.0.0.1")];
        let h = headers(&[
            ("forwarded", r#"for=192.0.2.60;proto=http;by=203.0.113.43"#),
            ("forwarded", r#"For="[2001:db8:cafe::17]:4711""#),
            ("x-forwarded-for", "10.9.9.9"),
        ]);
        assert_eq!(
            request_client(ip("127.0.0.1"), &h, &trusted),
            ip("2001:db8:cafe::")
        );
        let port = headers(&[("forwarded", "for=192.0.2.60:8080")]);
        assert_eq!(
            request_client(ip("127.0.0.1"), &port, &trusted),
            ip("192.0.2.60")
        );
        // An obfuscated or unknown hop names nobody: the proxy is the client.
        for v in ["for=unknown", "for=_hidden", "proto=https", "for=\"[::1\""] {
            let h = headers(&[("forwarded", v)]);
            assert_eq!(
                request_client(ip("127.0.0.1"), &h, &trusted),
                ip("127.0.0.1"),
                "{v}"
            );
        }
    }

    #[test]
    fn clients_are_addresses_and_ipv6_slash_64s() {
        let ip = |s: &str| s.parse::<IpAddr>().unwrap();
        assert_eq!(client_of(ip("127.0.0.1")), ip("127.0.0.1"));
        assert_eq!(client_of(ip("::ffff:10.0.0.7")), ip("10.0.0.7"));
        assert_eq!(
            client_of(ip("2001:db8:1:2:aaaa::1")),
            client_of(ip("2001:db8:1:2:bbbb::9"))
        );
        assert_ne!(
            client_of(ip("2001:db8:1:2::1")),
            client_of(ip("2001:db8:1:3::1"))
        );
    }

    #[test]
    fn a_client_gets_its_share_and_no_more_until_one_closes() {
        let t = Arc::new(PerClient::default());
        let a: IpAddr = "10.0.0.1".parse().unwrap();
        let b: IpAddr = "10.0.0.2".parse().unwrap();
        let held: Vec<_> = (0..3)
            .map(|_| t.take(a, 3).expect("within the share"))
            .collect();
        assert!(t.take(a, 3).is_none());
        assert!(
            t.take(b, 3).is_some(),
            "another client is not limited by it"
        );
        drop(held);
        assert!(lock(&t.0).is_empty(), "closed connections are given back");
        assert!(t.take(a, 3).is_some());
    }
}
