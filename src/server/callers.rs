//! Who may talk to the server, checked before the token and before any handler: the
//! `Host` must name this server (against DNS rebinding), an `Origin` must be this server's
//! own (against cross-site requests from any page the operator has open), and every
//! state-changing request must say `Content-Type: application/json` (a cross-site form
//! cannot, and a cross-site `fetch` that does needs a CORS preflight, which is never
//! answered).

use std::net::{IpAddr, SocketAddr};
use std::sync::Arc;

use axum::extract::{Request, State};
use axum::http::{header, Method, StatusCode};
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};

use super::{ApiError, App};

/// The `Host` values (and so the origins) this server answers to.
#[derive(Debug, Clone)]
pub struct Allowed {
    port: u16,
    /// Host names (lower case, IPv6 in brackets) accepted with the bound port.
    names: Vec<String>,
    /// `(name, port)` pairs configured with their own port (behind a proxy).
    pairs: Vec<(String, u16)>,
    /// Bound to every address (0.0.0.0 or ::): any IP literal with the bound port names
    /// this server (a rebinding attack needs a host *name*).
    any_ip: bool,
}

fn ip_name(ip: IpAddr) -> String {
    match ip {
        IpAddr::V4(v) => v.to_string(),
        IpAddr::V6(v) => format!("[{v}]"),
    }
}

impl Allowed {
    /// For a server listening on `addr`, also answering to the configured `extra` names
    /// (`name` or `name:port`).
    pub fn for_bind(addr: SocketAddr, extra: &[String]) -> Allowed {
        let ip = addr.ip();
        let mut names = vec![ip_name(ip)];
        if ip.is_loopback() || ip.is_unspecified() {
            names.extend(["127.0.0.1", "localhost", "[::1]"].map(String::from));
        }
        let mut pairs = Vec::new();
        for h in extra {
            match split_host(h) {
                Some((n, Some(p))) => pairs.push((n, p)),
                Some((n, None)) => names.push(n),
                None => {}
            }
        }
        Allowed {
            port: addr.port(),
            names,
            pairs,
            any_ip: ip.is_unspecified(),
        }
    }

    /// Whether a `Host` header value (`name[:port]`; port 80 when absent) names this server.
    pub fn host(&self, value: &str) -> bool {
        self.name_port(value, 80)
    }

    /// Whether an `Origin` header value is this server's own (`http://` or `https://` and
    /// an accepted host; `null` and anything with a path are not).
    pub fn origin(&self, value: &str) -> bool {
        let (rest, default_port) = if let Some(r) = value.strip_prefix("http://") {
            (r, 80)
        } else if let Some(r) = value.strip_prefix("https://") {
            (r, 443)
        } else {
            return false;
        };
        !rest.contains('/') && self.name_port(rest, default_port)
    }

    fn name_port(&self, value: &str, default_port: u16) -> bool {
        let Some((name, port)) = split_host(value) else {
            return false;
        };
        let port = port.unwrap_or(default_port);
        if self.pairs.iter().any(|(n, p)| *n == name && *p == port) {
            return true;
        }
        if port != self.port {
            return false;
        }
        self.names.contains(&name)
            || (self.any_ip
                && name
                    .trim_start_matches('[')
                    .trim_end_matches(']')
                    .parse::<IpAddr>()
                    .is_ok())
    }
}

/// `name[:port]` as (lower-case name, port); IPv6 literals keep their brackets. `None`
/// when it is not of that form.
fn split_host(v: &str) -> Option<(String, Option<u16>)> {
    let v = v.trim().to_ascii_lowercase();
    let (name, port) = if v.starts_with('[') {
        let end = v.find(']')?;
        let (n, rest) = v.split_at(end + 1);
        match rest.strip_prefix(':') {
            Some(p) => (n.to_string(), Some(p)),
            None if rest.is_empty() => (n.to_string(), None),
            None => return None,
        }
    } else {
        match v.split_once(':') {
            Some((n, p)) => (n.to_string(), Some(p)),
            None => (v.clone(), None),
        }
    };
    let port = match port {
        Some(p) => Some(p.parse::<u16>().ok()?),
        None => None,
    };
    let ok = !name.is_empty()
        && name
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || matches!(c, '-' | '.' | ':' | '[' | ']'));
    ok.then_some((name, port))
}

