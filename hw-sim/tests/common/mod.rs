//! Shared set-up for hw-sim's integration tests: a rig whose optics are
//! plain enough that expected values can be written down by hand.

#![allow(dead_code)]

use hw_sim::scene::{Layout, Lobe, Material, Plate, Scene, Seed, Translucent};
use hw_sim::{FaultPlan, GreyRaster, Homography, Rect, Rig, RigConfig, SensorSettings, SimClock};

pub const PW: usize = 160;
pub const PH: usize = 120;

/// Camera 128x96, projector 160x120, camera pixel (x, y) sees projector
/// pixel (x + 16, y + 12): 1:1, no falloff, vignetting, defocus or plate
/// non-uniformity. One homogeneous material (Gaussian σ = 2, weight 0.5,
/// surface albedo 0.05).
pub fn plain_config() -> RigConfig {
    let mut c = RigConfig {
        seed: 42,
        ..RigConfig::default()
    };
    c.sensor.width = 128;
    c.sensor.height = 96;
    c.sensor.vignetting = 0.0;
    c.projector.width = PW;
    c.projector.height = PH;
    c.projector.falloff = 0.0;
    c.projector.defocus_sigma_px = 0.0;
    c.projector.supersampling = 2;
    c.projector.camera_to_projector =
        Homography::rect_to_rect((0.0, 0.0, 1.0, 1.0), (16.0, 12.0, 1.0, 1.0));
    c.scene = Scene {
        plate: Plate {
            albedo: 0.95,
            nonuniformity: 0.0,
            period_px: 100.0,
        },
        material: homogeneous(vec![Lobe::Gaussian {
            weight: 0.5,
            sigma_px: 2.0,
        }]),
    };
    c.faults = FaultPlan::none();
    c
}

pub fn homogeneous(lobes: Vec<Lobe>) -> Translucent {
    Translucent {
        materials: vec![Material {
            name: "only".into(),
            bands: vec![lobes],
            surface_albedo: vec![0.05],
        }],
        layout: Layout {
            seeds: vec![Seed {
                x: 64.0,
                y: 48.0,
                material: 0,
            }],
            softness_px: 4.0,
        },
        kernel_radius_px: 16,
        kernel_supersampling: 4,
    }
}

pub fn rig(config: RigConfig) -> Rig {
    Rig::new(config, SimClock::virtual_time()).expect("valid rig")
}

pub fn settings(roi: Rect, bits: u8, gain: f64, black: f64) -> SensorSettings {
    SensorSettings {
        roi,
        binning: 1,
        bits,
        gain,
        black_level_dn: black,
    }
}

pub fn white() -> GreyRaster {
    GreyRaster::filled(PW, PH, 255)
}

pub fn mean_var(v: &[u16]) -> (f64, f64) {
    let n = v.len() as f64;
    let m = v.iter().map(|&x| x as f64).sum::<f64>() / n;
    let var = v.iter().map(|&x| (x as f64 - m).powi(2)).sum::<f64>() / (n - 1.0);
    (m, var)
}
