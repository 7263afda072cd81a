//! The live view's aids for a person at the rig, in a real browser on the
//! simulated rig: the gain control (the frame records the gain asked for,
//! and the picture brightens in proportion), the outline of the pattern
//! region where the camera sees it (where `docs/configuration.md` says
//! the simulated rig aims it), and the focus plot (it accumulates the
//! focus figures the daemon reported, and starts afresh when the gain
//! changes); a capture started meanwhile is taken at the configured gain,
//! not the live view's. Screenshot: `live-aids.png`.

use super::{browser_binaries, Browser, ENTER, TAB};
use crate::service_support::Server;
use std::time::{Duration, Instant};

/// The simulated rig of the demo with a 64-pixel ROI and the default
/// margin: 144x144 frames, a sixth of the demo's pixels, so that this test's
/// live view costs the browser test beside it little.
const CONFIG: &str = r#"
[capture]
default_roi_size = 64

[sim]
clock = "virtual"
"#;

/// How the simulated rig's camera sees the pattern region: the captured
/// region, turned by this many degrees counter-clockwise on the screen
/// (`docs/configuration.md`, "[sim]").
const SIM_TURN_DEG: f64 = 0.4;

/// The live view's exposure: short enough that white at the highest gain
/// tried stays unsaturated, so the mean is proportional to the gain.
const EXPOSURE_MS: u32 = 5;

impl Browser {
    async fn set_gain(&self, gain: f64) {
        let input = self.by_id("gain").await;
        input.clear().await.expect("clear");
        input
            .send_keys(&format!("{gain}{TAB}"))
            .await
            .expect("type");
    }

    /// Frames taken after now whose recorded gain is `gain`: their means.
    async fn means_at_gain(&self, gain: f64) -> Vec<f64> {
        let deadline = Instant::now() + super::STEP;
        loop {
            let seen = self.next_frames(1, "data-gain").await;
            if seen == [gain] {
                break;
            }
            assert!(
                Instant::now() < deadline,
                "no frame at gain {gain}: {seen:?}"
            );
        }
        let means = self.next_frames(3, "data-mean").await;
        let saturated = self.next_frames(1, "data-saturated-fraction").await;
        assert_eq!(saturated, [0.0], "white at gain {gain} saturates");
        means
    }

    /// The latest frame's `seq` and focus figure, read together.
    async fn seq_and_focus(&self) -> (u64, f64) {
        let both = self
            .client
            .execute(
                "const d = document.getElementById('live-image').dataset; return [Number(d.seq), Number(d.focus)];",
                vec![],
            )
            .await
            .expect("seq and focus");
        serde_json::from_value(both).expect("two numbers")
    }

    /// The focus plot's points: `(seq, focus)` of each frame it draws.
    async fn focus_plot(&self) -> Vec<(u64, f64)> {
        let json = self
            .data("focus-plot", "data-points")
            .await
            .unwrap_or_default();
        serde_json::from_str(&json).unwrap_or_else(|e| panic!("focus plot points {json:?}: {e}"))
    }
}

