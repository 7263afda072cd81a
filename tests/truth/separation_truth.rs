//! Direct/global separation against hw-sim's ground truth, end to end: a
//! reference and a material scan on the simulated rig (virtual clock, the
//! default protocol and bracket) through the real engine, then each
//! estimation pattern's separated global and direct images against the
//! subsurface and surface radiance hw-sim computes under the same projector
//! rasters (`Rig::truth_for_raster`).
//!
//! The comparison (docs/hdr-and-separation.md): every HDR image is
//! dark-subtracted (projector black), so product `i` of estimation pattern
//! `S` measures the scene under `E_i - E_black`, and separation runs with
//! β = 0. Every projector pixel is lit (at `S`'s level) in exactly two of
//! the four shifts, and the optics are linear in emitted light, so
//! `Σ_i (E_i - E_black) = 2 (E_S - E_black)` exactly. Hence the separation's
//! targets under `S` (with black subtracted) are
//!
//! ```text
//! true global = ½ Σ_i (sub_i - sub_black),   true direct = ½ Σ_i (dir_i - dir_black)
//! ```
//!
//! in hw-sim's radiance units. The HDR images are DN/s at unit gain; hw-sim
//! turns radiance `L` into `κ V(x) L` electrons/s (mono sensor, one band)
//! and electrons into DN at `1/K` DN per electron, so an HDR value is
//! `κ V(x) L / K` with `K` the session's conversion gain. That factor is
//! checked on its own (the white plate of the reference, and the products'
//! HDR totals) before the separation is judged, so no scale is fitted.
//!
//! ROI 256 without a margin (`capture.margin_mm = 0`): the default rig's
//! ROI captured alone, where the 64 separation cycles are 4 camera pixels a
//! period (the default 2 mm margin captures 336 px and widens them to
//! 5.25). (The simulated rig maps the pattern region onto the
//! ROI, so a smaller ROI squeezes the stripes to 1-2 camera pixels a period
//! and measures a different separation.)

use crate::engine_support;

use scatterscan::config::{Config, PlaneCompression, RawCompression};
use scatterscan::engine::request::ScanRequest;
use scatterscan::hdr::SensorModel;
use scatterscan::patterns::{self, estimation_patterns, separation_group, Axis, PatternId};
use scatterscan::session::Session;
use std::time::Instant;

const ROI: usize = 256;
const FREQUENCIES: [u32; 4] = [4, 8, 16, 32];

fn raster(id: PatternId, session: &Session) -> hw_sim::GreyRaster {
    let rig = session.rig();
    let img = patterns::render(
        &id,
        rig.projector.width,
        rig.projector.height,
        rig.pattern_region,
    )
    .expect("render a protocol pattern");
    hw_sim::GreyRaster {
        width: img.width,
        height: img.height,
        data: img.data,
    }
}

/// Mean over the lines along `axis` of the amplitude of the `cycles`-cycle
/// Fourier component: `|Σ_k img_k e^{-2πi c k/N}| · 2/N`. The pattern region
/// maps onto the ROI (scale 1, turned by 0.4°), so a line holds `cycles`
/// whole periods and neither the mean nor the other harmonics leak into it.
fn amplitude(img: &[f64], n: usize, axis: Axis, cycles: u32) -> f64 {
    let w = std::f64::consts::TAU * f64::from(cycles) / n as f64;
    let mut total = 0.0;
    for line in 0..n {
        let (mut re, mut im) = (0.0, 0.0);
        for k in 0..n {
            let v = match axis {
                Axis::X => img[line * n + k],
                Axis::Y => img[k * n + line],
            };
            re += v * (w * k as f64).cos();
            im -= v * (w * k as f64).sin();
        }
        total += re.hypot(im) * 2.0 / n as f64;
    }
    total / n as f64
}