fn forbidden(message: String) -> Response {
    ApiError::with_code(StatusCode::FORBIDDEN, "forbidden", message).into_response()
}

/// The middleware: `Host`, then `Origin`, then the content type of state-changing requests.
pub(super) async fn check(State(app): State<Arc<App>>, req: Request, next: Next) -> Response {
    let Some(allowed) = app.allowed.get() else {
        return forbidden("the server is not listening yet".into());
    };
    let h = req.headers();
    let text = |name: header::HeaderName| h.get(name).map(|v| v.to_str().unwrap_or("\u{fffd}"));
    let host = text(header::HOST).or_else(|| req.uri().authority().map(|a| a.as_str()));
    match host {
        None => return forbidden("the request has no Host header".into()),
        Some(v) if !allowed.host(v) => {
            return forbidden(format!(
                "Host '{v}' is not this server: use the address it listens on (or add the \
                 name to [server] hosts)"
            ))
        }
        Some(_) => {}
    }
    if let Some(o) = text(header::ORIGIN) {
        if !allowed.origin(o) {
            return forbidden(format!(
                "Origin '{o}' is not this server: requests from other sites are refused"
            ));
        }
    }
    let changes = matches!(
        *req.method(),
        Method::POST | Method::PUT | Method::PATCH | Method::DELETE
    );
    if changes {
        let json = text(header::CONTENT_TYPE).is_some_and(|v| {
            v.split(';')
                .next()
                .is_some_and(|m| m.trim().eq_ignore_ascii_case("application/json"))
        });
        if !json {
            return ApiError::new(
                StatusCode::UNSUPPORTED_MEDIA_TYPE,
                format!(
                    "{} requests must be JSON: send Content-Type: application/json (the \
                     body may be empty)",
                    req.method()
                ),
            )
            .into_response();
        }
    }
    next.run(req).await
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn loopback_answers_to_its_addresses_and_localhost_on_its_port_only() {
        let a = Allowed::for_bind("127.0.0.1:8080".parse().unwrap(), &[]);
        for ok in [
            "127.0.0.1:8080",
            "localhost:8080",
            "LocalHost:8080",
            "[::1]:8080",
        ] {
            assert!(a.host(ok), "{ok}");
        }
        for bad in [
            "evil.example",
            "evil.example:8080",
            "127.0.0.1:8081",
            "127.0.0.1",
            "localhost.evil.example:8080",
            "127.0.0.1:8080@evil",
            "",
            "[::1",
        ] {
            assert!(!a.host(bad), "{bad}");
        }
        assert!(a.origin("http://127.0.0.1:8080"));
        assert!(a.origin("http://localhost:8080"));
        for bad in [
            "http://evil.example",
            "null",
            "http://127.0.0.1:8080/x",
            "file://",
            "http://127.0.0.1",
        ] {
            assert!(!a.origin(bad), "{bad}");
        }
        let on80 = Allowed::for_bind("127.0.0.1:80".parse().unwrap(), &[]);
        assert!(on80.host("localhost") && on80.origin("http://localhost"));
    }

    #[test]
    fn other_binds_answer_to_their_address_and_configured_names() {
        let a = Allowed::for_bind(
            "192.168.1.5:8080".parse().unwrap(),
            &["gcs.lab.example".into(), "proxy.example:443".into()],
        );
        assert!(a.host("192.168.1.5:8080"));
        assert!(a.host("gcs.lab.example:8080"));
        assert!(a.origin("https://proxy.example"));
        assert!(!a.host("localhost:8080"), "not bound to loopback");
        assert!(!a.host("192.168.1.6:8080"));
        assert!(!a.host("proxy.example:8080"));
        let any = Allowed::for_bind("0.0.0.0:8080".parse().unwrap(), &[]);
        assert!(
            any.host("10.1.2.3:8080") && any.host("[fe80::1]:8080") && any.host("localhost:8080")
        );
        assert!(!any.host("evil.example:8080"));
    }
}
