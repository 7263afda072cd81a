//! What an estimate is used for: relighting (against hw-sim's independent
//! renderer) and the LinSSS `.sss` file (written, parsed byte by byte as
//! the format describes, and read back).

use hw_sim::synthetic::{self, DatasetConfig, Light, Renderer};
use scatterscan_estimator::sss::{default_ksize, read_sss, write_sss, SssError};
use scatterscan_estimator::{relight, relight_planes, ScatteringModel};
use scatterscan_types::image::Plane;

fn model(seed: u32, w: usize, h: usize, sigmas: &[f64]) -> ScatteringModel {
    ScatteringModel {
        surface: None,
        sigmas_px: sigmas.to_vec(),
        weights: (0..sigmas.len())
            .map(|g| {
                Plane::from_fn(w, h, |x, y| {
                    0.05 + ((x * 7 + y * 13 + g * 5 + seed as usize * 3) % 17) as f32 / 40.0
                })
            })
            .collect(),
    }
}

#[test]
fn relighting_matches_the_independent_renderer() {
    // The truth of a synthetic scene as an estimate: the estimator's FFT
    // model and hw-sim's dense transport matrix must agree for any light.
    let ds = synthetic::generate(&DatasetConfig::square(
        36,
        vec![4.0, 1.5, 0.5],
        Renderer::Direct,
    ))
    .expect("synthetic data");
    let m = ScatteringModel {
        surface: None,
        sigmas_px: ds.truth.sigmas.clone(),
        weights: ds
            .truth
            .weights
            .iter()
            .map(|f| Plane {
                width: f.width,
                height: f.height,
                data: f.data.clone(),
            })
            .collect(),
    };
    let lights = [
        Light::Uniform,
        Light::VerticalLine {
            x: 17.3,
            width: 2.0,
        },
        Light::Disc {
            cx: 12.0,
            cy: 20.0,
            radius: 6.0,
        },
        Light::Point { x: 5, y: 30 },
    ];
    let fields: Vec<Plane<f32>> = lights
        .iter()
        .map(|l| {
            let f = l.field(36, 36);
            Plane {
                width: 36,
                height: 36,
                data: f.data,
            }
        })
        .collect();
    let preds = relight_planes(&m, &fields).expect("relit");
    for (light, pred) in lights.iter().zip(&preds) {
        let truth = synthetic::relight_truth(&ds.truth, *light, Renderer::Direct).expect("truth");
        let peak = truth.data.iter().fold(0.0f32, |a, &b| a.max(b.abs()));
        for (p, t) in pred.data.iter().zip(&truth.data) {
            assert!((p - t).abs() <= 2e-5 * peak, "{light:?}: {p} vs {t}");
        }
    }
    // A homogeneous slab returns its albedo far from the border.
    let slab = ScatteringModel {
        surface: None,
        sigmas_px: vec![1.5, 0.5],
        weights: vec![Plane::filled(40, 40, 0.3), Plane::filled(40, 40, 0.2)],
    };
    let out = relight(&slab, &Plane::filled(40, 40, 1.0)).expect("relit");
    assert!((out.get(20, 20) - 0.5).abs() < 1e-5, "{}", out.get(20, 20));
    assert!(out.get(0, 20) < 0.4, "light leaves at the border");
}

fn u32_at(b: &[u8], i: usize) -> u32 {
    u32::from_le_bytes(b[i..i + 4].try_into().expect("4 bytes"))
}

fn f64_at(b: &[u8], i: usize) -> f64 {
    f64::from_le_bytes(b[i..i + 8].try_into().expect("8 bytes"))
}

