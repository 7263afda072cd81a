//! Margin capture on the simulated rig, through the real engine
//! (`docs/configuration.md`, "Margin"): the camera reads out the ROI grown
//! by `capture.margin_mm`, the pattern region lights all of it, the
//! estimator fits weights over the margin and the session reports the ROI.
//!
//! The border-bias check compares with hw-sim's ground truth, never with
//! the estimator's own prediction: the total albedo `Σ_h W_h` of the
//! stored estimate within a band along the reported ROI's border against
//! the subsurface radiance hw-sim computes under unit irradiance
//! everywhere (`Rig::truth_uniform`, cropped to the ROI). The same frames
//! fitted over the ROI alone (margin 0, as if the camera had read out only
//! the ROI while the projector lit around it, as a real projector does)
//! must be clearly worse there: the light scattering in from the lit margin
//! is not in that model and inflates the border weights.
//!
//! A small ROI keeps it quick (64 px, margin 1 mm = 20 px at the default
//! pitch); the separation stripes then fall at 104/64 = 1.6 camera pixels
//! a period, which the default fit of the total images does not depend on.

use crate::engine_support;

use scatterscan::config::Config;
use scatterscan::engine::process::{self, WEIGHTS_FILE};
use scatterscan::engine::request::{EstimatorSettings, ScanRequest};
use scatterscan::estimator::{self, relight, ChannelData, ScatteringModel};
use scatterscan::image::{Plane, Rect};
use scatterscan::patterns;
use scatterscan::rig::Rig;
use std::time::Instant;

const ROI: usize = 64;
const MARGIN_MM: f64 = 1.0;
/// 1 mm at the default 0.05 mm pitch.
const MARGIN: usize = 20;
/// Width of the border band judged, pixels.
const BAND: usize = 8;

/// The first band of hw-sim's truth (over the captured region) inside `roi`.
fn crop(truth: &hw_sim::Truth, roi: Rect) -> Vec<f32> {
    let t = truth.roi;
    assert!(roi.x >= t.x && roi.y >= t.y);
    assert!(roi.x + roi.width <= t.x + t.width && roi.y + roi.height <= t.y + t.height);
    let mut out = Vec::new();
    for y in roi.y..roi.y + roi.height {
        let row = (y - t.y) * t.width + (roi.x - t.x);
        out.extend_from_slice(&truth.bands[0][row..row + roi.width]);
    }
    out
}

/// Whether ROI pixel (x, y) of a `n x n` ROI lies within `BAND` of its border.
fn in_band(x: usize, y: usize, n: usize) -> bool {
    x.min(y).min(n - 1 - x).min(n - 1 - y) < BAND
}

/// Relative bias (mean of `pred - truth` over the mean truth) and relative
/// RMSE over the border band and over the interior.
#[derive(Debug, Clone, Copy)]
struct Errors {
    band_bias: f64,
    band_rel_rmse: f64,
    interior_bias: f64,
    interior_rel_rmse: f64,
}

fn errors(pred: &[f32], truth: &[f32], n: usize) -> Errors {
    let (mut bd, mut bt, mut bd2, mut bt2, mut nb) = (0.0f64, 0.0f64, 0.0f64, 0.0f64, 0usize);
    let (mut id, mut it, mut id2, mut it2) = (0.0f64, 0.0f64, 0.0f64, 0.0f64);
    for y in 0..n {
        for x in 0..n {
            let (p, t) = (f64::from(pred[y * n + x]), f64::from(truth[y * n + x]));
            if in_band(x, y, n) {
                bd += p - t;
                bt += t;
                bd2 += (p - t) * (p - t);
                bt2 += t * t;
                nb += 1;
            } else {
                id += p - t;
                it += t;
                id2 += (p - t) * (p - t);
                it2 += t * t;
            }
        }
    }
    assert!(nb > 0 && bt > 0.0 && it2 > 0.0);
    Errors {
        band_bias: bd / bt,
        band_rel_rmse: (bd2 / bt2).sqrt(),
        interior_bias: id / it,
        interior_rel_rmse: (id2 / it2).sqrt(),
    }
}

/// `Σ_h W_h` per pixel.
fn total_albedo(model: &ScatteringModel) -> Vec<f32> {
    let n = model.weights[0].data.len();
    (0..n)
        .map(|i| model.weights.iter().map(|w| w.data[i]).sum())
        .collect()
}

