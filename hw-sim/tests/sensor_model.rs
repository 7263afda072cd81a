//! Frames against the sensor model written out by hand: mean and variance
//! versus exposure and gain, black level, saturation (well and ADC), the
//! exact Poisson regime, bit depth, binning and the Bayer filter.

mod common;

use common::*;
use hw_sim::{Cfa, Rect, Target};

const KAPPA: f64 = 45_000.0;
const DARK: f64 = 2.0;
const READ: f64 = 3.0;
const WELL: f64 = 10_000.0;

/// The plate under full white returns albedo 0.95 x irradiance 1.
fn plate_rate() -> f64 {
    KAPPA * 0.95
}

fn expect_stats(v: &[u16], mean: f64, var: f64, what: &str) {
    let (m, s2) = mean_var(v);
    let se = (var / v.len() as f64).sqrt();
    assert!(
        (m - mean).abs() < 4.0 * se + 0.05,
        "{what}: mean {m} vs {mean}"
    );
    assert!(
        (s2 / var - 1.0).abs() < 0.08,
        "{what}: variance {s2} vs {var}"
    );
}

#[test]
fn mean_and_variance_follow_exposure_and_gain() {
    let rig = rig(plain_config());
    rig.set_target(Target::Plate);
    let roi = Rect::new(32, 16, 64, 64);
    for (t, g) in [
        (0.005, 1.0),
        (0.02, 1.0),
        (0.05, 1.0),
        (0.02, 2.0),
        (0.02, 4.0),
        (0.01, 3.5),
    ] {
        rig.configure(settings(roi, 12, g, 64.0)).unwrap();
        let f = rig.capture(&white(), t, 10.0).unwrap();
        assert_eq!((f.width, f.height, f.bits), (64, 64, 12));
        assert!((f.exposure_s - t).abs() < 1e-12);
        let lambda = (plate_rate() + DARK) * t;
        let gk = g * 4095.0 / WELL;
        expect_stats(
            &f.pixels,
            64.0 + gk * lambda,
            gk * gk * (lambda + READ * READ) + 1.0 / 12.0,
            &format!("t={t} g={g}"),
        );
    }
}

#[test]
fn black_level_and_read_noise_in_the_dark() {
    let rig = rig(plain_config());
    rig.set_target(Target::Plate);
    let roi = Rect::new(0, 0, 64, 64);
    let black = hw_sim::GreyRaster::filled(PW, PH, 0);
    for level in [64.0, 300.0] {
        rig.configure(settings(roi, 12, 1.0, level)).unwrap();
        let f = rig.capture(&black, 1e-4, 10.0).unwrap();
        // Projector black still leaks 1 % of white.
        let lambda = (0.01 * plate_rate() + DARK) * 1e-4;
        let k = 4095.0 / WELL;
        expect_stats(
            &f.pixels,
            level + k * lambda,
            k * k * (lambda + 9.0) + 1.0 / 12.0,
            "dark",
        );
    }
}

#[test]
fn saturation_at_the_adc_and_at_the_well() {
    let rig = rig(plain_config());
    rig.set_target(Target::Plate);
    let roi = Rect::new(0, 0, 64, 64);
    // Well overflows (21375 e > 10000 e) and black + full scale clips.
    rig.configure(settings(roi, 12, 1.0, 64.0)).unwrap();
    let f = rig.capture(&white(), 0.5, 10.0).unwrap();
    assert!(f.pixels.iter().all(|&v| v == 4095));
    // The ADC clips long before the well at high gain (3000 e, gain 4).
    rig.configure(settings(roi, 12, 4.0, 64.0)).unwrap();
    let f = rig.capture(&white(), 3000.0 / plate_rate(), 10.0).unwrap();
    assert!(f.pixels.iter().all(|&v| v == 4095));
    // With no black offset at 16 bits the full well maps to full scale and
    // only read noise spreads it: about half the pixels clip at 65535, the
    // rest sit a few read-noise σ (6.55 DN/e x 3 e) below.
    rig.configure(settings(roi, 16, 1.0, 0.0)).unwrap();
    let f = rig.capture(&white(), 0.5, 10.0).unwrap();
    let clipped = f.pixels.iter().filter(|&&v| v == 65535).count() as f64 / f.pixels.len() as f64;
    assert!((0.4..0.6).contains(&clipped), "{clipped}");
    assert!(f
        .pixels
        .iter()
        .all(|&v| v as f64 > 65535.0 - 6.0 * 6.5535 * READ));
}

