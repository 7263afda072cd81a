//! The scene's radiance against values worked out independently of the
//! simulator's FFT path: homogeneous interiors, a point of light, the
//! geometric-mean rule across a boundary, light from beyond the ROI, the
//! default rig's aim, and frames against the scene's radiance.

mod common;

use common::*;
use hw_sim::scene::{Layout, Lobe, Material, Seed, Translucent};
use hw_sim::{GreyRaster, Rect, RigConfig, Target};

fn gaussian(r2: f64, sigma: f64) -> f64 {
    (-r2 / (2.0 * sigma * sigma)).exp() / (2.0 * std::f64::consts::PI * sigma * sigma)
}

/// Mean of a unit Gaussian over the pixel at offset (dx, dy), by the
/// test's own 40x40 midpoint rule.
fn pixel_gaussian(dx: f64, dy: f64, sigma: f64) -> f64 {
    let n = 40;
    let mut s = 0.0;
    for j in 0..n {
        for i in 0..n {
            let x = dx - 0.5 + (i as f64 + 0.5) / n as f64;
            let y = dy - 0.5 + (j as f64 + 0.5) / n as f64;
            s += gaussian(x * x + y * y, sigma);
        }
    }
    s / (n * n) as f64
}

/// A single lit projector pixel seen by camera pixel (cx, cy).
fn point_raster(cx: usize, cy: usize) -> GreyRaster {
    let mut r = GreyRaster::filled(PW, PH, 0);
    r.data[(cy + 12) * PW + cx + 16] = 255;
    r
}

#[test]
fn homogeneous_interior_returns_surface_plus_subsurface_albedo() {
    let rig = rig(plain_config());
    rig.configure(settings(Rect::new(32, 16, 64, 64), 12, 1.0, 64.0))
        .unwrap();
    let t = rig.truth_for_raster(&white()).unwrap();
    for i in 0..t.irradiance.len() {
        assert!((t.irradiance[i] - 1.0).abs() < 1e-6);
        assert!((t.direct[0][i] - 0.05).abs() < 1e-6);
        assert!(
            (t.subsurface[0][i] - 0.5).abs() < 1e-3,
            "{}",
            t.subsurface[0][i]
        );
    }
    // Frames agree: DN = black + k κ (0.05 + 0.5) t.
    let f = rig.capture(&white(), 0.03, 10.0).unwrap();
    let want = 64.0 + 0.4095 * (45_000.0 * 0.55 + 2.0) * 0.03;
    let (m, _) = mean_var(&f.pixels);
    assert!((m - want).abs() < 0.5, "{m} vs {want}");
}

#[test]
fn a_point_of_light_spreads_as_the_profile() {
    let mut c = plain_config();
    c.projector.black_leakage = 0.0;
    let rig = rig(c);
    rig.configure(settings(Rect::new(32, 16, 64, 64), 12, 1.0, 64.0))
        .unwrap();
    // Camera pixel (64, 48) = ROI (32, 32).
    let t = rig.truth_for_raster(&point_raster(64, 48)).unwrap();
    let at = |dx: i64, dy: i64| t.subsurface[0][((32 + dy) * 64 + 32 + dx) as usize] as f64;
    for (dx, dy) in [(0, 0), (1, 0), (0, 2), (3, 1), (5, -2), (-7, 0)] {
        let want = 0.5 * pixel_gaussian(dx as f64, dy as f64, 2.0);
        assert!(
            (at(dx, dy) - want).abs() < 1e-2 * want + 1e-7,
            "({dx},{dy}): {} vs {want}",
            at(dx, dy)
        );
    }
    assert!((t.direct[0][32 * 64 + 32] - 0.05).abs() < 1e-6);
    assert_eq!(t.direct[0][32 * 64 + 33], 0.0);
}

/// Two pure materials meeting at x = 64: light entering in one and leaving
/// in the other follows sqrt(P_a P_b) (eq. 5), not the arithmetic mean.
#[test]
fn transport_across_a_boundary_uses_the_geometric_mean() {
    let mut c = plain_config();
    c.projector.black_leakage = 0.0;
    c.scene.material = Translucent {
        materials: vec![
            Material {
                name: "narrow".into(),
                bands: vec![vec![Lobe::Gaussian {
                    weight: 0.5,
                    sigma_px: 2.0,
                }]],
                surface_albedo: vec![0.0],
            },
            Material {
                name: "wide".into(),
                bands: vec![vec![Lobe::Gaussian {
                    weight: 0.5,
                    sigma_px: 4.0,
                }]],
                surface_albedo: vec![0.0],
            },
        ],
        layout: Layout {
            seeds: vec![
                Seed {
                    x: 32.0,
                    y: 48.0,
                    material: 0,
                },
                Seed {
                    x: 96.0,
                    y: 48.0,
                    material: 1,
                },
            ],
            softness_px: 0.05,
        },
        kernel_radius_px: 16,
        kernel_supersampling: 4,
    };
    let rig = rig(c);
    rig.configure(settings(Rect::new(32, 16, 64, 64), 12, 1.0, 64.0))
        .unwrap();
    let t = rig.truth_for_raster(&point_raster(60, 48)).unwrap();
    let at = |x: usize, y: usize| t.subsurface[0][(y - 16) * 64 + x - 32] as f64;
    for (x, y) in [(66usize, 48usize), (68, 48), (67, 50)] {
        let (dx, dy) = (x as f64 - 60.0, y as f64 - 48.0);
        let geo = 0.5 * (pixel_gaussian(dx, dy, 2.0) * pixel_gaussian(dx, dy, 4.0)).sqrt();
        let arith = 0.25 * (pixel_gaussian(dx, dy, 2.0) + pixel_gaussian(dx, dy, 4.0));
        assert!(
            (at(x, y) - geo).abs() < 1e-2 * geo,
            "({x},{y}): {} vs {geo}",
            at(x, y)
        );
        assert!(
            (arith - geo).abs() > 0.2 * geo,
            "the rules should differ here"
        );
    }
    // On the light's own side the narrow profile alone.
    let want = 0.5 * pixel_gaussian(-3.0, 0.0, 2.0);
    assert!((at(57, 48) - want).abs() < 1e-2 * want);
}

