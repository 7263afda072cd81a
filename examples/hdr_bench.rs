//! What the HDR merge costs: `hdr::merge` of one bracket with its dark
//! bracket, as the processing stage runs it for every pattern, on a
//! 12-bit mono frame whose light spans four decades (some pixels saturated
//! at every exposure, some below the read noise at the shortest).
//!
//! cargo run --release --example hdr_bench -- [--size N] [--exposures N] [--reps N]
//!
//! The last line is a hash of every output value's bits, so two builds can
//! be compared for the same result as well as for time.

use scatterscan::camera::{FrameMeta, FrameStatus, PixelFormat, RawFrame};
use scatterscan::hdr::{self, SensorModel};
use std::time::{Duration, Instant};

fn arg(name: &str, default: usize) -> usize {
    let args: Vec<String> = std::env::args().collect();
    args.iter()
        .position(|a| a == name)
        .and_then(|i| args.get(i + 1))
        .map(|s| s.parse().expect("a number"))
        .unwrap_or(default)
}

const SENSOR: SensorModel = SensorModel {
    black_level_dn: 64.0,
    saturation_dn: 4095.0,
    conversion_gain_e_per_dn: 2.5,
    read_noise_e: 2.3,
};

/// xorshift64*, and a standard normal from two of its draws (Box-Muller).
struct Noise(u64);

impl Noise {
    fn uniform(&mut self) -> f64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        ((self.0.wrapping_mul(0x2545_F491_4F6C_DD1D) >> 11) as f64 + 0.5) / (1u64 << 53) as f64
    }

    fn normal(&mut self) -> f64 {
        let (a, b) = (self.uniform(), self.uniform());
        (-2.0 * a.ln()).sqrt() * (std::f64::consts::TAU * b).cos()
    }
}

/// One frame of light `rates` (DN/s at unit gain) exposed `t` s: shot noise
/// (Gaussian at its variance), read noise, black level, 12-bit clipping.
fn frame(rates: &[f64], size: usize, t: f64, noise: &mut Noise) -> RawFrame {
    let k = SENSOR.conversion_gain_e_per_dn;
    let pixels = rates
        .iter()
        .map(|&r| {
            let electrons = r * t * k;
            let e = electrons + (electrons + SENSOR.read_noise_e.powi(2)).sqrt() * noise.normal();
            (SENSOR.black_level_dn + e / k).round().clamp(0.0, 4095.0) as u16
        })
        .collect();
    RawFrame {
        width: size,
        height: size,
        format: PixelFormat::Mono { bits: 12 },
        pixels,
        meta: FrameMeta {
            frame_id: 0,
            exposure_requested_s: t,
            exposure_s: t,
            gain: 1.0,
            device_timestamp_ns: 0,
            host_time: chrono::DateTime::UNIX_EPOCH,
            status: FrameStatus::Ok,
        },
    }
}

fn hash(img: &hdr::HdrImage) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    let mut eat = |v: u64| {
        h ^= v;
        h = h.wrapping_mul(0x0000_0100_0000_01b3);
    };
    for c in &img.channels {
        for i in 0..c.radiance.data.len() {
            eat(u64::from(c.radiance.data[i].to_bits()));
            eat(u64::from(c.variance.data[i].to_bits()));
            eat(u64::from(c.usable.data[i]));
            eat(c.state.data[i] as u64);
        }
    }
    h
}

fn main() {
    let size = arg("--size", 336);
    let exposures = arg("--exposures", 7);
    let reps = arg("--reps", 40);
    let mut noise = Noise(0x9E37_79B9_7F4A_7C15);
    // Light from 0.3 to 3000 DN/s over the frame, log-spaced along a
    // diagonal ramp, and a dark of 0-2 DN/s (stray light, leakage).
    let rates: Vec<f64> = (0..size * size)
        .map(|i| {
            let (x, y) = ((i % size) as f64, (i / size) as f64);
            0.3 * 10f64.powf(4.0 * (x + y) / (2.0 * size as f64))
        })
        .collect();
    let dark_rates: Vec<f64> = (0..size * size).map(|i| (i % 7) as f64 * 0.3).collect();
    let times: Vec<f64> = (0..exposures)
        .map(|j| 0.02 * 2f64.powf(j as f64 * 6.0 / (exposures.max(2) - 1) as f64))
        .collect();
    let bracket: Vec<RawFrame> = times
        .iter()
        .map(|&t| frame(&rates, size, t, &mut noise))
        .collect();
    let dark: Vec<RawFrame> = times
        .iter()
        .map(|&t| frame(&dark_rates, size, t, &mut noise))
        .collect();

    let mut took: Vec<Duration> = Vec::with_capacity(reps);
    let mut out = None;
    for _ in 0..reps {
        let t0 = Instant::now();
        out = Some(hdr::merge(&bracket, Some(&dark), &SENSOR).expect("merge"));
        took.push(t0.elapsed());
    }
    took.sort();
    let ms = |d: Duration| d.as_secs_f64() * 1e3;
    let mean = took.iter().map(|d| ms(*d)).sum::<f64>() / reps as f64;
    println!(
        "merge {size}x{size}, {exposures} exposures and their darks, {} threads: mean {mean:.2} ms, p50 {:.2} ms, min {:.2} ms ({reps} runs)",
        rayon::current_num_threads(),
        ms(took[reps / 2]),
        ms(took[0]),
    );
    println!("output hash {:016x}", hash(&out.expect("one run")));
}
