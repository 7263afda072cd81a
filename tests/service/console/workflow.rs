//! The console's scan panel in a real browser, on one daemon of the
//! quickest simulated rig: the daemon's estimator defaults are shown; a
//! reference captured from the page runs to completion; a material scan
//! started with a setting changed is cancelled from the page (the job ends
//! cancelled, the page says so); resumed from the page, the same session
//! finishes, its capture's progress and latest frame shown, then its
//! estimation, whose every iteration is plotted. Every control of the
//! panel is reached by keyboard and the browser logs no error. Screenshots:
//! `scan-cancelled.png`, `scan-running.png`, `scan-estimation.png`.
//!
//! And a scan interrupted by stopping the daemon mid-capture: the daemon
//! started again on the same sessions, the page offers it for resuming,
//! and resumed from the page it completes and estimates. Screenshot:
//! `scan-interrupted.png`.

use super::{browser_binaries, Browser, ENTER, TAB};
use crate::service_support::{final_status, Server, QUICK_RIG};
use serde_json::{json, Value};
use std::time::{Duration, Instant};

/// What a whole capture and estimate on the quickest rig may take before
/// the test gives up on it (they take seconds).
const JOB: Duration = Duration::from_secs(120);

/// The panel's controls, each of which a person must reach by keyboard.
const CONTROLS: [&str; 13] = [
    "scan-label",
    "scan-reference",
    "scan-bracket",
    "est-input",
    "est-gaussians",
    "est-heldout",
    "est-iterations",
    "est-target",
    "scan-estimate",
    "start-reference",
    "start-scan",
    "resume-session",
    "resume-scan",
];

/// The estimator's iteration limit the page asks for instead of the
/// default: a resumed scan must keep it.
const ITERATIONS: &str = "7";

