//! The console's results view in a real browser (headless Chromium through
//! chromedriver, as `console`): a material session estimated on the quick
//! rig, then shown by the page. Its pictures must load at the ROI's size
//! with a scale bar stating each one's unit and white, its widths and fit
//! figures must be the stored estimate's, a click (and the keyboard) must
//! relight the estimate where asked (and what cannot be relit is refused),
//! every download must be the session's
//! own bytes (the weights EXR opens, the archive holds every file), every
//! control must be reached by Tab, and the browser log must stay clean. The
//! screenshot `results.png` lands in `target/console-screenshots/`.

use crate::console::{browser_binaries, Browser, ENTER, STEP, TAB};
use crate::service_support::{final_status, read_exr, Server, QUICK_RIG};
use fantoccini::Locator;
use serde_json::{json, Value};
use std::io::Read;
use std::time::{Duration, Instant};

/// The quick rig's ROI side (`service_support::QUICK_RIG`), in pixels.
const ROI: u64 = 32;

/// Every control of the results view a person must reach by keyboard.
const CONTROLS: [&str; 6] = [
    "results-session",
    "results-refresh",
    "relit-light",
    "relit-x",
    "relit-y",
    "relit-go",
];

/// Mean grey (0 to 255) of the pixels of an RGBA screenshot `png` in the
/// box `(x0, y0, x1, y1)`, given as fractions of its width and height.
fn mean_grey(png: &[u8], (x0, y0, x1, y1): (f64, f64, f64, f64)) -> f64 {
    let mut reader = png::Decoder::new(std::io::Cursor::new(png))
        .read_info()
        .expect("a PNG");
    let mut buf = vec![0; reader.output_buffer_size()];
    let info = reader.next_frame(&mut buf).expect("decode");
    let (w, h, n) = (
        info.width as usize,
        info.height as usize,
        info.color_type.samples(),
    );
    let (mut sum, mut count) = (0.0, 0usize);
    for y in (y0 * h as f64) as usize..(y1 * h as f64) as usize {
        for x in (x0 * w as f64) as usize..(x1 * w as f64) as usize {
            let p = &buf[(y * w + x) * n..][..3];
            sum += p.iter().map(|&v| f64::from(v)).sum::<f64>() / 3.0;
            count += 1;
        }
    }
    sum / count.max(1) as f64
}

