//! The lab console (`GET /`) in a real browser: headless Chromium driven
//! through chromedriver (WebDriver, the `fantoccini` client) against the
//! real `serve` on the simulated rig, at the issue's ROI of 256 pixels.
//! The live view must update, paint saturated pixels where the scene
//! saturates and none where it does not, a pattern shown from the page
//! must reach the projector (the simulated camera sees it), every control
//! must be reachable by keyboard, a capture started from the page must
//! show its progress, take the camera over (the live view says so) and
//! cancel, and the browser log must stay free of errors. Screenshots land in `target/console-screenshots/` for a person
//! to look at.

// The live view's aids (gain, pattern region, focus plot), seconds long.
mod live_aids;
// The scan panel's test, named to sort after this file's short tests
// (libtest starts tests in name order; see main.rs).
mod workflow;

use crate::service_support::Server;
use crate::skip_support;
use fantoccini::elements::Element;
use fantoccini::wd::WebDriverCompatibleCommand;
use fantoccini::{Client, ClientBuilder, Locator};
use serde_json::{json, Value};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

/// The simulated rig with the default ROI (256) and margin, on the virtual
/// clock: exposures take no wall time, so latency is the daemon's and the
/// browser's own.
const CONFIG: &str = r#"
[capture]
# A capture cancelled once it shows a frame leaves a session (an adaptive
# one cancelled while it meters leaves none: tests/service/exposures.rs).
bracket = "fixed"

[sim]
clock = "virtual"
"#;

/// What a step of the page may take before the test gives up on it.
pub(crate) const STEP: Duration = Duration::from_secs(10);

/// How long the live view may take for the frames a test waits for before
/// the test calls it stopped. Its rate is measured, not asserted: 4 frames
/// a second on a quiet machine, about 1 beside other builds (load 14).
const LIVE_STALL: Duration = Duration::from_secs(30);

/// WebDriver's code for the Tab key.
pub(crate) const TAB: &str = "\u{E004}";
pub(crate) const ENTER: &str = "\u{E007}";

/// Every control of the console a person must reach by keyboard.
const CONTROLS: [&str; 13] = [
    "exposure-ms",
    "exposure-slider",
    "gain",
    "overlays",
    "show-roi",
    "live-toggle",
    "pattern-id",
    "show-pattern",
    "aid-crosshair",
    "aid-grid",
    "scan-label",
    "start-reference",
    "start-scan",
];

fn installed(env: &str, default: &str) -> Option<PathBuf> {
    let path = std::env::var_os(env)
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from(default));
    path.is_file().then_some(path)
}

/// Chromium and chromedriver (`CHROMIUM`, `CHROMEDRIVER` or Debian's
/// paths), or `None` after skipping `what` (a failure under CI).
pub(crate) fn browser_binaries(what: &str) -> Option<(PathBuf, PathBuf)> {
    match (
        installed("CHROMIUM", "/usr/bin/chromium"),
        installed("CHROMEDRIVER", "/usr/bin/chromedriver"),
    ) {
        (Some(chromium), Some(chromedriver)) => Some((chromium, chromedriver)),
        _ => {
            skip_support::skip(
                what,
                "chromium or chromedriver is not installed (Debian: chromium chromium-driver)",
            );
            None
        }
    }
}

/// Where the screenshots go: beside the test build, kept after the run.
fn screenshot_dir() -> PathBuf {
    let dir = Path::new(env!("CARGO_TARGET_TMPDIR"))
        .parent()
        .expect("the target directory")
        .join("console-screenshots");
    std::fs::create_dir_all(&dir).expect("create the screenshot directory");
    dir
}

/// chromedriver on a port of its own, and a headless Chromium session on it.
pub(crate) struct Browser {
    pub(crate) client: Client,
    driver: Child,
}

impl Drop for Browser {
    fn drop(&mut self) {
        // Ending chromedriver ends the browser it started.
        let _ = self.driver.kill();
        let _ = self.driver.wait();
    }
}

impl Browser {
    pub(crate) async fn start(chromium: &Path, chromedriver: &Path) -> Browser {
        let port = {
            let probe = std::net::TcpListener::bind("127.0.0.1:0").expect("a free port");
            probe.local_addr().unwrap().port()
        };
        let driver = Command::new(chromedriver)
            .arg(format!("--port={port}"))
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .expect("spawn chromedriver");
        let mut caps = serde_json::Map::new();
        caps.insert(
            "goog:chromeOptions".into(),
            json!({
                "binary": chromium,
                // No sandbox: CI runs as root in a container.
                "args": ["--headless=new", "--no-sandbox", "--disable-gpu",
                         "--disable-dev-shm-usage", "--window-size=1500,1000",
                         "--force-device-scale-factor=1"],
            }),
        );
        caps.insert("goog:loggingPrefs".into(), json!({ "browser": "ALL" }));
        let connector = hyper_util::client::legacy::connect::HttpConnector::new();
        let url = format!("http://127.0.0.1:{port}");
        let deadline = Instant::now() + STEP;
        let client = loop {
            match ClientBuilder::new(connector.clone())
                .capabilities(caps.clone())
                .connect(&url)
                .await
            {
                Ok(client) => break client,
                // chromedriver is still starting.
                Err(_) if Instant::now() < deadline => {
                    tokio::time::sleep(Duration::from_millis(100)).await;
                }
                Err(e) => panic!("chromedriver at {url} did not start a browser: {e}"),
            }
        };
        Browser { client, driver }
    }