#[derive(Default, Clone, Copy)]
struct Sums {
    sep_global: f64,
    true_global: f64,
    /// Σ (separated - true)², Σ true² of the global images.
    err2: f64,
    true2: f64,
    sep_amp: f64,
    true_amp: f64,
    sep_direct: f64,
    true_direct: f64,
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn separation_bias_against_hw_sim_truth() {
    let t0 = Instant::now();
    let dir = tempfile::tempdir().unwrap();
    let mut config = Config::default();
    config.capture.default_roi_size = ROI;
    // No margin: the captured region is the 256 px ROI, so the stripes
    // fall at 4 camera pixels a period (a margin widens them).
    config.capture.margin_mm = 0.0;
    // Images stored as they are: this test is about the light, not how
    // images are stored (and the encoding is CPU it does not need).
    config.capture.raw_compression = RawCompression::None;
    config.capture.plane_compression = PlaneCompression::None;
    let service = engine_support::start(config, dir.path()).await;
    let (plate, material) = engine_support::reference_and_scan(
        &service,
        ScanRequest {
            estimate: Some(false),
            ..ScanRequest::default()
        },
    )
    .await;
    let capture_s = t0.elapsed().as_secs_f64();

    crate::assert_stored_uncompressed(&material, "capture.raw/plane_compression");

    let rig = material.rig().clone();
    assert_eq!((rig.roi.width, rig.roi.height), (ROI, ROI));
    assert_eq!(
        rig.pattern_region.width % 256,
        0,
        "4 projector pixels a period"
    );
    let sim = service.sim_rig().expect("a simulated rig");
    let sc = sim.config().sensor.clone();
    assert_eq!(sim.settings().roi.width, ROI);
    assert!(sc.cfa.is_none() && sim.config().scene.material.bands() == 1);
    let model: SensorModel = rig
        .sensor_model_as(&material.dir().join("manifest.json"))
        .unwrap();
    // HDR value (DN/s at unit gain) per unit of hw-sim radiance, per pixel.
    let n = ROI * ROI;
    let factor: Vec<f64> = (0..n)
        .map(|i| {
            let (x, y) = (rig.roi.x + i % ROI, rig.roi.y + i / ROI);
            sc.electrons_per_s_per_radiance * sc.vignette(x, y) / model.conversion_gain_e_per_dn
        })
        .collect();
    let plane = |planes: &scatterscan::session::Planes, name: &str| -> Vec<f64> {
        let p = planes.get(name).unwrap_or_else(|| panic!("plane {name}"));
        assert_eq!((p.width, p.height), (ROI, ROI));
        p.data.iter().map(|&v| f64::from(v)).collect()
    };

    // 1. The unit factor, on the plate under the 32 estimation patterns:
    //    HDR(S) = factor · ρ(x) (E_S - E_black).
    sim.set_target(hw_sim::Target::Plate);
    let black = sim
        .truth_for_raster(&raster(PatternId::Black, &plate))
        .unwrap();
    let (mut got, mut want) = (0.0, 0.0);
    for e in estimation_patterns() {
        let id = PatternId::Estimation(e);
        let t = sim.truth_for_raster(&raster(id, &plate)).unwrap();
        let hdr = plane(&plate.read_hdr(&id.to_string()).unwrap(), "Y");
        for i in 0..n {
            got += hdr[i];
            want += factor[i] * f64::from(t.direct[0][i] - black.direct[0][i]);
        }
    }
    let plate_ratio = got / want;

    // 2. The material under every product, and the separation's targets.
    sim.set_target(hw_sim::Target::Material);
    let black = sim
        .truth_for_raster(&raster(PatternId::Black, &material))
        .unwrap();
    let (mut hdr_got, mut hdr_want) = (0.0, 0.0);
    let mut per_freq = [Sums::default(); 4];
    for e in estimation_patterns() {
        let mut true_global = vec![0.0f64; n];
        let mut true_direct = vec![0.0f64; n];
        for product in separation_group(e) {
            let t = sim.truth_for_raster(&raster(product, &material)).unwrap();
            let hdr = plane(&material.read_hdr(&product.to_string()).unwrap(), "Y");
            for i in 0..n {
                let sub = factor[i] * f64::from(t.subsurface[0][i] - black.subsurface[0][i]);
                let dir = factor[i] * f64::from(t.direct[0][i] - black.direct[0][i]);
                true_global[i] += 0.5 * sub;
                true_direct[i] += 0.5 * dir;
                hdr_got += hdr[i];
                hdr_want += sub + dir;
            }
        }
        let sep = material.read_separated(&e.to_string()).unwrap();
        let global = plane(&sep, "global.Y");
        let direct = plane(&sep, "direct.Y");
        let valid = plane(&sep, "valid");
        assert!(
            valid.iter().all(|&v| v == 1.0),
            "{e}: every pixel separates"
        );
        let s = &mut per_freq[FREQUENCIES.iter().position(|&c| c == e.cycles).unwrap()];
        for i in 0..n {
            s.sep_global += global[i];
            s.true_global += true_global[i];
            s.err2 += (global[i] - true_global[i]).powi(2);
            s.true2 += true_global[i].powi(2);
            s.sep_direct += direct[i];
            s.true_direct += true_direct[i];
        }
        s.sep_amp += amplitude(&global, ROI, e.axis, e.cycles);
        s.true_amp += amplitude(&true_global, ROI, e.axis, e.cycles);
    }
    let hdr_ratio = hdr_got / hdr_want;
    let all = per_freq.iter().fold(Sums::default(), |a, s| Sums {
        sep_global: a.sep_global + s.sep_global,
        true_global: a.true_global + s.true_global,
        err2: a.err2 + s.err2,
        true2: a.true2 + s.true2,
        sep_amp: a.sep_amp + s.sep_amp,
        true_amp: a.true_amp + s.true_amp,
        sep_direct: a.sep_direct + s.sep_direct,
        true_direct: a.true_direct + s.true_direct,
    });
    let global_ratio = all.sep_global / all.true_global;
    let direct_ratio = all.sep_direct / all.true_direct;
    let total_ratio = (all.sep_global + all.sep_direct) / (all.true_global + all.true_direct);
    let freq_ratio: Vec<f64> = per_freq
        .iter()
        .map(|s| s.sep_global / s.true_global)
        .collect();
    let rel_rmse: Vec<f64> = per_freq.iter().map(|s| (s.err2 / s.true2).sqrt()).collect();
    let retained: Vec<f64> = per_freq.iter().map(|s| s.sep_amp / s.true_amp).collect();
    println!(
        "{}",
        serde_json::json!({
            "roi": ROI,
            "pattern_region": rig.pattern_region,
            "plate_hdr_over_truth": plate_ratio,
            "products_hdr_over_truth": hdr_ratio,
            "global_ratio": global_ratio,
            "global_ratio_per_frequency": freq_ratio,
            "global_rel_rmse_per_frequency": rel_rmse,
            "retained_amplitude_per_frequency": retained,
            "direct_ratio": direct_ratio,
            "total_ratio": total_ratio,
            "frequencies": FREQUENCIES,
            "capture_seconds": capture_s,
            "seconds": t0.elapsed().as_secs_f64(),
        })
    );
    service.shutdown().await;

    // The unit factor holds: the capture chain (HDR merge of dark-subtracted
    // brackets) reproduces hw-sim's radiance, so what follows is the
    // separation's own bias, not a scale error (measured: 1 ± 2e-5).
    assert!((plate_ratio - 1.0).abs() < 5e-3, "plate: {plate_ratio}");
    assert!((hdr_ratio - 1.0).abs() < 5e-3, "products: {hdr_ratio}");
    // Short-range subsurface light carries the stripes, so `2·min` misses
    // part of the global light and `max - min` counts it as direct
    // (measured: 0.972 of the global, 1.36x the surface reflection; the
    // physically based acceptance data, whose low-order light is tighter:
    // about 0.90 and 2.1x).
    assert!(
        (0.85..0.98).contains(&global_ratio),
        "separated / true global = {global_ratio}: low by several per cent"
    );
    assert!(
        (1.3..3.0).contains(&direct_ratio),
        "separated direct / true surface reflection = {direct_ratio}"
    );
    // Light is moved, not lost: max + min over four shifts equals half
    // their sum up to the stripes' harmonics (measured: 1.0001).
    assert!(
        (total_ratio - 1.0).abs() < 0.02,
        "separated / true global + direct = {total_ratio}"
    );
    // The mean of every estimation pattern is 1/2, so the loss of the mean
    // is set by the stripes alone, whatever the sinusoid's frequency
    // (measured: spread 0.0024).
    let spread = freq_ratio.iter().cloned().fold(f64::MIN, f64::max)
        - freq_ratio.iter().cloned().fold(f64::MAX, f64::min);
    assert!(spread < 0.01, "per frequency: {freq_ratio:?}");
    // Relative RMSE: the bias plus the heterogeneous part of it (measured
    // 0.043-0.048), far above the noise of one HDR image.
    assert!(
        rel_rmse.iter().all(|e| (0.03..0.20).contains(e)),
        "relative RMSE of the global images: {rel_rmse:?}"
    );
    // The higher the estimation frequency, the larger the share of the true
    // global amplitude that is short-range light, and the more of it is
    // lost; at any frequency above 0 that share is at least the one in the
    // mean (long-range light's response falls first), so every retention
    // lies below the mean ratio (measured: 0.961, 0.951, 0.939, 0.932; the
    // acceptance data: 0.88, 0.82, 0.70, 0.53).
    assert!(
        retained.windows(2).all(|w| w[1] < w[0] - 0.005),
        "retained amplitude must fall with frequency: {retained:?}"
    );
    assert!(
        retained[0] < global_ratio && (0.80..0.97).contains(&retained[0]),
        "retained amplitude at 4 cycles: {retained:?}"
    );
    assert!(
        retained[3] < 0.94 && retained[3] < retained[0] - 0.02,
        "retained amplitude at 32 cycles: {retained:?}"
    );
}