#[test]
fn sss_layout_follows_linsss() {
    let (w, h) = (5usize, 3usize);
    let sig = [[6.0, 2.0], [5.0, 1.5], [4.0, 1.0]];
    let rgb: Vec<ScatteringModel> = (0..3).map(|c| model(c as u32, w, h, &sig[c])).collect();
    let mut bytes = Vec::new();
    write_sss(&mut bytes, &rgb, 13).expect("written");
    assert_eq!(bytes.len(), 16 + w * h * 2 * 3 * 8 + 2 * 3 * 8);
    assert_eq!(
        [
            u32_at(&bytes, 0),
            u32_at(&bytes, 4),
            u32_at(&bytes, 8),
            u32_at(&bytes, 12)
        ],
        [5, 3, 2, 13]
    );
    // Row y, column x, then Gaussian, then R, G, B.
    for y in 0..h {
        for x in 0..w {
            for g in 0..2 {
                for (c, m) in rgb.iter().enumerate() {
                    let at = 16 + (((y * w + x) * 2 + g) * 3 + c) * 8;
                    assert_eq!(f64_at(&bytes, at), f64::from(m.weights[g].get(x, y)));
                }
            }
        }
    }
    // β = 1/σ² per Gaussian and channel.
    let base = 16 + w * h * 6 * 8;
    for g in 0..2 {
        for (c, s) in sig.iter().enumerate() {
            let beta = f64_at(&bytes, base + (g * 3 + c) * 8);
            assert!((beta - 1.0 / (s[g] * s[g])).abs() < 1e-15);
        }
    }
}

#[test]
fn sss_reads_back_what_was_written() {
    let rgb: Vec<ScatteringModel> = (0..3)
        .map(|c| model(c, 7, 4, &[9.0 - c as f64, 3.0, 0.8]))
        .collect();
    let mut bytes = Vec::new();
    write_sss(&mut bytes, &rgb, default_ksize(&rgb)).expect("written");
    let back = read_sss(&bytes[..]).expect("read back");
    assert_eq!(
        back.ksize,
        2 * 19 + 1,
        "σ = 9 px caps LinSSS's radius at 19"
    );
    assert_eq!(back.channels.len(), 3);
    for (a, b) in rgb.iter().zip(&back.channels) {
        assert_eq!(a.weights, b.weights, "f32 weights survive f64 storage");
        for (s, t) in a.sigmas_px.iter().zip(&b.sigmas_px) {
            assert!((s - t).abs() < 1e-12 * s);
        }
    }
    // Mono goes to all three channels.
    let mono = [model(9, 4, 4, &[2.0])];
    let mut bytes = Vec::new();
    write_sss(&mut bytes, &mono, 7).expect("written");
    let back = read_sss(&bytes[..]).expect("read back");
    for c in &back.channels {
        assert_eq!(c.weights, mono[0].weights);
    }
}

#[test]
fn broken_sss_files_are_errors() {
    let rgb = [model(1, 3, 3, &[2.0])];
    let mut bytes = Vec::new();
    write_sss(&mut bytes, &rgb, 7).expect("written");
    assert!(matches!(
        read_sss(&bytes[..bytes.len() - 3]),
        Err(SssError::Truncated(_))
    ));
    assert!(matches!(
        read_sss(&bytes[..10]),
        Err(SssError::Truncated(_))
    ));
    let mut long = bytes.clone();
    long.extend_from_slice(&[0, 0]);
    assert!(matches!(read_sss(&long[..]), Err(SssError::Trailing(2))));
    let mut bad_beta = bytes.clone();
    let n = bad_beta.len();
    bad_beta[n - 8..].copy_from_slice(&(-1.0f64).to_le_bytes());
    assert!(matches!(
        read_sss(&bad_beta[..]),
        Err(SssError::Beta { channel: 2, .. })
    ));
    let mut huge = bytes.clone();
    huge[0..4].copy_from_slice(&u32::MAX.to_le_bytes());
    huge[4..8].copy_from_slice(&u32::MAX.to_le_bytes());
    assert!(read_sss(&huge[..]).is_err());
    // Writing: 2 channels, or channels that disagree.
    let two = [model(1, 3, 3, &[2.0]), model(2, 3, 3, &[2.0])];
    assert!(matches!(
        write_sss(Vec::new(), &two, 7),
        Err(SssError::Channels(2))
    ));
    let odd = [
        model(1, 3, 3, &[2.0]),
        model(2, 4, 3, &[2.0]),
        model(3, 3, 3, &[2.0]),
    ];
    assert!(matches!(
        write_sss(Vec::new(), &odd, 7),
        Err(SssError::Shape { channel: 1, .. })
    ));
}
