//! Browser safety (`docs/http-api.md`, "Browser safety"), held against the
//! real `serve`: what a page of another origin, a page on a rebound name
//! or a plain form can send is refused before it reaches the rig (and
//! starts nothing: the sessions and the capture slot stay empty), the
//! daemon's own pages and the command-line clients pass, every response
//! carries the restrictive headers, and a browser authenticates with a
//! session cookie instead of a token in a URL.

use crate::service_support::{self, run_cli_code, Server, QUICK_RIG};
use reqwest::header::HeaderMap;
use serde_json::Value;
use std::io::{Read, Write};

const JSON: &str = "application/json";

/// A request's status, headers and body (JSON where it is).
struct Answer {
    status: u16,
    headers: HeaderMap,
    body: Value,
}

impl Answer {
    fn header(&self, name: &str) -> Option<&str> {
        self.headers.get(name).map(|v| v.to_str().unwrap())
    }

    /// A refusal in the API's one error shape, with `code`, whose message
    /// mentions `mention`.
    fn assert_refused(&self, status: u16, code: &str, mention: &str, what: &str) {
        assert_eq!(self.status, status, "{what}: {}", self.body);
        assert_eq!(self.header("content-type"), Some(JSON), "{what}");
        assert_eq!(self.body["error"]["code"], code, "{what}: {}", self.body);
        let message = self.body["error"]["message"].as_str().unwrap_or("");
        assert!(
            message.contains(mention),
            "{what}: message {message:?} should mention {mention:?}"
        );
    }
}

/// `method path` with exactly `headers` besides the ones reqwest adds
/// (`Host` among them unless `headers` sets it), on a connection of its own.
async fn send(
    server: &Server,
    method: &str,
    path: &str,
    headers: &[(&str, &str)],
    body: &str,
) -> Answer {
    let mut req = reqwest::Client::new()
        .request(method.parse().unwrap(), server.url(path))
        .body(body.to_string());
    for &(name, value) in headers {
        req = req.header(name, value);
    }
    let r = req.send().await.expect("request");
    let status = r.status().as_u16();
    let headers = r.headers().clone();
    let text = r.text().await.expect("body");
    let body = serde_json::from_str(&text).unwrap_or(Value::String(text));
    Answer {
        status,
        headers,
        body,
    }
}

/// Nothing was started: no session on disk or in the list, no capture.
async fn assert_nothing_started(server: &Server, what: &str) {
    let (s, list) = server.get("/v1/sessions").await;
    assert_eq!(s, 200, "{list}");
    assert_eq!(list["sessions"], Value::Array(vec![]), "{what}");
    let (_, health) = server.get("/healthz").await;
    assert_eq!(health["capture"], Value::Null, "{what}: {health}");
    let on_disk = std::fs::read_dir(server.state_dir())
        .map(|d| d.count())
        .unwrap_or(0);
    assert_eq!(on_disk, 0, "{what}: a session directory was written");
}

/// `host:port` of the server's base URL.
fn authority(server: &Server) -> &str {
    server.base.strip_prefix("http://").unwrap()
}