/// 8-bit grey PNG `name` of `session`'s previews, decoded: size and pixels.
fn preview_png(session: &scatterscan::session::Session, name: &str) -> ((u32, u32), Vec<u8>) {
    let bytes = std::fs::read(session.dir().join(process::PREVIEW_DIR).join(name)).unwrap();
    let mut reader = png::Decoder::new(std::io::Cursor::new(bytes))
        .read_info()
        .unwrap();
    let mut buf = vec![0; reader.output_buffer_size()];
    let info = reader.next_frame(&mut buf).unwrap();
    assert_eq!(info.color_type, png::ColorType::Grayscale, "{name}");
    buf.truncate(info.buffer_size());
    ((info.width, info.height), buf)
}

/// The estimate's previews cover the reported ROI, state their scales, and
/// the albedo preview is the stored weights' sum on the sRGB curve with 1
/// as white (the curve restated here, IEC 61966-2-1).
fn assert_previews(session: &scatterscan::session::Session, model: &ScatteringModel) {
    let scales: serde_json::Value = session.read_json(process::PREVIEW_SCALES_FILE).unwrap();
    let gaussians = model.weights.len();
    let mut names = vec![
        "albedo.png".to_string(),
        "rho.png".into(),
        "relit-uniform.png".into(),
        "residual.png".into(),
    ];
    names.extend((0..gaussians).map(|g| format!("w{g}.png")));
    assert_eq!(scales.as_object().unwrap().len(), names.len(), "{scales}");
    for name in &names {
        let white = scales[name]["white"].as_f64().unwrap_or(0.0);
        assert!(
            white > 0.0 && scales[name]["unit"].is_string(),
            "{name}: {scales}"
        );
        assert_eq!(
            preview_png(session, name).0,
            (ROI as u32, ROI as u32),
            "{name}"
        );
    }
    let srgb = |v: f32| {
        let v = f64::from(v.clamp(0.0, 1.0));
        let e = if v <= 0.0031308 {
            12.92 * v
        } else {
            1.055 * v.powf(1.0 / 2.4) - 0.055
        };
        (e * 255.0).round()
    };
    let (_, albedo) = preview_png(session, "albedo.png");
    for (px, a) in albedo.iter().zip(total_albedo(model)) {
        assert!(
            (f64::from(*px) - srgb(a)).abs() <= 1.0,
            "albedo {a} shown as {px}"
        );
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn margin_is_captured_fitted_and_not_reported_and_removes_the_border_bias() {
    let t0 = Instant::now();
    let dir = tempfile::tempdir().unwrap();
    let mut config = Config::default();
    config.capture.default_roi_size = ROI;
    config.capture.margin_mm = MARGIN_MM;
    config.capture.exposures_s = vec![0.16, 0.69, 3.0];
    // This test is about the light, not how images are stored.
    config.capture.raw_compression = scatterscan::config::RawCompression::None;
    config.capture.plane_compression = scatterscan::config::PlaneCompression::None;
    // The margin is tested, at three fixed exposures a pattern (the
    // adaptive default is exposure_truth's).
    config.capture.bracket = scatterscan::config::BracketMode::Fixed;
    config.estimator.gaussians = 4;
    config.estimator.heldout = 0;
    config.estimator.max_outer_iterations = 30;
    assert_eq!(config.capture.margin_px(), MARGIN);
    let service = engine_support::start(config, dir.path()).await;
    let (plate, material) =
        engine_support::reference_and_scan(&service, ScanRequest::default()).await;
    let scan_s = t0.elapsed().as_secs_f64();

    // What the session records and holds: frames of the captured region,
    // results of the reported ROI.
    let rig = material.rig().clone();
    let side = ROI + 2 * MARGIN;
    let sim = service.sim_rig().expect("a simulated rig");
    let (sw, sh) = (sim.config().sensor.width, sim.config().sensor.height);
    let roi = Rect::new((sw - ROI) / 2, (sh - ROI) / 2, ROI, ROI);
    let captured = Rect::new(roi.x - MARGIN, roi.y - MARGIN, side, side);
    assert_eq!(rig.roi, captured, "rig.roi is the captured region");
    assert_eq!(rig.reported_roi, Some(roi));
    assert_eq!(plate.rig().roi, captured);
    let s = sim.settings().roi;
    assert_eq!(
        Rect::new(s.x, s.y, s.width, s.height),
        captured,
        "the camera reads out ROI and margin"
    );
    assert_eq!(process::separation_period_px(&rig), side as f64 / 64.0);
    for session in [&material, &plate] {
        let raw = session.read_raw("black", 0).unwrap();
        assert_eq!((raw.width, raw.height), (side, side));
        let last = session.manifest().plan.last().unwrap();
        let hdr = session.read_hdr(last).unwrap();
        let y = hdr.get("Y").unwrap();
        assert_eq!((y.width, y.height), (side, side));
    }
    // The pattern region lights the whole captured region, to its corners:
    // the plate under two estimation patterns a quarter period apart
    // (0.5 + 0.5 cos and 0.5 + 0.5 sin: their sum is at least 0.29).
    let lit: Vec<Plane<f32>> = [0usize, 2]
        .iter()
        .map(|&i| {
            let id = patterns::estimation_sequence()[i].to_string();
            assert!(id.ends_with(["p000", "p090"][i / 2]), "{id}");
            plate.read_hdr(&id).unwrap().get("Y").unwrap().clone()
        })
        .collect();
    let at = |x: usize, y: usize| f64::from(lit[0].get(x, y) + lit[1].get(x, y));
    let mean = (0..side * side)
        .map(|i| at(i % side, i / side))
        .sum::<f64>()
        / (side * side) as f64;
    for (x0, y0) in [(0, 0), (side - 3, 0), (0, side - 3), (side - 3, side - 3)] {
        let corner = (y0..y0 + 3)
            .flat_map(|y| (x0..x0 + 3).map(move |x| (x, y)))
            .map(|(x, y)| at(x, y))
            .sum::<f64>()
            / 9.0;
        assert!(
            corner > 0.1 * mean,
            "the captured region's corner at ({x0}, {y0}) is unlit: {corner} (mean {mean})"
        );
    }

    let stored = process::read_estimate(&material).unwrap();
    let weights = material.read_planes(WEIGHTS_FILE).unwrap();
    for name in weights.names() {
        let p = weights.get(name).unwrap();
        assert_eq!((p.width, p.height), (ROI, ROI), "{WEIGHTS_FILE} {name}");
    }
    assert!(weights.get("rho.Y").is_some(), "total input fits ρ");
    assert_previews(&material, &stored.models[0]);
    let summary: serde_json::Value = material.read_json(process::SUMMARY_FILE).unwrap();
    assert_eq!(summary["roi"], serde_json::to_value(roi).unwrap());
    assert_eq!(
        summary["captured_region"],
        serde_json::to_value(captured).unwrap()
    );
    assert_eq!(summary["margin_px"], MARGIN);
    let sss = std::fs::read(material.dir().join(process::SSS_FILE)).unwrap();
    let sss = scatterscan::estimator::sss::read_sss(&sss[..]).unwrap();
    assert_eq!(
        (sss.channels[0].width(), sss.channels[0].height()),
        (ROI, ROI)
    );

    // Border bias against hw-sim's truth: the stored estimate (margin
    // fitted) and the same frames fitted over the ROI alone.
    let with = stored.models[0].clone();
    let params = EstimatorSettings::default()
        .resolve(service.config())
        .unwrap();
    let t1 = Instant::now();
    let without = {
        let (plate, material, rig) = (plate.clone(), material.clone(), rig.clone());
        tokio::task::spawn_blocking(move || {
            let input = process::load_input(&plate, &material, params.input).unwrap();
            let (inner, margin) = process::reported_in_image(&rig, side, side).unwrap();
            assert_eq!(
                (inner, margin),
                (Rect::new(MARGIN, MARGIN, ROI, ROI), MARGIN)
            );
            let cfg = estimator::EstimatorConfig {
                margin_px: 0,
                ..process::estimator_config(&params, process::separation_period_px(&rig))
            };
            let data = ChannelData {
                irradiance: &input.irradiance[0],
                observed: &input.observed[0],
                valid: Some(&input.valid),
            };
            estimator::estimate(&data, inner, &cfg).unwrap().model()
        })
        .await
        .unwrap()
    };
    let without_s = t1.elapsed().as_secs_f64();
    let truth = crop(&sim.truth_uniform(), roi);
    let e_with = errors(&total_albedo(&with), &truth, ROI);
    let e_without = errors(&total_albedo(&without), &truth, ROI);

    // The same under unit light over the ROI only, relit by each estimate
    // and rendered by hw-sim (light that leaves the ROI is lost in both).
    let inside = |x: f64, y: f64| {
        let (x, y) = (x.floor() as i64, y.floor() as i64);
        let (x0, y0) = (roi.x as i64, roi.y as i64);
        f64::from(u8::from(
            x >= x0 && y >= y0 && x < x0 + ROI as i64 && y < y0 + ROI as i64,
        ))
    };
    let lit_truth = crop(&sim.truth_under(&inside), roi);
    let light = Plane::filled(ROI, ROI, 1.0f32);
    let r_with = errors(&relight(&with, &light).unwrap().data, &lit_truth, ROI);
    let r_without = errors(&relight(&without, &light).unwrap().data, &lit_truth, ROI);
    println!(
        "ROI {ROI}, margin {MARGIN} px, band {BAND} px; scan and fit {scan_s:.1} s, fit without margin {without_s:.1} s"
    );
    println!("Σ W_h vs truth_uniform: with margin {e_with:?}");
    println!("Σ W_h vs truth_uniform: without     {e_without:?}");
    println!(
        "Σ W_h bias by distance from the border: with {:?}, without {:?}",
        rings(&total_albedo(&with), &truth, ROI),
        rings(&total_albedo(&without), &truth, ROI)
    );
    println!("relit uniform over the ROI vs hw-sim: with margin {r_with:?}");
    println!("relit uniform over the ROI vs hw-sim: without     {r_without:?}");

    // Without the margin the light scattering in from the lit margin
    // inflates the border weights: a border pixel receives close to half
    // its light from beyond the ROI (measured: +83 % over the band, +129 %
    // on the outermost two pixels). With the margin fitted the band is
    // within a few percent of the truth (measured -2.6 %), like the
    // interior.
    assert!(
        e_without.band_bias > 0.3,
        "the fit over the ROI alone should overestimate the border albedo: {e_without:?}"
    );
    assert!(
        e_with.band_bias.abs() < 0.1,
        "with the margin fitted the border albedo should be within 10 %: {e_with:?}"
    );
    assert!(
        e_with.band_rel_rmse < 0.25 * e_without.band_rel_rmse,
        "the margin should cut the border error at least fourfold: {e_with:?} vs {e_without:?}"
    );
    assert!(
        r_with.band_rel_rmse < 0.4 * r_without.band_rel_rmse,
        "relit near the border: {r_with:?} vs {r_without:?}"
    );
    // Issue 12's target: with the margin fitted the border band is within
    // twice the interior's error (measured 0.031 against 0.022 relit, 0.042
    // against 0.033 in Σ W_h).
    assert!(
        r_with.band_rel_rmse < 2.0 * r_with.interior_rel_rmse
            && e_with.band_rel_rmse < 2.0 * e_with.interior_rel_rmse,
        "border band against the interior: relit {r_with:?}, Σ W_h {e_with:?}"
    );
    // On a 64 px ROI the inflation reaches the middle too (measured
    // +20 % without the margin, -2.5 % with it).
    assert!(
        e_with.interior_bias.abs() < 0.05
            && e_with.interior_rel_rmse < 0.5 * e_without.interior_rel_rmse,
        "{e_with:?} vs {e_without:?}"
    );
}

#[test]
fn roi_plus_margin_must_fit_the_sensor_and_is_clipped_at_its_edge() {
    // hw-sim's camera is 640x480: a 256 ROI with 6 mm (120 px) a side
    // would be 496 px tall.
    let mut config = Config::default();
    config.capture.margin_mm = 6.0;
    config.validate().unwrap();
    let msg = match Rig::open(&config) {
        Ok(_) => panic!("a 496 px tall captured region on a 480 px sensor was accepted"),
        Err(e) => e.to_string(),
    };
    assert!(
        msg.contains("capture.margin_mm") && msg.contains("120 px") && msg.contains("640x480"),
        "{msg}"
    );

    // An ROI at the sensor's corner keeps its margin only inward.
    let mut config = Config::default();
    config.capture.roi = Some(Rect::new(0, 10, 32, 32));
    config.capture.margin_mm = 1.0;
    let rig = Rig::open(&config).unwrap();
    let t = rig.template();
    assert_eq!(t.roi, Rect::new(0, 0, 52, 62));
    assert_eq!(t.reported_roi, Some(Rect::new(0, 10, 32, 32)));
    assert_eq!(t.margin_px(), 20);
    assert_eq!(
        process::reported_in_image(t, 52, 62).unwrap(),
        (Rect::new(0, 10, 32, 32), 20)
    );

    // No margin: the captured region is the ROI (sessions as before).
    let mut config = Config::default();
    config.capture.margin_mm = 0.0;
    let rig = Rig::open(&config).unwrap();
    assert_eq!(rig.template().roi, Rect::new(192, 112, 256, 256));
    assert_eq!(rig.template().margin_px(), 0);
}

/// Relative bias per distance from the ROI's border (rings 0-1, 2-3, 4-7,
/// 8-15, 16-...), printed for the docs.
fn rings(pred: &[f32], truth: &[f32], n: usize) -> Vec<(usize, f64)> {
    let edges = [0usize, 2, 4, 8, 16, usize::MAX];
    edges
        .windows(2)
        .map(|w| {
            let (mut d, mut t) = (0.0f64, 0.0f64);
            for y in 0..n {
                for x in 0..n {
                    let r = x.min(y).min(n - 1 - x).min(n - 1 - y);
                    if r >= w[0] && r < w[1] {
                        d += f64::from(pred[y * n + x] - truth[y * n + x]);
                        t += f64::from(truth[y * n + x]);
                    }
                }
            }
            (w[0], d / t)
        })
        .collect()
}

/// The default margin, from the physics (`docs/configuration.md`,
/// "Margin"): of the subsurface light a border pixel of a uniformly lit
/// material receives (hw-sim's own transport, its default materials), the
/// share that enters beyond a distance `m` outside the ROI. Close to half
/// of it comes from outside the ROI at all; beyond the default margin
/// (2 mm, 40 px) less than 2 % is left, where 1 mm would leave several
/// percent (measured mean / max over the border: 39 / 43 %, 11.7 / 15.8 %
/// at 10 px, 4.9 / 7.3 % at 20 px, 0.9 / 1.5 % at 40 px).
#[test]
fn margin_default_holds_the_light_reaching_the_border() {
    let config = Config::default();
    assert_eq!(config.capture.margin_px(), 40);
    let rig = Rig::open(&config).unwrap();
    let sim = rig.sim().expect("the simulated rig");
    let roi = rig.template().reported();
    let captured = rig.template().roi;
    let all = sim.truth_uniform();
    assert_eq!(all.roi.width, captured.width);
    // The middle half of each side of the ROI's outermost ring (corners
    // receive light from two sides).
    let border: Vec<(usize, usize)> = (roi.width / 4..3 * roi.width / 4)
        .flat_map(|i| {
            [
                (roi.x + i, roi.y),
                (roi.x + i, roi.y + roi.height - 1),
                (roi.x, roi.y + i),
                (roi.x + roi.width - 1, roi.y + i),
            ]
        })
        .collect();
    let at = |t: &hw_sim::Truth, (x, y): (usize, usize)| {
        f64::from(t.bands[0][(y - t.roi.y) * t.roi.width + (x - t.roi.x)])
    };
    let share = |m: usize| {
        let (x0, y0) = (roi.x as f64 - m as f64, roi.y as f64 - m as f64);
        let (x1, y1) = (
            x0 + (roi.width + 2 * m) as f64,
            y0 + (roi.height + 2 * m) as f64,
        );
        let beyond =
            sim.truth_under(&|x, y| f64::from(u8::from(!(x >= x0 && x < x1 && y >= y0 && y < y1))));
        let shares: Vec<f64> = border
            .iter()
            .map(|&p| at(&beyond, p) / at(&all, p))
            .collect();
        let mean = shares.iter().sum::<f64>() / shares.len() as f64;
        let max = shares.iter().cloned().fold(0.0, f64::max);
        (mean, max)
    };
    let shares: Vec<(usize, (f64, f64))> = [0usize, 10, 20, 40]
        .iter()
        .map(|&m| (m, share(m)))
        .collect();
    println!(
        "share of a border pixel's light from beyond m px outside the ROI (mean, max): {shares:?}"
    );
    let (s0, s10, s20, s40) = (shares[0].1, shares[1].1, shares[2].1, shares[3].1);
    // Below one half: a border pixel's own low-order light enters inside.
    assert!((0.3..0.5).contains(&s0.0), "{shares:?}");
    assert!(s0.0 > s10.0 && s10.0 > s20.0 && s20.0 > s40.0, "{shares:?}");
    assert!(s20.1 > 0.03, "1 mm would leave several percent: {shares:?}");
    assert!(
        s40.1 < 0.02,
        "the default margin leaves under 2 %: {shares:?}"
    );
}
