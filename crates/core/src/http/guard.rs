//! Browser safety: what a web page open on the lab PC must not make the
//! daemon do. Any page may send "simple" requests (a form post, a `fetch`
//! in `no-cors` mode) to the loopback API without a CORS preflight, and a
//! page on a name its owner rebinds to 127.0.0.1 is even same-origin to
//! the browser. So, before any route sees a request:
//!
//! - its `Host` must be a name the daemon is reached as ([`HostPolicy`]):
//!   a rebound name is not, whatever address it resolves to (421);
//! - it must not come from a page of another origin (`Origin`,
//!   `Sec-Fetch-Site`; 403);
//! - a request that changes state must declare a JSON body, even an empty
//!   one ([`require_json`]; 415): no page can send that content type to
//!   another origin without a preflight, which the daemon never grants;
//! - every response forbids framing, sniffing and foreign resources
//!   ([`security_headers`]).
//!
//! `docs/http-api.md`, "Browser safety", says the same for clients.

use super::error::ApiError;
use crate::authority::{Authority, HostName};
use axum::extract::{Request, State};
use axum::http::{header, HeaderMap, HeaderName, HeaderValue, Method, StatusCode};
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};
use std::net::SocketAddr;
use std::sync::Arc;

/// The hosts the daemon answers for: the address it listens on, the
/// loopback names where that is loopback, and `server.allowed_hosts`.
#[derive(Debug, Clone)]
pub struct HostPolicy {
    /// The bound address (never port 0).
    listener: SocketAddr,
    /// `server.allowed_hosts`; one without a port means the listener's.
    configured: Vec<Authority>,
}

impl HostPolicy {
    pub fn new(listener: SocketAddr, configured: Vec<Authority>) -> HostPolicy {
        HostPolicy {
            listener,
            configured,
        }
    }

    /// Whether `host` is a name this daemon is reached as. Any address
    /// literal of a wildcard listener is: it is one of the machine's
    /// addresses (which may change with DHCP), and rebinding needs a name.
    pub fn allows(&self, host: &Authority) -> bool {
        let port = host.effective_port();
        let own_ip = self.listener.ip();
        let reaches_listener = port == self.listener.port()
            && match &host.host {
                HostName::Ip(ip) => {
                    own_ip.is_unspecified()
                        || *ip == own_ip
                        || (own_ip.is_loopback() && ip.is_loopback())
                }
                HostName::Name(name) => {
                    name == "localhost" && (own_ip.is_loopback() || own_ip.is_unspecified())
                }
            };
        reaches_listener
            || self
                .configured
                .iter()
                .any(|c| c.host == host.host && c.port.unwrap_or(self.listener.port()) == port)
    }

    /// `Ok` for a request a page of another site did not send, to a host
    /// this daemon answers for.
    pub fn check(&self, method: &Method, headers: &HeaderMap) -> Result<(), ApiError> {
        let reached_as = self.reached_as(headers)?;
        refuse_foreign_origin(self, headers, reached_as.as_ref())?;
        refuse_cross_site_fetch(method, headers)
    }

    /// The request's `Host`, refused unless [`HostPolicy::allows`] it.
    /// Without one (HTTP/1.0) it passes: every browser sends one, so such
    /// a request cannot come from a rebound page.
    fn reached_as(&self, headers: &HeaderMap) -> Result<Option<Authority>, ApiError> {
        let mut reached_as = None;
        for value in headers.get_all(header::HOST) {
            let text = String::from_utf8_lossy(value.as_bytes());
            match Authority::parse(&text) {
                Some(host) if self.allows(&host) => reached_as = Some(host),
                _ => {
                    return Err(ApiError::new(
                        StatusCode::MISDIRECTED_REQUEST,
                        "unknown_host",
                        format!(
                            "this daemon does not answer for Host {text:?}: only for the \
                             address it listens on ({}) and `server.allowed_hosts`",
                            self.listener
                        ),
                    ))
                }
            }
        }
        Ok(reached_as)
    }
}

/// A page's origin must be the one the daemon is reached as: the scheme is
/// `http` and its host and port are the request's `Host` (or, without a
/// `Host`, one the policy allows). `Origin: null` (a sandboxed page, a
/// redirect across sites) is foreign.
fn refuse_foreign_origin(
    policy: &HostPolicy,
    headers: &HeaderMap,
    reached_as: Option<&Authority>,
) -> Result<(), ApiError> {
    for value in headers.get_all(header::ORIGIN) {
        let origin = String::from_utf8_lossy(value.as_bytes());
        let own = origin
            .strip_prefix("http://")
            .and_then(Authority::parse)
            .is_some_and(|o| match reached_as {
                Some(host) => o.same_as(host),
                None => policy.allows(&o),
            });
        if !own {
            return Err(cross_site(format!(
                "a request from a page of another origin ({origin}) is refused: only the \
                 daemon's own pages may call it"
            )));
        }
    }
    Ok(())
}