fn port(server: &Server) -> &str {
    authority(server).rsplit_once(':').unwrap().1
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn pages_of_other_origins_and_sites_are_refused_and_start_nothing() {
    let _running = crate::beside_others();
    let server = Server::start(QUICK_RIG);
    let json = ("content-type", JSON);
    let refused: [(&[(&str, &str)], &str); 6] = [
        (
            &[json, ("origin", "http://evil.example")],
            "http://evil.example",
        ),
        // Same host, another port: another program's page.
        (
            &[json, ("origin", "http://127.0.0.1:1")],
            "http://127.0.0.1:1",
        ),
        (&[json, ("origin", "null")], "null"),
        (&[json, ("sec-fetch-site", "cross-site")], "cross-site"),
        (&[json, ("sec-fetch-site", "same-site")], "same-site"),
        // A form posted across sites, as a browser sends it.
        (
            &[
                ("content-type", "application/x-www-form-urlencoded"),
                ("origin", "http://evil.example"),
                ("sec-fetch-site", "cross-site"),
                ("sec-fetch-mode", "navigate"),
                ("sec-fetch-dest", "document"),
            ],
            "http://evil.example",
        ),
    ];
    for (headers, mention) in refused {
        for path in ["/v1/references", "/v1/scans"] {
            let a = send(&server, "POST", path, headers, "{}").await;
            a.assert_refused(
                403,
                "cross_site",
                mention,
                &format!("POST {path} {headers:?}"),
            );
        }
    }
    // Reading data from another site's script is refused too; following a
    // link to the daemon is not.
    let a = send(
        &server,
        "GET",
        "/v1/sessions",
        &[
            ("origin", "http://evil.example"),
            ("sec-fetch-site", "cross-site"),
            ("sec-fetch-mode", "cors"),
        ],
        "",
    )
    .await;
    a.assert_refused(403, "cross_site", "evil.example", "cross-site fetch");
    let a = send(
        &server,
        "GET",
        "/healthz",
        &[
            ("sec-fetch-site", "cross-site"),
            ("sec-fetch-mode", "navigate"),
            ("sec-fetch-dest", "document"),
        ],
        "",
    )
    .await;
    assert_eq!(a.status, 200, "a followed link: {}", a.body);
    assert_nothing_started(&server, "after the cross-site requests").await;

    // The daemon's own page: its origin is what it is reached as.
    let own = server.base.clone();
    let a = send(
        &server,
        "POST",
        "/v1/references",
        &[
            json,
            ("origin", own.as_str()),
            ("sec-fetch-site", "same-origin"),
        ],
        "",
    )
    .await;
    assert_eq!(a.status, 202, "same origin: {}", a.body);
    let id = a.body["id"].as_str().unwrap().to_string();
    // An address typed into the browser (`none`) passes the guard too:
    // the capture just started makes it busy.
    let a = send(
        &server,
        "POST",
        "/v1/scans",
        &[json, ("sec-fetch-site", "none")],
        "",
    )
    .await;
    a.assert_refused(409, "busy", &id, "Sec-Fetch-Site: none");
    let ev = server.follow(&id, |_, _| true).await;
    assert_eq!(service_support::final_status(&ev)["state"], "completed");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn only_the_listening_address_and_the_configured_names_are_answered() {
    let _running = crate::beside_others();
    let server = Server::start_with_server_table(r#"allowed_hosts = ["LabPC.local"]"#, QUICK_RIG);
    let port = port(&server).to_string();
    for host in [
        format!("127.0.0.1:{port}"),
        format!("localhost:{port}"),
        format!("[::1]:{port}"),
        format!("labpc.local:{port}"),
    ] {
        let a = send(&server, "GET", "/healthz", &[("host", host.as_str())], "").await;
        assert_eq!(a.status, 200, "Host {host}: {}", a.body);
    }
    // A page on a name rebound to 127.0.0.1 is same-origin to the browser,
    // so its Origin matches its Host: only the Host gives it away.
    for host in [
        format!("rebound.example:{port}"),
        format!("labpc.local.evil.example:{port}"),
        "labpc.local".to_string(),
        format!("127.0.0.1:{}", port.parse::<u16>().unwrap().wrapping_add(1)),
        "not a host".to_string(),
    ] {
        let a = send(
            &server,
            "GET",
            "/v1/sessions",
            &[("host", host.as_str())],
            "",
        )
        .await;
        a.assert_refused(421, "unknown_host", &host, &format!("GET, Host {host}"));
        let origin = format!("http://{host}");
        let headers = [
            ("host", host.as_str()),
            ("origin", origin.as_str()),
            ("content-type", JSON),
        ];
        let a = send(&server, "POST", "/v1/references", &headers, "{}").await;
        a.assert_refused(421, "unknown_host", &host, &format!("POST, Host {host}"));
    }
    assert_nothing_started(&server, "after the rebound requests").await;

    // HTTP/1.0 without a Host (no browser sends that) is answered.
    let mut conn = std::net::TcpStream::connect(authority(&server)).unwrap();
    conn.write_all(b"GET /healthz HTTP/1.0\r\n\r\n").unwrap();
    let mut reply = String::new();
    conn.read_to_string(&mut reply).unwrap();
    let status_line = reply.lines().next().unwrap_or("");
    assert!(
        status_line.starts_with("HTTP/1.") && status_line.contains(" 200 "),
        "{reply}"
    );
}

#[test]
fn an_allowed_host_that_is_no_host_stops_the_start() {
    let _running = crate::beside_others();
    let dir = tempfile::tempdir().unwrap();
    let cfg = dir.path().join("bad.toml");
    std::fs::write(
        &cfg,
        "[server]\nallowed_hosts = [\"http://labpc.local/\"]\n",
    )
    .unwrap();
    let (code, _, stderr) = run_cli_code(
        &[
            "serve",
            "--listen",
            "127.0.0.1:0",
            "--config",
            cfg.to_str().unwrap(),
        ],
        dir.path(),
    );
    assert_ne!(code, Some(0), "{stderr}");
    assert!(
        stderr.contains("server.allowed_hosts") && stderr.contains("http://labpc.local/"),
        "{stderr}"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn every_post_must_declare_a_json_body_even_an_empty_one() {
    let _running = crate::beside_others();
    let server = Server::start(QUICK_RIG);
    for (content_type, body) in [
        (None, ""),
        (None, "{}"),
        (Some("text/plain"), "{}"),
        (Some("application/x-www-form-urlencoded"), ""),
        (Some("multipart/form-data; boundary=x"), ""),
    ] {
        for path in [
            "/v1/references",
            "/v1/scans",
            "/v1/scans/x/cancel",
            "/v1/login",
        ] {
            let headers: Vec<(&str, &str)> = content_type
                .iter()
                .map(|&ct| ("content-type", ct))
                .collect();
            let what = format!("POST {path} {content_type:?} {body:?}");
            let a = send(&server, "POST", path, &headers, body).await;
            a.assert_refused(415, "unsupported_media_type", "application/json", &what);
        }
    }
    assert_nothing_started(&server, "after the bodies without a JSON type").await;
    // Wrong routes and methods are still named as such.
    let a = send(&server, "POST", "/healthz", &[], "").await;
    a.assert_refused(405, "method_not_allowed", "/healthz", "POST /healthz");
    let a = send(&server, "POST", "/v2/nothing", &[], "").await;
    a.assert_refused(404, "not_found", "/v2/nothing", "POST /v2/nothing");
    // Parameters are allowed, and an empty JSON body is `{}`.
    let a = send(
        &server,
        "POST",
        "/v1/references",
        &[("content-type", "application/json; charset=utf-8")],
        "",
    )
    .await;
    assert_eq!(a.status, 202, "{}", a.body);
    let id = a.body["id"].as_str().unwrap().to_string();
    server.follow(&id, |_, _| true).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn every_response_carries_the_restrictive_browser_headers() {
    let _running = crate::beside_others();
    let server = Server::start(QUICK_RIG);
    let answers = [
        (
            "GET /healthz",
            send(&server, "GET", "/healthz", &[], "").await,
        ),
        (
            "GET /openapi.json",
            send(&server, "GET", "/openapi.json", &[], "").await,
        ),
        (
            "GET /nothing (404)",
            send(&server, "GET", "/nothing", &[], "").await,
        ),
        (
            "POST without type (415)",
            send(&server, "POST", "/v1/scans", &[], "").await,
        ),
        (
            "foreign origin (403)",
            send(
                &server,
                "GET",
                "/healthz",
                &[("origin", "http://evil.example")],
                "",
            )
            .await,
        ),
        (
            "foreign host (421)",
            send(&server, "GET", "/healthz", &[("host", "evil.example")], "").await,
        ),
    ];
    for (what, a) in &answers {
        let csp = a
            .header("content-security-policy")
            .unwrap_or_else(|| panic!("{what}: no CSP"));
        let directives: Vec<&str> = csp.split(';').map(str::trim).collect();
        for wanted in [
            "default-src 'self'",
            "frame-ancestors 'none'",
            "object-src 'none'",
        ] {
            assert!(
                directives.contains(&wanted),
                "{what}: CSP {csp:?} lacks {wanted:?}"
            );
        }
        // Nothing may widen it: no inline script, no eval, no other source.
        for loose in ["'unsafe-inline'", "'unsafe-eval'", "*", "http:", "data:"] {
            assert!(
                !csp.split_whitespace().any(|w| w == loose),
                "{what}: CSP {csp:?} has {loose}"
            );
        }
        assert_eq!(
            a.header("x-content-type-options"),
            Some("nosniff"),
            "{what}"
        );
        assert_eq!(a.header("referrer-policy"), Some("no-referrer"), "{what}");
        assert_eq!(a.header("x-frame-options"), Some("DENY"), "{what}");
        assert_eq!(a.header("access-control-allow-origin"), None, "{what}");
    }
    assert_eq!(
        answers.map(|(_, a)| a.status),
        [200, 200, 404, 415, 403, 421]
    );
}

/// The `name=value` a `Set-Cookie` sets, and its attributes, lower-cased.
fn cookie(set_cookie: &str) -> (String, Vec<String>) {
    let mut parts = set_cookie.split(';').map(str::trim);
    let pair = parts.next().unwrap().to_string();
    (pair, parts.map(str::to_ascii_lowercase).collect())
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_browser_logs_in_for_a_session_cookie_and_never_puts_the_token_in_a_url() {
    let _running = crate::beside_others();
    const TOKEN: &str = "correct-horse-battery-staple";
    let dir = tempfile::tempdir().unwrap();
    let token_file = dir.path().join("token");
    std::fs::write(&token_file, format!("{TOKEN}\n")).unwrap();
    let server_lines = format!(
        "bearer_token_file = {:?}\n",
        token_file.display().to_string()
    );
    let mut server = Server::start_with_server_table(&server_lines, QUICK_RIG);
    let json = ("content-type", JSON);

    let a = send(
        &server,
        "POST",
        "/v1/login",
        &[json],
        r#"{"token": "wrong-horse-battery-staple"}"#,
    )
    .await;
    a.assert_refused(401, "unauthorized", "wrong token", "wrong token");
    assert_eq!(a.header("www-authenticate"), Some("Bearer"));
    assert_eq!(a.header("set-cookie"), None);
    let a = send(&server, "POST", "/v1/login", &[json], "").await;
    a.assert_refused(422, "invalid_field", "token", "login without a token");

    // Never from the query string, under any of the usual names.
    for query in [
        "token",
        "access_token",
        "bearer_token",
        "session",
        "scatterscan_session",
    ] {
        let path = format!("/v1/sessions?{query}={TOKEN}");
        let a = send(&server, "GET", &path, &[], "").await;
        a.assert_refused(401, "unauthorized", "Bearer", &path);
    }

    let login_body = format!(r#"{{"token": "{TOKEN}"}}"#);
    let a = send(&server, "POST", "/v1/login", &[json], &login_body).await;
    assert_eq!(a.status, 204, "{}", a.body);
    let (pair, attributes) = cookie(a.header("set-cookie").expect("Set-Cookie"));
    let (name, value) = pair.split_once('=').unwrap();
    assert_eq!(name, "scatterscan_session");
    assert!(
        value.len() >= 32 && !value.contains(TOKEN) && !TOKEN.contains(value),
        "{pair}"
    );
    for wanted in ["httponly", "samesite=strict", "path=/"] {
        assert!(
            attributes.iter().any(|a| a == wanted),
            "{attributes:?} lacks {wanted}"
        );
    }
    // Plain HTTP: a `Secure` cookie would never come back.
    assert!(!attributes.iter().any(|a| a == "secure"), "{attributes:?}");
    // A second login is another session.
    let again = send(&server, "POST", "/v1/login", &[json], &login_body).await;
    assert_ne!(cookie(again.header("set-cookie").unwrap()).0, pair);

    let with_cookie = [("cookie", pair.as_str())];
    let a = send(&server, "GET", "/v1/sessions", &with_cookie, "").await;
    assert_eq!(a.status, 200, "the cookie authorises a GET: {}", a.body);
    let a = send(&server, "GET", "/v1/sessions", &[], "").await;
    a.assert_refused(401, "unauthorized", "/v1/login", "no credentials");
    let forged = [(
        "cookie",
        "scatterscan_session=0000000000000000000000000000000000000000000000000000000000000000",
    )];
    let a = send(&server, "GET", "/v1/sessions", &forged, "").await;
    assert_eq!(a.status, 401, "a made-up session: {}", a.body);

    // A capture started from the page, followed as an EventSource does it:
    // the cookie, no header of its own.
    let own = server.base.clone();
    let a = send(
        &server,
        "POST",
        "/v1/references",
        &[json, ("cookie", pair.as_str()), ("origin", own.as_str())],
        "",
    )
    .await;
    assert_eq!(a.status, 202, "{}", a.body);
    let id = a.body["id"].as_str().unwrap().to_string();
    let mut cookie_only = reqwest::header::HeaderMap::new();
    cookie_only.insert("cookie", pair.parse().unwrap());
    server.client = reqwest::Client::builder()
        .default_headers(cookie_only)
        .build()
        .unwrap();
    let ev = server.follow(&id, |_, _| true).await;
    assert_eq!(service_support::final_status(&ev)["state"], "completed");

    let a = send(
        &server,
        "POST",
        "/v1/logout",
        &[json, ("cookie", pair.as_str())],
        "",
    )
    .await;
    assert_eq!(a.status, 204, "{}", a.body);
    let (cleared, attributes) = cookie(a.header("set-cookie").expect("Set-Cookie"));
    assert_eq!(cleared, "scatterscan_session=");
    assert!(
        attributes.iter().any(|a| a == "max-age=0"),
        "{attributes:?}"
    );
    let a = send(&server, "GET", "/v1/sessions", &with_cookie, "").await;
    a.assert_refused(401, "unauthorized", "log in again", "after logout");
    let a = send(
        &server,
        "GET",
        &format!("/v1/scans/{id}/events"),
        &with_cookie,
        "",
    )
    .await;
    assert_eq!(a.status, 401, "events after logout: {}", a.body);
    // The bearer token itself still works.
    let bearer = format!("Bearer {TOKEN}");
    let a = send(
        &server,
        "GET",
        "/v1/sessions",
        &[("authorization", bearer.as_str())],
        "",
    )
    .await;
    assert_eq!(a.status, 200, "{}", a.body);

    // Sessions end with the daemon: the next one's cookies are its own.
    let still_live = cookie(again.header("set-cookie").unwrap()).0;
    drop(server);
    let server = Server::start_with_server_table(&server_lines, QUICK_RIG);
    let a = send(
        &server,
        "GET",
        "/v1/sessions",
        &[("cookie", still_live.as_str())],
        "",
    )
    .await;
    assert_eq!(a.status, 401, "a cookie of the previous daemon: {}", a.body);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_openapi_document_states_every_browser_refusal() {
    let _running = crate::beside_others();
    let server = Server::start(QUICK_RIG);
    let (s, doc) = server.get("/openapi.json").await;
    assert_eq!(s, 200);
    let mut posts = 0;
    for (path, item) in doc["paths"].as_object().unwrap() {
        for (method, op) in item.as_object().unwrap() {
            let responses = &op["responses"];
            let mut wanted = vec!["403", "421"];
            if method == "post" {
                posts += 1;
                wanted.push("415");
            }
            for status in wanted {
                assert_eq!(
                    responses[status]["content"][JSON]["schema"]["$ref"],
                    "#/components/schemas/ErrorBody",
                    "{method} {path} does not state its {status}"
                );
            }
        }
    }
    assert!(posts >= 7, "{posts} POST operations");
    let session = &doc["components"]["securitySchemes"]["session"];
    assert_eq!(
        (
            session["type"].as_str(),
            session["in"].as_str(),
            session["name"].as_str()
        ),
        (Some("apiKey"), Some("cookie"), Some("scatterscan_session"))
    );
}