/// Reference and material scan on the quick rig, estimated; the material
/// session's id.
async fn estimated_session(server: &Server) -> String {
    let (s, job) = server.post("/v1/references", "{}").await;
    assert_eq!(s, 202, "{job}");
    let id = job["id"].as_str().unwrap().to_string();
    let events = server.follow(&id, |_, _| true).await;
    assert_eq!(final_status(&events)["state"], "completed", "{events:?}");
    let (s, job) = server
        .post("/v1/scans", r#"{"label": "results view"}"#)
        .await;
    assert_eq!(s, 202, "{job}");
    let id = job["id"].as_str().unwrap().to_string();
    let events = server.follow(&id, |_, _| true).await;
    assert_eq!(final_status(&events)["state"], "completed", "{events:?}");
    id
}

/// Run `script` (a function body returning a value) until it returns
/// `true`, or fail naming `what`.
async fn wait_until(browser: &Browser, script: &str, what: &str) {
    let deadline = Instant::now() + STEP;
    loop {
        let v = browser.client.execute(script, vec![]).await.expect(what);
        if v == json!(true) {
            return;
        }
        assert!(Instant::now() < deadline, "{what}: still {v}");
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
}

/// The relit picture once it shows a light whose spec starts with
/// `light`: the spec and a screenshot.
async fn relit_picture(browser: &Browser, light: &str) -> (String, Vec<u8>) {
    wait_until(
        browser,
        &format!(
            "const c = document.getElementById('relit-canvas'); \
             return (c.dataset.state === 'shown' && c.dataset.light.startsWith({light:?})) \
               || [c.dataset.state, c.dataset.light, document.getElementById('relit-caption').textContent];"
        ),
        &format!("the picture relit under {light}"),
    )
    .await;
    let canvas = browser.by_id("relit-canvas").await;
    let spec = canvas.attr("data-light").await.unwrap().unwrap_or_default();
    let png = canvas
        .screenshot()
        .await
        .expect("screenshot of the relit picture");
    (spec, png)
}

/// The numbers of a comma-separated list of figures.
fn numbers(text: &str) -> Vec<f64> {
    text.split(',')
        .map(|t| t.trim().parse().unwrap_or(f64::NAN))
        .collect()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_results_view_shows_relights_and_downloads_an_estimate() {
    let _running = crate::beside_others();
    let Some((chromium, chromedriver)) = browser_binaries("the results view in a real browser")
    else {
        return;
    };
    let started = Instant::now();
    let server = Server::start(QUICK_RIG);
    let id = estimated_session(&server).await;
    let dir = server.state_dir().join(&id);
    let summary: Value =
        serde_json::from_slice(&std::fs::read(dir.join("results/estimate.json")).unwrap()).unwrap();
    let scales: Value =
        serde_json::from_slice(&std::fs::read(dir.join("results/preview/scales.json")).unwrap())
            .unwrap();

    let mut phases = vec![("reference + scan + estimate", started.elapsed())];
    let browser = Browser::start(&chromium, &chromedriver).await;
    browser
        .client
        .set_window_size(1500, 3000)
        .await
        .expect("window size");
    browser.goto(&server.url("/")).await;

    // Every stored preview is shown, decoded at the ROI's size, with its
    // scale: the unit stated and the white value as the last tick.
    wait_until(
        &browser,
        "const imgs = [...document.querySelectorAll('#results-pictures img')]; \
         return imgs.length > 0 && imgs.every((i) => i.complete && i.naturalWidth > 0);",
        "the result pictures load",
    )
    .await;
    let shown = browser
        .client
        .execute(
            "return [...document.querySelectorAll('#results-pictures figure')].map((f) => { \
               const i = f.querySelector('img'); \
               const ticks = [...f.querySelectorAll('.scale-ticks span')].map((t) => t.textContent); \
               return { name: i.dataset.name, w: i.naturalWidth, h: i.naturalHeight, \
                        unit: f.querySelector('.scale-unit').textContent, ticks, \
                        caption: f.querySelector('figcaption').textContent }; });",
            vec![],
        )
        .await
        .expect("the pictures");
    let shown = shown.as_array().expect("a list");
    let mut names: Vec<&str> = shown.iter().map(|p| p["name"].as_str().unwrap()).collect();
    names.sort_unstable();
    let mut stored: Vec<&str> = scales
        .as_object()
        .unwrap()
        .keys()
        .map(|k| k.as_str())
        .collect();
    stored.sort_unstable();
    assert_eq!(names, stored, "pictures shown against {scales}");
    for name in ["albedo.png", "residual.png", "relit-uniform.png", "w0.png"] {
        assert!(names.contains(&name), "no {name} among {names:?}");
    }
    for p in shown {
        let name = p["name"].as_str().unwrap();
        let scale = &scales[name];
        assert_eq!(
            (p["w"].as_u64(), p["h"].as_u64()),
            (Some(ROI), Some(ROI)),
            "{p}"
        );
        assert_eq!(p["unit"], scale["unit"], "{p}");
        assert!(!p["unit"].as_str().unwrap().is_empty(), "{p}");
        let ticks = p["ticks"].as_array().unwrap();
        assert_eq!(ticks[0], "0", "{p}");
        let last: f64 = ticks[ticks.len() - 1]
            .as_str()
            .unwrap()
            .trim_start_matches('≥')
            .trim()
            .parse()
            .unwrap_or(f64::NAN);
        let white = scale["white"].as_f64().unwrap();
        assert!(
            (last - white).abs() <= 0.005 * white,
            "{name}: last tick {last}, white {white}"
        );
    }

    // The widths and fit figures are the stored estimate's.
    let cells = browser
        .client
        .execute(
            "return [...document.querySelectorAll('#results-figures tbody tr')].map((r) => \
               [...r.cells].map((c) => c.textContent));",
            vec![],
        )
        .await
        .unwrap();
    let rows = cells.as_array().unwrap();
    let channels = summary["channels"].as_array().unwrap();
    assert_eq!(rows.len(), channels.len(), "{cells}");
    for (row, c) in rows.iter().zip(channels) {
        assert_eq!(row[0], c["channel"], "{row}");
        let mm = numbers(row[1].as_str().unwrap());
        let want: Vec<f64> = c["sigmas_mm"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_f64().unwrap())
            .collect();
        assert_eq!(mm.len(), want.len(), "{row}");
        for (got, want) in mm.iter().zip(&want) {
            assert!(
                (got - want).abs() <= 0.005 * want,
                "σ {got} mm, stored {want}"
            );
        }
        let residual = 100.0 * c["rel_residual"].as_f64().unwrap();
        let text = row[3].as_str().unwrap();
        let shown: f64 = text.split(' ').next().unwrap().parse().unwrap_or(f64::NAN);
        assert!(
            (shown - residual).abs() <= 0.005 * residual,
            "{text} against {residual} %"
        );
        let heldout = c["heldout_rel_rmse"].as_f64().expect("a held-out check");
        let text = row[4].as_str().unwrap();
        let shown: f64 = text.split(' ').next().unwrap().parse().unwrap_or(f64::NAN);
        assert!(
            (shown - 100.0 * heldout).abs() <= 0.005 * 100.0 * heldout
                && text.contains(&format!(
                    "{} patterns",
                    c["heldout_patterns"].as_array().unwrap().len()
                )),
            "held-out {text} against {heldout}"
        );
    }

    phases.push(("browser, pictures and figures", started.elapsed()));
    // Relit under uniform light the picture is lit all over; a click in
    // its middle lights a point there: bright where clicked, dark in the
    // corners, as the uniform picture is not.
    let (_, uniform) = relit_picture(&browser, "uniform").await;
    let centre = (0.4, 0.4, 0.6, 0.6);
    let corners = [
        (0.0, 0.0, 0.15, 0.15),
        (0.85, 0.85, 1.0, 1.0),
        (0.0, 0.85, 0.15, 1.0),
    ];
    let corner_grey = |png: &[u8]| corners.iter().map(|&b| mean_grey(png, b)).sum::<f64>() / 3.0;
    assert!(
        corner_grey(&uniform) > 0.3 * mean_grey(&uniform, centre),
        "the uniform picture is dark in its corners"
    );
    // WebDriver clicks the middle of the element's part in view, rounded
    // to a CSS pixel: in view whole, the ROI pixel there or its neighbour.
    let canvas = browser.by_id("relit-canvas").await;
    browser
        .client
        .execute(
            "arguments[0].scrollIntoView({ block: 'center' });",
            vec![serde_json::to_value(&canvas).expect("element reference")],
        )
        .await
        .expect("scroll the picture into view");
    canvas.click().await.unwrap();
    let (spec, point) = relit_picture(&browser, "point:").await;
    let clicked: Vec<u64> = spec
        .trim_start_matches("point:")
        .split(',')
        .map(|kv| kv[2..].parse().unwrap())
        .collect();
    assert!(
        clicked.iter().all(|&v| v.abs_diff(ROI / 2) <= 1),
        "a click in the middle lit {spec}"
    );
    let (lit, dark) = (mean_grey(&point, centre), corner_grey(&point));
    assert!(
        lit > 4.0 * dark.max(1.0),
        "relit at the click: centre {lit}, corners {dark}"
    );
    assert!(point != uniform, "the point-lit picture is the uniform one");
    let caption = browser.text("relit-caption").await;
    assert!(
        caption.contains(&format!("({}, {})", clicked[0], clicked[1])),
        "{caption}"
    );
    assert!(
        browser.text("relit-scale").await.contains("incident light"),
        "the relit picture's scale states no unit"
    );

    // From the keyboard: a pixel typed in, Enter relights there.
    let x = browser.by_id("relit-x").await;
    x.clear().await.unwrap();
    x.send_keys("4").await.unwrap();
    let y = browser.by_id("relit-y").await;
    y.clear().await.unwrap();
    y.send_keys(&format!("27{ENTER}")).await.unwrap();
    let (_, low_left) = relit_picture(&browser, "point:x=4,y=27").await;
    let near = mean_grey(&low_left, (0.0, 0.75, 0.25, 1.0));
    let far = mean_grey(&low_left, (0.75, 0.0, 1.0, 0.25));
    assert!(
        near > 4.0 * far.max(1.0),
        "lit at (4, 27): there {near}, opposite {far}"
    );
    browser
        .client
        .execute(
            "document.getElementById('results-title').scrollIntoView();",
            vec![],
        )
        .await
        .unwrap();
    browser.save_screenshot("results.png").await;

    // What cannot be relit is refused, in the one error shape: a light off
    // the ROI, an image light (it would read a file), a session with no
    // estimate (the reference).
    for (light, code) in [("point:x=32,y=0", 422), ("image:/etc/passwd", 422)] {
        let (s, body) = server
            .get(&format!("/v1/sessions/{id}/relight?light={light}"))
            .await;
        assert_eq!(s, code, "{light}: {body}");
        assert_eq!(body["error"]["code"], "invalid_field", "{light}: {body}");
    }
    let reference = summary["reference"].as_str().unwrap();
    let (s, body) = server
        .get(&format!("/v1/sessions/{reference}/relight"))
        .await;
    assert_eq!(
        (s, &body["error"]["code"]),
        (409, &json!("not_finished")),
        "{body}"
    );
    phases.push(("relit previews", started.elapsed()));
    // Each download is the session's own bytes.
    let links = browser
        .client
        .find_all(Locator::Css("#results-downloads a[data-file]"))
        .await
        .unwrap();
    let mut downloaded = Vec::new();
    for link in links {
        let file = link.attr("data-file").await.unwrap().unwrap();
        let href = link.prop("href").await.unwrap().unwrap();
        let path = href.strip_prefix(&server.base).unwrap_or(&href).to_string();
        let (s, bytes) = server.get_bytes(&path).await;
        assert_eq!(s, 200, "{href}");
        downloaded.push(file.clone());
        if file == format!("{id}.tar") {
            let (_, session) = server.get(&format!("/v1/sessions/{id}")).await;
            let mut want: Vec<String> = session["files"]
                .as_array()
                .unwrap()
                .iter()
                .map(|f| format!("{id}/{}", f.as_str().unwrap()))
                .collect();
            want.sort();
            let mut archive = tar::Archive::new(bytes.as_slice());
            let mut got = Vec::new();
            for entry in archive.entries().expect("a tar archive") {
                let mut entry = entry.expect("an archive entry");
                let name = entry.path().unwrap().display().to_string();
                let mut data = Vec::new();
                entry.read_to_end(&mut data).unwrap();
                let rel = name.strip_prefix(&format!("{id}/")).unwrap();
                assert!(
                    data == std::fs::read(dir.join(rel)).unwrap(),
                    "{name} in the archive differs from the session's"
                );
                got.push(name);
            }
            got.sort();
            assert_eq!(got, want, "the archive against the session's files");
        } else {
            let on_disk = std::fs::read(dir.join("results").join(&file)).unwrap();
            assert!(
                bytes == on_disk,
                "{file} downloaded differs from the session's"
            );
        }
        if file == "weights.exr" {
            let out = tempfile::tempdir().unwrap();
            let path = out.path().join("weights.exr");
            std::fs::write(&path, &bytes).unwrap();
            let (size, channels) = read_exr(&path);
            assert_eq!(size, (ROI as usize, ROI as usize));
            let names: Vec<&str> = channels.iter().map(|(n, _)| n.as_str()).collect();
            assert!(
                names.contains(&"w0.Y") && names.contains(&"residual.Y"),
                "{names:?}"
            );
        }
    }
    downloaded.sort();
    let mut offered = vec![
        format!("{id}.tar"),
        "estimate.json".into(),
        "estimate.sss".into(),
        "weights.exr".into(),
    ];
    offered.sort();
    assert_eq!(downloaded, offered);

    phases.push(("downloads", started.elapsed()));
    // Every control of the view is reached with Tab alone.
    browser
        .client
        .execute(
            "document.getElementById('results-title').scrollIntoView(); \
             document.getElementById('results-session').focus();",
            vec![],
        )
        .await
        .unwrap();
    // From the view's first control on.
    let mut reached = vec!["results-session".to_string()];
    for _ in 0..20 {
        let active = browser.client.active_element().await.unwrap();
        active.send_keys(TAB).await.unwrap();
        let active = browser.client.active_element().await.unwrap();
        reached.push(active.attr("id").await.unwrap().unwrap_or_default());
    }
    for control in CONTROLS {
        assert!(
            reached.iter().any(|id| id == control),
            "#{control} is not reached by Tab: {reached:?}"
        );
    }

    browser.assert_no_errors().await;
    phases.push(("keyboard and log", started.elapsed()));
    // Where the test's time goes (reported, not asserted).
    let mut last = Duration::ZERO;
    for (phase, at) in &phases {
        eprintln!("results view: {phase} {:.1} s", (*at - last).as_secs_f64());
        last = *at;
    }
    browser.close().await;
}