/// The corners of a `w`x`h` frame turned by `deg` counter-clockwise on the
/// screen (y pointing down) about its centre, from the top left clockwise.
fn turned_frame(w: f64, h: f64, deg: f64) -> Vec<[f64; 2]> {
    let (s, c) = deg.to_radians().sin_cos();
    let (cx, cy) = (w / 2.0, h / 2.0);
    [(0.0, 0.0), (w, 0.0), (w, h), (0.0, h)]
        .into_iter()
        .map(|(x, y)| {
            let (dx, dy) = (x - cx, y - cy);
            [cx + c * dx + s * dy, cy - s * dx + c * dy]
        })
        .collect()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_live_view_sets_gain_outlines_the_pattern_region_and_plots_focus() {
    let _running = crate::beside_others();
    let Some((chromium, chromedriver)) = browser_binaries("the live view's aids in a real browser")
    else {
        return;
    };
    let server = Server::start(CONFIG);
    let browser = Browser::start(&chromium, &chromedriver).await;
    browser.goto(&server.url("/")).await;
    let pattern = browser.by_id("pattern-id").await;
    pattern.clear().await.unwrap();
    pattern.send_keys(&format!("white{ENTER}")).await.unwrap();
    browser
        .wait_for_text("projector-status", "Showing pattern white")
        .await;
    browser.set_exposure_ms(EXPOSURE_MS).await;

    // Gain: the frame records the gain asked for, and the picture above
    // the black level grows with it: from gain 1 to 4 three times what it
    // grows from 1 to 2 (a difference of means, so the black level and
    // the plate's scattered ambient light drop out).
    let (_, health) = server.get("/healthz").await;
    assert_eq!(health["rig"]["gain"], 1.0, "{health}");
    let range = &health["rig"]["gain_range"];
    assert_eq!(
        (range[0].as_f64(), range[1].as_f64()),
        (Some(1.0), Some(16.0))
    );
    let mean = |v: Vec<f64>| v.iter().sum::<f64>() / v.len() as f64;
    browser.set_gain(1.0).await;
    let at_1 = mean(browser.means_at_gain(1.0).await);
    browser.set_gain(2.0).await;
    let at_2 = mean(browser.means_at_gain(2.0).await);
    let before_change = browser.focus_plot().await;
    browser.set_gain(4.0).await;
    let at_4 = mean(browser.means_at_gain(4.0).await);
    let ratio = (at_4 - at_1) / (at_2 - at_1);
    eprintln!("live view means at gain 1, 2, 4: {at_1} {at_2} {at_4}; ratio {ratio}");
    assert!(at_1 > 0.0 && at_2 > at_1, "means {at_1} {at_2}");
    assert!(
        (ratio - 3.0).abs() < 0.05,
        "gain 1 → 4 adds {ratio} times what 1 → 2 adds, not 3"
    );
    assert_eq!(browser.text("stat-gain").await, "4×");

    // The pattern region's outline: the captured region (the whole frame)
    // turned as the simulated rig is aimed.
    let (w, h) = (
        browser.data("live-image", "width").await.unwrap(),
        browser.data("live-image", "height").await.unwrap(),
    );
    let (w, h): (f64, f64) = (w.parse().unwrap(), h.parse().unwrap());
    assert_eq!((w, h), (144.0, 144.0), "the 64 ROI and its 40-pixel margin");
    let points = browser
        .data("outline-pattern", "points")
        .await
        .expect("the pattern region outlined");
    let drawn: Vec<[f64; 2]> = points
        .split_whitespace()
        .map(|p| {
            let (x, y) = p.split_once(',').expect("x,y");
            [x.parse().unwrap(), y.parse().unwrap()]
        })
        .collect();
    let expected = turned_frame(w, h, SIM_TURN_DEG);
    assert_eq!(drawn.len(), 4, "{points}");
    for (d, e) in drawn.iter().zip(&expected) {
        assert!(
            (d[0] - e[0]).abs() < 1e-6 && (d[1] - e[1]).abs() < 1e-6,
            "outline {drawn:?}, documented {expected:?}"
        );
    }
    assert_eq!(
        browser.text("pattern-legend").await,
        "pattern region as the camera sees it"
    );

    // The focus plot: it started afresh at the gain change, then gathers
    // every frame's figure, as the daemon reported it, in order.
    let mut reported = Vec::new();
    let deadline = Instant::now() + super::STEP;
    while reported.len() < 8 {
        assert!(Instant::now() < deadline, "frames stopped: {reported:?}");
        let (seq, focus) = browser.seq_and_focus().await;
        if reported.last().is_none_or(|&(s, _)| s < seq) {
            reported.push((seq, focus));
        }
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    let plotted = browser.focus_plot().await;
    let last_before = before_change.last().expect("points before the change").0;
    assert!(
        plotted.first().expect("points").0 > last_before,
        "the plot kept frames from before the gain change: {plotted:?}"
    );
    assert!(
        plotted.windows(2).all(|p| p[0].0 < p[1].0),
        "plotted out of order: {plotted:?}"
    );
    for point in &reported {
        assert!(
            plotted.contains(point),
            "frame {point:?} is not plotted as reported: {plotted:?}"
        );
    }
    assert!(
        plotted.iter().all(|&(_, f)| f > 0.0),
        "a lit frame has edges: {plotted:?}"
    );

    // For the screenshot: the grid at gain 4, about as bright as the
    // demo's live-grid.png at gain 1 and 200 ms.
    browser.by_id("aid-grid").await.click().await.unwrap();
    browser
        .wait_for_text("projector-status", "Showing grid")
        .await;
    browser.set_exposure_ms(50).await;
    browser.next_frames(6, "data-seq").await;
    browser.assert_no_errors().await;
    browser.save_screenshot("live-aids.png").await;

    // A capture started while the live view runs at gain 4 is taken at
    // the configured gain, every frame of it.
    let (code, job) = server.post("/v1/references", "{}").await;
    assert_eq!(code, 202, "{job}");
    let id = job["id"].as_str().expect("job id").to_string();
    server
        .follow(&id, |e, v| {
            !(e == "frame" && v["frames_done"].as_u64() >= Some(3))
        })
        .await;
    let (code, _) = server.post(&format!("/v1/scans/{id}/cancel"), "{}").await;
    assert_eq!(code, 202);
    server.follow(&id, |_, _| true).await;
    let journal = std::fs::read_to_string(server.state_dir().join(&id).join("frames.jsonl"))
        .expect("the capture's frame journal");
    let gains: Vec<f64> = journal
        .lines()
        .filter(|l| !l.trim().is_empty())
        .map(|l| {
            serde_json::from_str::<serde_json::Value>(l).unwrap()["meta"]["gain"]
                .as_f64()
                .unwrap()
        })
        .collect();
    assert!(
        gains.len() >= 3 && gains.iter().all(|&g| g == 1.0),
        "frame gains {gains:?}"
    );
    browser
        .assert_no_errors_but(super::live_frame_refused_to_a_capture)
        .await;
    browser.close().await;
}
