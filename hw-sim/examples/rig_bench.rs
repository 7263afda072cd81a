//! Cost of simulated frames at the paper's settings: 160 distinct projector
//! images x 5 exposures, ROI 320x320 (256 plus a 32 px margin), material
//! target, virtual clock.
//!
//! `cargo run --release -p hw-sim --example rig_bench`
//!
//! Times are this thread's CPU time (Linux `/proc/thread-self/schedstat`),
//! so a busy machine does not inflate them; elsewhere, wall time.

use std::time::Instant;

/// Nanoseconds this thread has run on a CPU, or wall time as a fallback.
struct Timer {
    wall: Instant,
}

impl Timer {
    fn cpu_ns() -> Option<u64> {
        let s = std::fs::read_to_string("/proc/thread-self/schedstat").ok()?;
        s.split_whitespace().next()?.parse().ok()
    }

    fn start() -> (Timer, Option<u64>) {
        (
            Timer {
                wall: Instant::now(),
            },
            Self::cpu_ns(),
        )
    }

    fn seconds(&self, cpu0: Option<u64>) -> f64 {
        match (cpu0, Self::cpu_ns()) {
            (Some(a), Some(b)) => (b - a) as f64 * 1e-9,
            _ => self.wall.elapsed().as_secs_f64(),
        }
    }
}

use hw_sim::{GreyRaster, Rect, Rig, RigConfig, SensorSettings, SimClock, Target};

fn main() -> Result<(), hw_sim::RigError> {
    let cfg = RigConfig::default();
    let (pw, ph) = (cfg.projector.width, cfg.projector.height);
    let rig = Rig::new(cfg, SimClock::virtual_time())?;
    rig.configure(SensorSettings {
        roi: Rect::new(160, 80, 320, 320),
        binning: 1,
        bits: 12,
        gain: 1.0,
        black_level_dn: 64.0,
    })?;
    for target in [Target::Plate, Target::Material] {
        rig.set_target(target);
        let (t0, c0) = Timer::start();
        // Geometry (sampling tables, fractions, kernel spectra) is built on
        // first use; time it apart.
        rig.capture(&GreyRaster::filled(pw, ph, 0), 0.16, 10.0)?;
        let setup = t0.seconds(c0);
        let (mut first, mut rest) = (0.0, 0.0);
        let exposures = [0.16, 0.32, 0.7, 1.4, 3.0];
        for p in 0..160 {
            let freq = [4.0, 8.0, 16.0, 32.0][p % 4];
            let phase = p as f64 * 0.39;
            let raster = GreyRaster::from_fn(pw, ph, |x, y| {
                let u = (x as f64 - 480.0) / 320.0;
                let sep = if ((y as f64 - 240.0) / 5.0).floor() as i64 % 2 == 0 {
                    1.0
                } else {
                    0.0
                };
                (255.0 * (0.5 + 0.5 * (std::f64::consts::TAU * freq * u + phase).sin()) * sep) as u8
            });
            for (i, &e) in exposures.iter().enumerate() {
                let (t, c) = Timer::start();
                let f = rig.capture(&raster, e, 10.0)?;
                std::hint::black_box(&f.pixels);
                let dt = t.seconds(c);
                if i == 0 {
                    first += dt;
                } else {
                    rest += dt;
                }
            }
        }
        println!(
            "{target:?} (CPU time): setup {:.0} ms; new projector image {:.1} ms/frame; cached image {:.2} ms/frame; 800 frames {:.2} s",
            setup * 1e3,
            first / 160.0 * 1e3,
            rest / 640.0 * 1e3,
            first + rest
        );
    }
    Ok(())
}