#[test]
fn low_light_is_exactly_poisson() {
    let mut c = plain_config();
    c.sensor.read_noise_e = 0.0;
    c.sensor.dark_current_e_per_s = 0.0;
    // k = 1 DN per electron at unity gain.
    c.sensor.full_well_e = 4095.0;
    let rig = rig(c);
    rig.set_target(Target::Plate);
    rig.configure(settings(Rect::new(0, 0, 128, 96), 12, 1.0, 0.0))
        .unwrap();
    let f = rig.capture(&white(), 3.0 / plate_rate(), 10.0).unwrap();
    let lambda = plate_rate() * f.exposure_s;
    assert!((2.5..3.5).contains(&lambda));
    let (m, v) = mean_var(&f.pixels);
    let n = f.pixels.len() as f64;
    assert!(
        (m - lambda).abs() < 4.0 * (lambda / n).sqrt(),
        "{m} vs {lambda}"
    );
    assert!((v / lambda - 1.0).abs() < 0.08, "{v} vs {lambda}");
    let zeros = f.pixels.iter().filter(|&&v| v == 0).count() as f64 / n;
    let p0 = (-lambda).exp();
    assert!(
        (zeros - p0).abs() < 4.0 * (p0 * (1.0 - p0) / n).sqrt(),
        "{zeros} vs {p0}"
    );
}

#[test]
fn bit_depth_scales_the_conversion() {
    let rig = rig(plain_config());
    rig.set_target(Target::Plate);
    let roi = Rect::new(0, 0, 64, 64);
    let t = 0.02;
    let lambda = (plate_rate() + DARK) * t;
    for (bits, black) in [(8u8, 4.0), (16, 1024.0)] {
        rig.configure(settings(roi, bits, 1.0, black)).unwrap();
        let f = rig.capture(&white(), t, 10.0).unwrap();
        let k = ((1u32 << bits) - 1) as f64 / WELL;
        let (m, _) = mean_var(&f.pixels);
        assert!(
            (m - (black + k * lambda)).abs() < 0.01 * k * lambda + 0.3,
            "{bits} bits: {m}"
        );
        assert!(f.pixels.iter().all(|&v| (v as u32) < (1 << bits)));
    }
}

#[test]
fn binning_averages_and_lowers_noise() {
    let rig = rig(plain_config());
    rig.set_target(Target::Plate);
    let mut s = settings(Rect::new(0, 0, 128, 96), 12, 2.0, 64.0);
    s.binning = 2;
    rig.configure(s).unwrap();
    let t = 0.02;
    let f = rig.capture(&white(), t, 10.0).unwrap();
    assert_eq!((f.width, f.height), (64, 48));
    let lambda = (plate_rate() + DARK) * t;
    let gk = 2.0 * 4095.0 / WELL;
    expect_stats(
        &f.pixels,
        64.0 + gk * lambda,
        gk * gk * (lambda + 9.0) / 4.0 + 1.0 / 12.0,
        "2x2",
    );
}

#[test]
fn bayer_filters_follow_their_response() {
    let mut c = plain_config();
    c.sensor.cfa = Some(Cfa::Rggb);
    let rig = rig(c);
    rig.set_target(Target::Plate);
    rig.configure(settings(Rect::new(0, 0, 128, 96), 12, 1.0, 64.0))
        .unwrap();
    let f = rig.capture(&white(), 0.04, 10.0).unwrap();
    assert_eq!(f.cfa, Some(Cfa::Rggb));
    let mut sums = [0.0f64; 3];
    let mut counts = [0.0f64; 3];
    for y in 0..f.height {
        for x in 0..f.width {
            let c = match (x % 2, y % 2) {
                (0, 0) => 0,
                (1, 1) => 2,
                _ => 1,
            };
            sums[c] += f.pixels[y * f.width + x] as f64 - 64.0;
            counts[c] += 1.0;
        }
    }
    let m: Vec<f64> = (0..3).map(|c| sums[c] / counts[c]).collect();
    // Dark current is the same behind every filter; the rest scales with
    // the filter's response (0.7, 1.0, 0.55).
    let k = 4095.0 / WELL;
    let want = |r: f64| k * (r * plate_rate() + DARK) * 0.04;
    for (c, r) in [(0, 0.7), (1, 1.0), (2, 0.55)] {
        assert!(
            (m[c] / want(r) - 1.0).abs() < 0.01,
            "colour {c}: {} vs {}",
            m[c],
            want(r)
        );
    }
}

#[test]
fn bad_settings_are_refused_with_the_field_named() {
    let rig = rig(plain_config());
    let e = rig
        .configure(settings(Rect::new(100, 0, 64, 64), 12, 1.0, 64.0))
        .unwrap_err();
    assert!(e.to_string().contains("roi"), "{e}");
    let e = rig
        .configure(settings(Rect::new(0, 0, 64, 64), 10, 1.0, 64.0))
        .unwrap_err();
    assert!(e.to_string().contains("bits = 10"), "{e}");
    let e = rig
        .configure(settings(Rect::new(0, 0, 64, 64), 12, 100.0, 64.0))
        .unwrap_err();
    assert!(e.to_string().contains("gain = 100"), "{e}");
    let e = rig.capture(&white(), 20.0, 30.0).unwrap_err();
    assert!(e.to_string().contains("exposure 20"), "{e}");
}