impl Browser {
    /// Wait until `#id`'s text contains `want`, for up to `limit`.
    async fn wait_long(&self, id: &str, want: &str, limit: Duration) -> String {
        let deadline = Instant::now() + limit;
        loop {
            let text = self.text(id).await;
            if text.contains(want) {
                return text;
            }
            assert!(
                Instant::now() < deadline,
                "#{id} reads {text:?}, not {want:?}"
            );
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
    }

    /// The default the page shows beside the control of `setting`.
    async fn text_of_default(&self, setting: &str) -> String {
        let text = self
            .client
            .execute(
                "return document.querySelector(`[data-default-of=\"${arguments[0]}\"]`).textContent;",
                vec![Value::from(setting)],
            )
            .await
            .expect("default");
        text.as_str().unwrap_or_default().to_string()
    }

    /// A number the page publishes in an element's attribute.
    async fn number(&self, id: &str, key: &str) -> f64 {
        self.data(id, key)
            .await
            .and_then(|s| s.parse().ok())
            .unwrap_or(0.0)
    }

    /// A control's present value (the property, which typing changes).
    async fn value(&self, id: &str) -> String {
        self.by_id(id)
            .await
            .prop("value")
            .await
            .expect("value")
            .unwrap_or_default()
    }

    /// The values of `select`'s options, read in one script: the page
    /// rebuilds its lists when a job ends, which would leave options found
    /// one request earlier stale.
    async fn options(&self, select: &str) -> Vec<String> {
        let values = self
            .client
            .execute(
                "return [...document.querySelectorAll(arguments[0])].map((o) => o.value);",
                vec![json!(format!("#{select} option"))],
            )
            .await
            .expect("options");
        serde_json::from_value(values).expect("option values")
    }

    async fn wait_for_option(&self, select: &str, value: &str) {
        let deadline = Instant::now() + super::STEP;
        while !self.options(select).await.iter().any(|v| v == value) {
            assert!(
                Instant::now() < deadline,
                "#{select} does not offer {value}: {:?}",
                self.options(select).await
            );
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
    }

    async fn scroll_to(&self, id: &str) {
        self.client
            .execute(
                "document.getElementById(arguments[0]).scrollIntoView({block: 'start'});",
                vec![Value::from(id)],
            )
            .await
            .expect("scroll");
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_scan_from_the_console_runs_cancels_resumes_and_plots_its_estimation() {
    let _running = crate::beside_others();
    let Some((chromium, chromedriver)) =
        browser_binaries("the console's scan panel in a real browser")
    else {
        return;
    };
    let started = Instant::now();
    let server = Server::start(QUICK_RIG);
    let browser = Browser::start(&chromium, &chromedriver).await;
    browser.goto(&server.url("/")).await;

    // The estimator's settings and the bracket mode are filled with the
    // daemon's defaults, the configuration's own.
    let config = scatterscan::config::Config::default();
    let defaults = config.estimator;
    browser
        .wait_long(
            "scan-defaults",
            "Fixed bracket 160 ms, 3000 ms",
            super::STEP,
        )
        .await;
    let bracket = serde_json::to_value(config.capture.bracket).unwrap();
    let bracket = bracket.as_str().unwrap();
    assert_eq!(browser.value("scan-bracket").await, bracket);
    assert_eq!(
        browser.text_of_default("bracket").await,
        format!("default {bracket}")
    );
    for (id, default) in [
        ("est-gaussians", defaults.gaussians.to_string()),
        ("est-heldout", defaults.heldout.to_string()),
        ("est-iterations", defaults.max_outer_iterations.to_string()),
        ("est-input", defaults.input.to_string()),
    ] {
        assert_eq!(browser.value(id).await, default, "#{id}");
    }

    // Every control of the panel is reached with Tab alone.
    browser.scroll_to("scan-title").await;
    browser
        .client
        .execute("document.getElementById('scan-label').focus();", vec![])
        .await
        .unwrap();
    let mut reached = vec!["scan-label".to_string()];
    for _ in 0..CONTROLS.len() + 2 {
        let active = browser.client.active_element().await.unwrap();
        active.send_keys(TAB).await.unwrap();
        let active = browser.client.active_element().await.unwrap();
        reached.push(active.attr("id").await.unwrap().unwrap_or_default());
    }
    // The resume button is disabled (nothing to resume yet), so it is
    // skipped; it is reached once enabled, below.
    for control in CONTROLS.iter().filter(|c| **c != "resume-scan") {
        assert!(
            reached.iter().any(|id| id == control),
            "#{control} is not reached by Tab: {reached:?}"
        );
    }

    // A reference captured from the page (started from the keyboard) with
    // the fixed bracket chosen instead of the default runs to completion
    // and is offered for material scans.
    let label = browser.by_id("scan-label").await;
    label.send_keys("plate").await.unwrap();
    browser
        .by_id("scan-bracket")
        .await
        .select_by_value("fixed")
        .await
        .unwrap();
    browser
        .by_id("start-reference")
        .await
        .send_keys(ENTER)
        .await
        .unwrap();
    let done = browser
        .wait_long("scan-status", "completed, frame", JOB)
        .await;
    let reference = job_id(&done, "ref-");
    assert_eq!(recorded_bracket(&server, &reference), "fixed");
    browser.wait_for_option("scan-reference", &reference).await;
    browser
        .wait_long("estimation-status", "None for a reference", super::STEP)
        .await;

    // A material scan against it, with fewer iterations than the default,
    // cancelled from the page as soon as it shows a frame.
    browser
        .by_id("scan-reference")
        .await
        .select_by_value(&reference)
        .await
        .unwrap();
    // The scan goes back to the default bracket.
    browser
        .by_id("scan-bracket")
        .await
        .select_by_value(bracket)
        .await
        .unwrap();
    let iterations = browser.by_id("est-iterations").await;
    iterations.clear().await.unwrap();
    iterations.send_keys(ITERATIONS).await.unwrap();
    label.clear().await.unwrap();
    label.send_keys("cancelled, then resumed").await.unwrap();
    browser.by_id("start-scan").await.click().await.unwrap();
    // Its first frame, after the metering pass of an adaptive scan (whose
    // cancel would leave no session to resume).
    let deadline = Instant::now() + JOB;
    while !browser.text("scan-status").await.contains(": frame ") {
        assert!(Instant::now() < deadline, "no frame of the scan shown");
        tokio::time::sleep(Duration::from_millis(5)).await;
    }
    // From the keyboard: WebDriver refuses keys to what is not keyboard-interactable.
    browser
        .by_id("cancel-scan")
        .await
        .send_keys(ENTER)
        .await
        .unwrap();
    let cancelled = browser
        .wait_long("scan-status", "cancelled, frame", JOB)
        .await;
    assert!(cancelled.contains("cancelled on request"), "{cancelled}");
    let material = job_id(&cancelled, "mat-");
    assert_eq!(recorded_bracket(&server, &material), bracket);
    let (_, job) = server.get(&format!("/v1/scans/{material}")).await;
    assert_eq!(job["state"], "cancelled", "{job}");
    let frames_total = job["progress"]["frames_total"].as_u64().unwrap();
    assert!(
        job["progress"]["frames_done"].as_u64().unwrap() < frames_total,
        "the scan ended before the cancel: {job}"
    );
    browser
        .wait_long(
            "estimation-status",
            "None: the job ended cancelled",
            super::STEP,
        )
        .await;
    browser.scroll_to("scan-title").await;
    browser.save_screenshot("scan-cancelled.png").await;

    // Resumed from the page (the button, reached by keyboard now that it
    // is enabled), the same session takes the frames it lacks, showing
    // the capture's latest frame, then estimates with the setting it was
    // started with, every iteration plotted.
    browser.wait_for_option("resume-session", &material).await;
    browser
        .by_id("resume-session")
        .await
        .select_by_value(&material)
        .await
        .unwrap();
    let select = browser.by_id("resume-session").await;
    select.send_keys(TAB).await.unwrap();
    let focused = browser.client.active_element().await.unwrap();
    assert_eq!(
        focused.attr("id").await.unwrap().as_deref(),
        Some("resume-scan")
    );
    focused.send_keys(ENTER).await.unwrap();
    let deadline = Instant::now() + JOB;
    while browser.number("scan-thumbnail", "data-loaded").await < 1.0 {
        assert!(
            Instant::now() < deadline,
            "no thumbnail of the capture's frames shown: {}",
            browser.text("scan-status").await
        );
        tokio::time::sleep(Duration::from_millis(5)).await;
    }
    browser.save_screenshot("scan-running.png").await;
    let end = browser
        .wait_long("scan-status", "completed, frame", JOB)
        .await;
    assert!(end.contains(&material), "{end}");
    assert!(
        end.contains(&format!("frame {frames_total} of {frames_total}")),
        "{end}"
    );
    let status = browser
        .wait_long("estimation-status", "Done", super::STEP)
        .await;
    assert!(status.contains("final residual"), "{status}");
    // The results view shows the resumed scan's estimate, not the "no
    // estimate" it read while the scan stood cancelled.
    browser
        .wait_for_text("results-status", "estimated from reference")
        .await;
    assert!(browser.text("results-status").await.contains(&material));

    // The plot holds a point for each of the estimator's trace points (its
    // iterations of its fits, starting guesses included), as recorded in
    // the session; its iterations were limited as asked.
    let (code, timing) = server
        .get(&format!(
            "/v1/sessions/{material}/files/results/timing.json"
        ))
        .await;
    assert_eq!(code, 200, "{timing}");
    let trace_points: usize = timing["trace_seconds"]
        .as_array()
        .expect("one trace per channel")
        .iter()
        .map(|t| t.as_array().map_or(0, Vec::len))
        .sum();
    assert!(trace_points >= 4, "{timing}");
    let plotted = browser.number("estimation-plot", "data-points").await;
    assert_eq!(plotted as usize, trace_points);
    // The job that ended holds no frame: its thumbnail is a 204, no error.
    let (code, body) = server
        .get_bytes(&format!("/v1/scans/{material}/frame"))
        .await;
    assert_eq!((code, body.len()), (204, 0));
    let (_, job) = server.get(&format!("/v1/scans/{material}")).await;
    let last = &job["progress"]["estimation"];
    // The held-out fit is the estimate (no refit by default).
    assert_eq!(last["stage"], "held_out", "{job}");
    assert_eq!(last["max_iterations"].to_string(), ITERATIONS, "{job}");
    browser.scroll_to("scan-title").await;
    browser.save_screenshot("scan-estimation.png").await;

    // The only errors Chromium logs are the live view's refusals as a
    // capture took the camera, which the page handled; a thumbnail asked
    // for as a capture ended is a 204, no failure.
    browser
        .assert_no_errors_but(super::live_frame_refused_to_a_capture)
        .await;
    browser.close().await;
    eprintln!(
        "the scan panel's test took {:.1} s",
        started.elapsed().as_secs_f64()
    );
}

/// How session `id`'s capture chose its exposures, as its manifest records.
fn recorded_bracket(server: &Server, id: &str) -> String {
    let text = std::fs::read_to_string(server.state_dir().join(id).join("manifest.json")).unwrap();
    let manifest: Value = serde_json::from_str(&text).unwrap();
    manifest["capture"]["bracket"]
        .as_str()
        .unwrap_or_default()
        .to_string()
}

/// The job id in a status line such as `material mat-...: cancelled, ...`.
fn job_id(status: &str, prefix: &str) -> String {
    status
        .split_whitespace()
        .find(|word| word.starts_with(prefix))
        .unwrap_or_else(|| panic!("no {prefix} job in {status:?}"))
        .trim_end_matches(':')
        .to_string()
}

/// The quickest rig with a bracket short enough to run on the real-time
/// clock for the seconds before the daemon is stopped, on `clock`.
fn restart_rig(clock: &str) -> String {
    format!(
        r#"
[capture]
default_roi_size = 32
margin_mm = 0.0
exposures_s = [0.02, 0.4]
settle_s = 0.0
# The interruption is what is tested: the fixed bracket's few short frames
# reach it soonest (the adaptive default is the other test's).
bracket = "fixed"

[estimator]
gaussians = 2
max_outer_iterations = 3

[sim]
clock = "{clock}"
"#
    )
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_interrupted_scan_resumes_from_the_page_after_the_daemon_restarts() {
    let _running = crate::beside_others();
    let Some((chromium, chromedriver)) =
        browser_binaries("resuming from the console after a restart")
    else {
        return;
    };
    let root = tempfile::tempdir().unwrap();

    // A reference, then a material scan on the real-time clock, stopped
    // mid-capture by stopping the daemon (SIGTERM, as systemd does).
    let server = Server::start_at(root.path(), "", &restart_rig("virtual"));
    let (code, job) = server.post("/v1/references", "{}").await;
    assert_eq!(code, 202, "{job}");
    let reference = job["id"].as_str().unwrap().to_string();
    let events = server.follow(&reference, |_, _| true).await;
    assert_eq!(final_status(&events)["state"], "completed");
    drop(server);
    let mut server = Server::start_at(root.path(), "", &restart_rig("realtime"));
    let (code, job) = server
        .post("/v1/scans", r#"{"label": "stopped by a restart"}"#)
        .await;
    assert_eq!(code, 202, "{job}");
    let material = job["id"].as_str().unwrap().to_string();
    server
        .follow(&material, |e, v| {
            !(e == "frame" && v["frames_done"].as_u64() >= Some(4))
        })
        .await;
    server.signal(libc::SIGTERM);
    let status = server
        .wait_exit(Duration::from_secs(10))
        .expect("serve exits after SIGTERM");
    assert!(status.success(), "{status:?}");
    drop(server);

    // The daemon started again on the same sessions: the page offers the
    // interrupted scan for resuming; resumed from it, the scan takes the
    // frames it lacks and estimates.
    let server = Server::start_at(root.path(), "", &restart_rig("virtual"));
    let (_, job) = server.get(&format!("/v1/sessions/{material}")).await;
    assert_eq!(job["manifest"]["status"]["state"], "interrupted", "{job}");
    let browser = Browser::start(&chromium, &chromedriver).await;
    browser.goto(&server.url("/")).await;
    browser.wait_for_option("resume-session", &material).await;
    let offered = browser
        .client
        .execute(
            "const s = document.getElementById('resume-session'); return s.options[s.selectedIndex].text;",
            vec![],
        )
        .await
        .expect("the offered session");
    let offered = offered.as_str().unwrap_or_default().to_string();
    assert!(
        offered.starts_with("interrupted at ") && offered.contains("stopped by a restart"),
        "{offered}"
    );
    browser
        .by_id("resume-session")
        .await
        .select_by_value(&material)
        .await
        .unwrap();
    browser.scroll_to("scan-title").await;
    browser.save_screenshot("scan-interrupted.png").await;
    browser.by_id("resume-scan").await.click().await.unwrap();
    let end = browser
        .wait_long("scan-status", "completed, frame", JOB)
        .await;
    assert!(end.contains(&material), "{end}");
    let status = browser.wait_long("estimation-status", "Done", JOB).await;
    assert!(status.contains("final residual"), "{status}");
    browser
        .wait_for_text("results-status", "estimated from reference")
        .await;
    assert!(browser.text("results-status").await.contains(&reference));
    let (_, job) = server.get(&format!("/v1/scans/{material}")).await;
    assert_eq!(job["state"], "completed", "{job}");
    let progress = &job["progress"];
    assert_eq!(progress["frames_done"], progress["frames_total"], "{job}");
    let (code, _) = server
        .get_bytes(&format!(
            "/v1/sessions/{material}/files/results/weights.exr"
        ))
        .await;
    assert_eq!(code, 200, "the resumed scan's estimate is stored");

    browser
        .assert_no_errors_but(super::live_frame_refused_to_a_capture)
        .await;
    browser.close().await;
}