/// `Sec-Fetch-Site` is what the browser says of the page sending the
/// request, also where it sends no `Origin`. `same-site` is refused too:
/// another port of the same host is another program. A link followed to a
/// page of the daemon is let through (nothing it reads goes back to the
/// linking page, and `GET`s change nothing).
fn refuse_cross_site_fetch(method: &Method, headers: &HeaderMap) -> Result<(), ApiError> {
    let site = headers.get("sec-fetch-site").map(HeaderValue::as_bytes);
    let from_elsewhere = matches!(site, Some(b"cross-site" | b"same-site"));
    if from_elsewhere && !is_top_level_navigation(method, headers) {
        let site = String::from_utf8_lossy(site.unwrap_or_default());
        return Err(cross_site(format!(
            "a request from a page of another site (Sec-Fetch-Site: {site}) is refused: only \
             the daemon's own pages may call it"
        )));
    }
    Ok(())
}

fn is_top_level_navigation(method: &Method, headers: &HeaderMap) -> bool {
    let is = |name: &str, value: &[u8]| headers.get(name).map(HeaderValue::as_bytes) == Some(value);
    matches!(*method, Method::GET | Method::HEAD)
        && is("sec-fetch-mode", b"navigate")
        && is("sec-fetch-dest", b"document")
}

fn cross_site(message: String) -> ApiError {
    ApiError::new(StatusCode::FORBIDDEN, "cross_site", message)
}

/// Every request: [`HostPolicy::check`].
pub async fn refuse_foreign(
    State(policy): State<Arc<HostPolicy>>,
    req: Request,
    next: Next,
) -> Response {
    match policy.check(req.method(), req.headers()) {
        Ok(()) => next.run(req).await,
        Err(e) => e.into_response(),
    }
}

/// `Ok` where `headers` declare a JSON body: `application/json` (or a
/// `+json` type), parameters such as `charset` allowed. A missing content
/// type is refused even for an empty body: it is what a cross-site form
/// or `no-cors` fetch can send.
pub fn check_json_content_type(headers: &HeaderMap) -> Result<(), ApiError> {
    let unsupported = |message: String| {
        ApiError::new(
            StatusCode::UNSUPPORTED_MEDIA_TYPE,
            "unsupported_media_type",
            message,
        )
    };
    let Some(value) = headers.get(header::CONTENT_TYPE) else {
        return Err(unsupported(
            "this request needs `Content-Type: application/json`, also with an empty body".into(),
        ));
    };
    let value = String::from_utf8_lossy(value.as_bytes()).to_ascii_lowercase();
    let essence = value.split(';').next().unwrap_or("").trim();
    if essence == "application/json"
        || (essence.starts_with("application/") && essence.ends_with("+json"))
    {
        Ok(())
    } else {
        Err(unsupported(format!(
            "request body must be application/json, not {essence:?}"
        )))
    }
}

/// Every route's requests of a method that may change state (all but
/// `GET`, `HEAD`, `OPTIONS`, `TRACE`): [`check_json_content_type`].
pub async fn require_json(req: Request, next: Next) -> Response {
    if !req.method().is_safe() {
        if let Err(e) = check_json_content_type(req.headers()) {
            return e.into_response();
        }
    }
    next.run(req).await
}

/// Sent with every response. The policy allows the daemon's own scripts,
/// styles and images only (no inline script, no `eval`), and no framing.
const SECURITY_HEADERS: [(HeaderName, &str); 5] = [
    (
        header::CONTENT_SECURITY_POLICY,
        "default-src 'self'; object-src 'none'; base-uri 'none'; form-action 'self'; \
         frame-ancestors 'none'",
    ),
    (header::X_CONTENT_TYPE_OPTIONS, "nosniff"),
    (header::REFERRER_POLICY, "no-referrer"),
    (header::X_FRAME_OPTIONS, "DENY"),
    // Another site's page cannot even embed a response (`<img>`, `<script>`).
    (
        HeaderName::from_static("cross-origin-resource-policy"),
        "same-origin",
    ),
];