#[test]
fn light_outside_the_roi_scatters_into_it() {
    let mut c = plain_config();
    c.projector.black_leakage = 0.0;
    let rig = rig(c);
    let roi = Rect::new(40, 40, 32, 32);
    rig.configure(settings(roi, 12, 1.0, 64.0)).unwrap();
    // Lit pixel 3 px left of the ROI's left edge.
    let t = rig.truth_for_raster(&point_raster(37, 50)).unwrap();
    assert!(t.irradiance.iter().all(|&e| e == 0.0));
    let edge = t.subsurface[0][10 * 32] as f64; // camera (40, 50)
    let want = 0.5 * pixel_gaussian(3.0, 0.0, 2.0);
    assert!((edge - want).abs() < 1e-2 * want, "{edge} vs {want}");
    let f = rig.capture(&point_raster(37, 50), 2.0, 10.0).unwrap();
    let far = rig
        .capture(&GreyRaster::filled(PW, PH, 0), 2.0, 10.0)
        .unwrap();
    assert!(f.pixels[10 * 32] as f64 > far.pixels[10 * 32] as f64 + 20.0);
}

#[test]
fn default_rig_sees_the_projector_rectangle_on_the_camera_rectangle() {
    let c = RigConfig::default();
    let (pw, ph) = (c.projector.width, c.projector.height);
    let rig = rig(c);
    rig.configure(settings(Rect::new(160, 80, 320, 320), 12, 1.0, 64.0))
        .unwrap();
    let r = GreyRaster::from_fn(pw, ph, |x, y| {
        if (480..800).contains(&x) && (240..560).contains(&y) {
            255
        } else {
            0
        }
    });
    let t = rig.truth_for_raster(&r).unwrap();
    let e = |x: usize, y: usize| t.irradiance[(y - 80) * 320 + x - 160];
    // Inside the camera rectangle (192..448, 112..368), away from the
    // edges (rotation 0.4° moves them by < 2 px): lit, with falloff < 8 %.
    for (x, y) in [(200, 120), (440, 360), (320, 240), (200, 360)] {
        assert!(e(x, y) > 0.92 && e(x, y) <= 1.0, "({x},{y}) {}", e(x, y));
    }
    // Outside: projector black, leakage 1 % times falloff.
    for (x, y) in [(185, 240), (455, 240), (320, 105), (320, 375)] {
        assert!(e(x, y) > 0.009 && e(x, y) < 0.0101, "({x},{y}) {}", e(x, y));
    }
}

#[test]
fn frames_average_to_the_scenes_radiance() {
    let c = RigConfig::default();
    let (pw, ph) = (c.projector.width, c.projector.height);
    let kappa = c.sensor.electrons_per_s_per_radiance;
    let sensor = c.sensor.clone();
    let rig = rig(c);
    let roi = Rect::new(192, 112, 128, 128);
    rig.configure(settings(roi, 16, 1.0, 1024.0)).unwrap();
    rig.set_target(Target::Material);
    let r = GreyRaster::from_fn(pw, ph, |x, y| ((x / 7 + y / 5) % 2 * 200 + 40) as u8);
    let truth = rig.truth_for_raster(&r).unwrap();
    let t = 0.08;
    let frames: Vec<_> = (0..8).map(|_| rig.capture(&r, t, 10.0).unwrap()).collect();
    let k = 65535.0 / sensor.full_well_e;
    let mut rel = Vec::new();
    for i in 0..roi.area() {
        let (x, y) = (roi.x + i % roi.width, roi.y + i / roi.width);
        let l = (truth.direct[0][i] + truth.subsurface[0][i]) as f64;
        let want = k * (kappa * sensor.vignette(x, y) * l + sensor.dark_current_e_per_s) * t;
        let got = frames
            .iter()
            .map(|f| f.pixels[i] as f64 - 1024.0)
            .sum::<f64>()
            / 8.0;
        rel.push(got / want - 1.0);
    }
    let bias = rel.iter().sum::<f64>() / rel.len() as f64;
    let rms = (rel.iter().map(|r| r * r).sum::<f64>() / rel.len() as f64).sqrt();
    assert!(bias.abs() < 2e-3, "bias {bias}");
    // Shot noise of ~8 x 1000s of electrons: a few per cent per pixel.
    assert!(rms < 0.05, "rms {rms}");
}
