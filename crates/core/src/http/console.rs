//! The lab console: a page, its ES modules (`console.js`, which imports
//! the scan panel `scan.js` and the results view `results.js`) and one
//! style sheet, plain files
//! under `console/` built into the binary, so the daemon serves them on an
//! isolated lab network with nothing to install and nothing to build (no
//! CDN, no bundler). The page calls the same API as every other client.
//!
//! The files change only with the binary, so each carries an `ETag` of its
//! bytes and `Cache-Control: no-cache`: a browser revalidates on each load
//! (a 304 of no body on loopback) and never runs a stale script against a
//! newer daemon.

use axum::http::{header, HeaderMap, HeaderValue, StatusCode};
use axum::response::{IntoResponse, Response};
use std::hash::{Hash, Hasher};
use std::sync::LazyLock;

/// One built-in file and how it is served.
struct Asset {
    bytes: &'static [u8],
    content_type: &'static str,
    etag: LazyLock<HeaderValue>,
}

macro_rules! asset {
    ($file:literal, $content_type:literal) => {
        Asset {
            bytes: include_bytes!(concat!("console/", $file)),
            content_type: $content_type,
            etag: LazyLock::new(|| etag_of(include_bytes!(concat!("console/", $file)))),
        }
    };
}

static PAGE: Asset = asset!("index.html", "text/html; charset=utf-8");
static SCRIPT: Asset = asset!("console.js", "text/javascript; charset=utf-8");
static SCAN_SCRIPT: Asset = asset!("scan.js", "text/javascript; charset=utf-8");
static RESULTS_SCRIPT: Asset = asset!("results.js", "text/javascript; charset=utf-8");
static STYLE: Asset = asset!("console.css", "text/css; charset=utf-8");
static ICON: Asset = asset!("console.svg", "image/svg+xml");

/// A strong validator of `bytes`: the version (a new build may change a
/// file) and a hash of the bytes. Not cryptographic; it only tells a
/// browser's copy from this one.
fn etag_of(bytes: &[u8]) -> HeaderValue {
    let mut h = std::collections::hash_map::DefaultHasher::new();
    bytes.hash(&mut h);
    let tag = format!("\"{}-{:016x}\"", env!("CARGO_PKG_VERSION"), h.finish());
    HeaderValue::try_from(tag).unwrap_or_else(|_| HeaderValue::from_static("\"console\""))
}

fn serve(asset: &Asset, request: &HeaderMap) -> Response {
    let etag = asset.etag.clone();
    let cached = request.get_all(header::IF_NONE_MATCH).iter().any(|v| {
        v.as_bytes()
            .split(|&b| b == b',')
            .any(|t| t.trim_ascii() == etag.as_bytes())
    });
    let headers = [
        (header::ETAG, etag),
        (header::CACHE_CONTROL, HeaderValue::from_static("no-cache")),
    ];
    if cached {
        return (StatusCode::NOT_MODIFIED, headers).into_response();
    }
    (
        headers,
        [(
            header::CONTENT_TYPE,
            HeaderValue::from_static(asset.content_type),
        )],
        asset.bytes,
    )
        .into_response()
}

#[utoipa::path(
    get,
    path = "/",
    operation_id = "get_console",
    summary = "The lab console (an HTML page; it logs in with POST /v1/login where a token is configured).",
    security(()),
    responses(
        (status = 200, description = "The page.", body = String, content_type = "text/html"),
        (status = 304, description = "The browser's copy is current (`If-None-Match`)."),
    )
)]
pub async fn get_page(headers: HeaderMap) -> Response {
    serve(&PAGE, &headers)
}

#[utoipa::path(
    get,
    path = "/console.js",
    operation_id = "get_console_script",
    summary = "The console's script (an ES module).",
    security(()),
    responses(
        (status = 200, description = "JavaScript.", body = String, content_type = "text/javascript"),
        (status = 304, description = "The browser's copy is current (`If-None-Match`)."),
    )
)]
pub async fn get_script(headers: HeaderMap) -> Response {
    serve(&SCRIPT, &headers)
}

#[utoipa::path(
    get,
    path = "/scan.js",
    operation_id = "get_console_scan_script",
    summary = "The console's scan panel (an ES module `console.js` imports).",
    security(()),
    responses(
        (status = 200, description = "JavaScript.", body = String, content_type = "text/javascript"),
        (status = 304, description = "The browser's copy is current (`If-None-Match`)."),
    )
)]
pub async fn get_scan_script(headers: HeaderMap) -> Response {
    serve(&SCAN_SCRIPT, &headers)
}

#[utoipa::path(
    get,
    path = "/results.js",
    operation_id = "get_console_results_script",
    summary = "The console's results view (an ES module `console.js` imports).",
    security(()),
    responses(
        (status = 200, description = "JavaScript.", body = String, content_type = "text/javascript"),
        (status = 304, description = "The browser's copy is current (`If-None-Match`)."),
    )
)]
pub async fn get_results_script(headers: HeaderMap) -> Response {
    serve(&RESULTS_SCRIPT, &headers)
}

#[utoipa::path(
    get,
    path = "/console.css",
    operation_id = "get_console_style",
    summary = "The console's style sheet.",
    security(()),
    responses(
        (status = 200, description = "CSS.", body = String, content_type = "text/css"),
        (status = 304, description = "The browser's copy is current (`If-None-Match`)."),
    )
)]
pub async fn get_style(headers: HeaderMap) -> Response {
    serve(&STYLE, &headers)
}

#[utoipa::path(
    get,
    path = "/console.svg",
    operation_id = "get_console_icon",
    summary = "The console's icon.",
    security(()),
    responses(
        (status = 200, description = "SVG.", body = String, content_type = "image/svg+xml"),
        (status = 304, description = "The browser's copy is current (`If-None-Match`)."),
    )
)]
pub async fn get_icon(headers: HeaderMap) -> Response {
    serve(&ICON, &headers)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_asset_is_served_whole_then_revalidated_without_a_body() {
        let fresh = serve(&SCRIPT, &HeaderMap::new());
        assert_eq!(fresh.status(), StatusCode::OK);
        assert_eq!(
            fresh.headers()[header::CONTENT_TYPE],
            "text/javascript; charset=utf-8"
        );
        assert_eq!(fresh.headers()[header::CACHE_CONTROL], "no-cache");
        let etag = fresh.headers()[header::ETAG].clone();

        let mut again = HeaderMap::new();
        again.insert(header::IF_NONE_MATCH, etag);
        assert_eq!(serve(&SCRIPT, &again).status(), StatusCode::NOT_MODIFIED);
        // Another file's validator is no match.
        assert_eq!(serve(&STYLE, &again).status(), StatusCode::OK);
    }

    #[test]
    fn the_page_loads_its_script_and_style_from_files_not_inline() {
        let page = std::str::from_utf8(PAGE.bytes).unwrap();
        assert!(page.contains(r#"<script type="module" src="/console.js"></script>"#));
        assert!(page.contains(r#"<link rel="stylesheet" href="/console.css">"#));
        // The CSP (`default-src 'self'`) refuses inline script and style.
        assert_eq!(page.matches("<script").count(), 1);
        assert!(!page.contains("<style") && !page.contains("style="));
        let inline_handler = page
            .split_whitespace()
            .find(|w| w.starts_with("on") && w.contains("=\""));
        assert_eq!(inline_handler, None, "event handlers belong in console.js");
    }
}