    pub(crate) async fn by_id(&self, id: &str) -> Element {
        self.client
            .find(Locator::Id(id))
            .await
            .unwrap_or_else(|e| panic!("#{id}: {e}"))
    }

    async fn data(&self, id: &str, key: &str) -> Option<String> {
        self.by_id(id).await.attr(key).await.expect("attribute")
    }

    pub(crate) async fn text(&self, id: &str) -> String {
        self.by_id(id).await.text().await.expect("text")
    }

    /// The live frame's `seq`, or 0 before the first.
    async fn live_seq(&self) -> u64 {
        self.data("live-image", "data-seq")
            .await
            .and_then(|s| s.parse().ok())
            .unwrap_or(0)
    }

    /// A number the live view publishes on its image (`data-...`).
    async fn live_figure(&self, key: &str) -> f64 {
        self.data("live-image", key)
            .await
            .and_then(|s| s.parse().ok())
            .unwrap_or(f64::NAN)
    }

    /// Wait for the frames taken after now, the first of which may have
    /// been asked for before; their `data-` figure `key`, once `frames`
    /// have been seen.
    async fn next_frames(&self, frames: usize, key: &str) -> Vec<f64> {
        let mut seen = Vec::new();
        // The request in flight may predate the change the caller made.
        let mut last = self.live_seq().await + 1;
        let deadline = Instant::now() + LIVE_STALL;
        while seen.len() < frames {
            assert!(
                Instant::now() < deadline,
                "the live view stopped at frame {last}: {:?}",
                self.text("live-status").await
            );
            let seq = self.live_seq().await;
            if seq > last {
                last = seq;
                seen.push(self.live_figure(key).await);
            }
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
        seen
    }

    pub(crate) async fn wait_for_text(&self, id: &str, want: &str) {
        let deadline = Instant::now() + STEP;
        loop {
            let text = self.text(id).await;
            if text.contains(want) {
                return;
            }
            assert!(
                Instant::now() < deadline,
                "#{id} reads {text:?}, not {want:?}"
            );
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
    }

    async fn set_exposure_ms(&self, ms: u32) {
        let input = self.by_id("exposure-ms").await;
        input.clear().await.expect("clear");
        // Tab away: the page acts on `change`.
        input.send_keys(&format!("{ms}{TAB}")).await.expect("type");
    }

    pub(crate) async fn save_screenshot(&self, name: &str) -> PathBuf {
        // No focus ring on whatever the test typed into last.
        self.client
            .execute("document.activeElement.blur();", vec![])
            .await
            .expect("blur");
        let png = self.client.screenshot().await.expect("screenshot");
        let path = screenshot_dir().join(name);
        std::fs::write(&path, png).expect("write screenshot");
        eprintln!("screenshot: {}", path.display());
        path
    }

    /// Assert that the browser logged no error since the last look at its
    /// log, apart from those whose message `handled` accepts: refusals
    /// the page expects and handles, which Chromium logs all the same.
    pub(crate) async fn assert_no_errors_but(&self, handled: impl Fn(&str) -> bool) {
        let errors: Vec<Value> = self
            .log()
            .await
            .into_iter()
            .filter(|e| {
                e["level"] == "SEVERE" && !handled(e["message"].as_str().unwrap_or_default())
            })
            .collect();
        assert!(errors.is_empty(), "the browser logged errors: {errors:#?}");
    }

    /// Navigate to `url`.
    pub(crate) async fn goto(&self, url: &str) {
        self.client.goto(url).await.expect("open the page");
    }

    /// End the browser session (chromedriver then ends Chromium).
    pub(crate) async fn close(&self) {
        self.client
            .clone()
            .close()
            .await
            .expect("close the browser");
    }

    /// Assert that the browser logged no error since the last look.
    pub(crate) async fn assert_no_errors(&self) {
        self.assert_no_errors_but(|_| false).await;
    }

    /// The browser's log since the last call (chromedriver's `se/log`).
    async fn log(&self) -> Vec<Value> {
        match self
            .client
            .issue_cmd(BrowserLog)
            .await
            .expect("browser log")
        {
            Value::Array(entries) => entries,
            other => panic!("browser log: {other}"),
        }
    }
}

/// chromedriver's `POST /session/{id}/se/log` for the browser's console.
#[derive(Debug)]
struct BrowserLog;

impl WebDriverCompatibleCommand for BrowserLog {
    fn endpoint(
        &self,
        base: &url::Url,
        session: Option<&str>,
    ) -> Result<url::Url, url::ParseError> {
        base.join(&format!("session/{}/se/log", session.unwrap_or_default()))
    }

    fn method_and_body(&self, _: &url::Url) -> (http::Method, Option<String>) {
        (
            http::Method::POST,
            Some(json!({ "type": "browser" }).to_string()),
        )
    }
}

/// Whether a browser log message is the live frame a capture refused
/// (409) as it took the camera over: the page says so and waits.
pub(crate) fn live_frame_refused_to_a_capture(message: &str) -> bool {
    message.contains("/v1/live/frame") && message.contains("409")
}

/// The fraction of `png`'s pixels that are the saturation overlay's red.
fn red_fraction(png: &[u8]) -> f64 {
    let mut reader = png::Decoder::new(std::io::Cursor::new(png))
        .read_info()
        .expect("a PNG");
    let mut buf = vec![0; reader.output_buffer_size()];
    let info = reader.next_frame(&mut buf).expect("decode");
    let channels = info.color_type.samples();
    let pixels = buf[..info.buffer_size()].chunks(channels);
    let total = pixels.len().max(1);
    let red = pixels
        .filter(|p| p[0] > 200 && p[1] < 60 && p[2] < 60)
        .count();
    red as f64 / total as f64
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_console_aligns_focuses_and_exposes_in_a_real_browser() {
    let _running = crate::beside_others();
    let Some((chromium, chromedriver)) = browser_binaries("the console in a real browser") else {
        return;
    };
    let server = Server::start(CONFIG);
    let browser = Browser::start(&chromium, &chromedriver).await;

    browser.goto(&server.url("/")).await;
    let title = browser.client.title().await.expect("title");
    assert_eq!(title, "scatterscan console");
    let load_ms = browser
        .client
        .execute(
            "const n = performance.getEntriesByType('navigation')[0]; return n.loadEventEnd - n.startTime;",
            vec![],
        )
        .await
        .expect("navigation timing");
    eprintln!("page load: {load_ms} ms (navigation start to load event)");

    // The live view updates (12 new frames), each saying how long it took.
    // Rate and latency are reported, not asserted: speed is measured
    // (docs/performance.md, "Console live view"), not judged by a timed test.
    let started = Instant::now();
    let latencies = browser.next_frames(12, "data-latency-ms").await;
    let rate = 12.0 / started.elapsed().as_secs_f64();
    let latency = median(latencies.clone());
    eprintln!("live view: {rate:.1} frames/s, latency median {latency:.1} ms of {latencies:?}");
    assert!(
        latencies.iter().all(|l| l.is_finite() && *l > 0.0),
        "every frame reports its latency: {latencies:?}"
    );

    // A pattern shown from the page reaches the projector: the camera
    // sees black, then white (black is not dark: the projector leaks and
    // the plate scatters ambient light, a third of white's level here).
    let pattern = browser.by_id("pattern-id").await;
    pattern.clear().await.unwrap();
    pattern.send_keys("black").await.unwrap();
    browser.by_id("show-pattern").await.click().await.unwrap();
    browser
        .wait_for_text("projector-status", "Showing pattern black")
        .await;
    let dark = median(browser.next_frames(2, "data-mean").await);
    pattern.clear().await.unwrap();
    pattern.send_keys(&format!("white{ENTER}")).await.unwrap();
    browser
        .wait_for_text("projector-status", "Showing pattern white")
        .await;
    let lit = median(browser.next_frames(2, "data-mean").await);
    assert!(
        lit > 2.0 * dark,
        "under white the frame's mean is {lit}, under black {dark}"
    );

    // Every control is reached with Tab alone, and works from the keyboard:
    // Enter on the grid button shows the grid.
    browser
        .client
        .execute(
            "document.activeElement.blur(); window.scrollTo(0, 0);",
            vec![],
        )
        .await
        .unwrap();
    let mut reached = Vec::new();
    for _ in 0..30 {
        let active = browser.client.active_element().await.unwrap();
        active.send_keys(TAB).await.unwrap();
        let active = browser.client.active_element().await.unwrap();
        let id = active.attr("id").await.unwrap().unwrap_or_default();
        if id == "aid-grid" {
            active.send_keys(ENTER).await.unwrap();
        }
        reached.push(id);
    }
    for control in CONTROLS {
        assert!(
            reached.iter().any(|id| id == control),
            "#{control} is not reached by Tab: {reached:?}"
        );
    }
    browser
        .wait_for_text("projector-status", "Showing grid")
        .await;

    // A long exposure saturates the grid's lines, not its cells: the
    // overlay paints as much of the picture red as the daemon counts
    // saturated.
    browser.set_exposure_ms(2000).await;
    let saturated = median(browser.next_frames(2, "data-saturated-fraction").await);
    assert!(
        (0.02..0.9).contains(&saturated),
        "at 2 s {saturated} of the grid saturates"
    );
    let picture = browser
        .by_id("live-image")
        .await
        .screenshot()
        .await
        .unwrap();
    let red = red_fraction(&picture);
    assert!(
        (red - saturated).abs() < 0.05,
        "{red} of the picture is red, {saturated} of the frame saturated"
    );
    browser.save_screenshot("live-saturated.png").await;

    browser.set_exposure_ms(200).await;
    browser.next_frames(2, "data-seq").await;
    browser.save_screenshot("live-grid.png").await;

    // A short exposure saturates nothing, and nothing is painted red.
    browser.set_exposure_ms(5).await;
    let saturated = median(browser.next_frames(2, "data-saturated-fraction").await);
    assert_eq!(saturated, 0.0);
    let picture = browser
        .by_id("live-image")
        .await
        .screenshot()
        .await
        .unwrap();
    assert!(
        red_fraction(&picture) < 0.001,
        "red painted without saturation"
    );

    browser.assert_no_errors().await;

    // A reference capture started from the page shows its progress from
    // the event stream and takes the camera over: the live view says
    // whose it is. Cancelled from the page, it ends so, and the live view
    // resumes.
    let label = browser.by_id("scan-label").await;
    label.send_keys("console test").await.unwrap();
    browser
        .by_id("start-reference")
        .await
        .click()
        .await
        .unwrap();
    browser.wait_for_text("scan-status", " of ").await;
    browser
        .wait_for_text("live-status", "Camera in use by capture ref-")
        .await;
    let deadline = Instant::now() + STEP;
    while browser
        .data("scan-progress", "value")
        .await
        .and_then(|v| v.parse::<f64>().ok())
        .unwrap_or(0.0)
        < 1.0
    {
        assert!(Instant::now() < deadline, "no frame of the capture shown");
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    browser.save_screenshot("capture-running.png").await;
    browser.by_id("cancel-scan").await.click().await.unwrap();
    browser.wait_for_text("scan-status", "cancelled").await;
    browser.wait_for_text("live-status", "Live · frame").await;
    let (_, sessions) = server.get("/v1/sessions").await;
    let session = &sessions["sessions"][0];
    assert_eq!(session["label"], "console test", "{sessions}");
    assert_eq!(session["status"]["state"], "cancelled", "{sessions}");
    // The one error Chromium logs is the refusal the page handled: the
    // frame asked for as the capture took the camera.
    browser
        .assert_no_errors_but(live_frame_refused_to_a_capture)
        .await;
    browser.close().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn with_a_token_the_console_logs_in_for_a_cookie() {
    let _running = crate::beside_others();
    let Some((chromium, chromedriver)) = browser_binaries("the console's login in a real browser")
    else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let token_file = dir.path().join("token");
    std::fs::write(&token_file, "correct-horse-battery-staple\n").unwrap();
    let server = Server::start_with_server_table(
        &format!(
            "bearer_token_file = {:?}\n",
            token_file.display().to_string()
        ),
        crate::service_support::QUICK_RIG,
    );
    let browser = Browser::start(&chromium, &chromedriver).await;
    browser.goto(&server.url("/")).await;

    // The page asks for the token, refuses a wrong one, and with the right
    // one gets a cookie: the live view runs, with no token in any URL.
    browser.wait_for_text("login", "Log in").await;
    let token = browser.by_id("login-token").await;
    token.send_keys("wrong-horse-battery-staple").await.unwrap();
    token.send_keys(ENTER).await.unwrap();
    browser.wait_for_text("login-error", "token").await;
    token.clear().await.unwrap();
    token
        .send_keys(&format!("correct-horse-battery-staple{ENTER}"))
        .await
        .unwrap();
    browser.next_frames(2, "data-seq").await;
    let url = browser.client.current_url().await.unwrap();
    assert!(
        !url.as_str().contains("horse"),
        "the token is in the URL {url}"
    );

    // The refusals Chromium logs are the page's own probe before the login
    // and the wrong token, both answered 401.
    browser
        .assert_no_errors_but(|message| message.contains("401"))
        .await;
    browser.close().await;
}