pub async fn security_headers(req: Request, next: Next) -> Response {
    let mut resp = next.run(req).await;
    let headers = resp.headers_mut();
    for (name, value) in SECURITY_HEADERS {
        headers.insert(name, HeaderValue::from_static(value));
    }
    resp
}

#[cfg(test)]
mod tests {
    use super::*;

    fn host(text: &str) -> Authority {
        Authority::parse(text).unwrap_or_else(|| panic!("{text:?} should parse"))
    }

    fn loopback_policy() -> HostPolicy {
        HostPolicy::new("127.0.0.1:7878".parse().unwrap(), vec![host("labpc.local")])
    }

    #[test]
    fn a_loopback_listener_answers_for_its_names_and_the_configured_ones() {
        let p = loopback_policy();
        for ok in [
            "127.0.0.1:7878",
            "localhost:7878",
            "[::1]:7878",
            "labpc.local:7878",
        ] {
            assert!(p.allows(&host(ok)), "{ok}");
        }
        for refused in [
            "127.0.0.1:7879",
            "localhost",
            "evil.example:7878",
            "labpc.local",
            "192.168.1.20:7878",
        ] {
            assert!(!p.allows(&host(refused)), "{refused}");
        }
    }

    #[test]
    fn a_wildcard_listener_answers_for_any_address_but_only_named_hosts() {
        let p = HostPolicy::new("0.0.0.0:7878".parse().unwrap(), vec![host("proxy.lab:80")]);
        assert!(p.allows(&host("192.168.1.20:7878")));
        assert!(p.allows(&host("localhost:7878")));
        assert!(p.allows(&host("proxy.lab")));
        assert!(!p.allows(&host("proxy.lab:7878")));
        assert!(!p.allows(&host("rebound.example:7878")));
    }

    fn headers(pairs: &[(&'static str, &'static str)]) -> HeaderMap {
        pairs
            .iter()
            .map(|&(n, v)| (HeaderName::from_static(n), HeaderValue::from_static(v)))
            .collect()
    }

    #[test]
    fn only_the_origin_the_daemon_is_reached_as_may_call_it() {
        let p = loopback_policy();
        let status = |method: Method, pairs: &[(&'static str, &'static str)]| {
            p.check(&method, &headers(pairs))
                .map_err(|e| e.status.as_u16())
        };
        assert_eq!(status(Method::POST, &[]), Ok(()));
        let own = [
            ("host", "localhost:7878"),
            ("origin", "http://localhost:7878"),
        ];
        assert_eq!(status(Method::POST, &own), Ok(()));
        for foreign in [
            "http://evil.example",
            "http://127.0.0.1:7878",
            "https://localhost:7878",
            "null",
        ] {
            let h = HeaderMap::from_iter([
                (header::HOST, HeaderValue::from_static("localhost:7878")),
                (header::ORIGIN, HeaderValue::from_static(foreign)),
            ]);
            assert_eq!(
                p.check(&Method::POST, &h).map_err(|e| e.status.as_u16()),
                Err(403),
                "{foreign}"
            );
        }
        assert_eq!(
            status(Method::GET, &[("host", "evil.example:7878")]),
            Err(421)
        );
        assert_eq!(
            status(Method::POST, &[("sec-fetch-site", "same-site")]),
            Err(403)
        );
        assert_eq!(
            status(Method::POST, &[("sec-fetch-site", "same-origin")]),
            Ok(())
        );
        let navigation = [
            ("sec-fetch-site", "cross-site"),
            ("sec-fetch-mode", "navigate"),
            ("sec-fetch-dest", "document"),
        ];
        assert_eq!(status(Method::GET, &navigation), Ok(()));
        assert_eq!(status(Method::POST, &navigation), Err(403));
    }

    #[test]
    fn json_bodies_must_say_so() {
        let ct = |v: &'static str| headers(&[("content-type", v)]);
        assert!(check_json_content_type(&ct("application/json; charset=utf-8")).is_ok());
        assert!(check_json_content_type(&ct("Application/JSON")).is_ok());
        assert!(check_json_content_type(&ct("application/merge-patch+json")).is_ok());
        for refused in [
            "text/plain",
            "application/x-www-form-urlencoded",
            "multipart/form-data",
            "text/x+json",
        ] {
            assert!(check_json_content_type(&ct(refused)).is_err(), "{refused}");
        }
        assert!(check_json_content_type(&HeaderMap::new()).is_err());
    }
}
