//! What storing a frame costs: `SessionWriter::record_frame` (EXR encode,
//! atomic image write with fsyncs, flushed journal line) per frame, against
//! the alternative of rewriting a manifest that lists every frame; and the
//! EXR compressions for raw 12-bit frames.
//!
//! cargo run --release --example session_write_bench -- [--frames N] [--size WxH] [--dir DIR]

use chrono::Utc;
use exr::prelude::*;
use scatterscan::camera::{FrameMeta, FrameStatus, PixelFormat, RawFrame};
use scatterscan::image::Rect;
use scatterscan::session::atomic::write_atomic;
use scatterscan::session::{
    CameraRecord, Durability, FrameRecord, ProjectorRecord, RawCompression, ReplayFrom, Rig,
    SessionKind, SessionStart, SessionWriter,
};
use std::io::Cursor;
use std::time::{Duration, Instant};

fn arg(name: &str) -> Option<String> {
    let args: Vec<String> = std::env::args().collect();
    args.iter()
        .position(|a| a == name)
        .and_then(|i| args.get(i + 1).cloned())
}

/// Sensor-like 12-bit data: a smooth image plus shot-like noise.
fn pixels(w: usize, h: usize, seed: u64) -> Vec<u16> {
    let mut s = seed | 1;
    (0..w * h)
        .map(|i| {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            let (x, y) = ((i % w) as f64, (i / w) as f64);
            let base = 1500.0 + 1200.0 * (x * 0.05).sin() * (y * 0.03).cos();
            let noise = ((s % 1024) as f64 - 512.0) / 512.0 * base.sqrt() * 1.7;
            (base + noise).clamp(0.0, 4095.0) as u16
        })
        .collect()
}

fn stats(name: &str, mut d: Vec<Duration>) {
    d.sort();
    let ms = |x: Duration| x.as_secs_f64() * 1e3;
    let mean = d.iter().map(|x| ms(*x)).sum::<f64>() / d.len() as f64;
    println!(
        "{name:<44} mean {mean:7.2} ms  p50 {:7.2}  p99 {:7.2}  max {:7.2}",
        ms(d[d.len() / 2]),
        ms(d[(d.len() * 99 / 100).min(d.len() - 1)]),
        ms(d[d.len() - 1])
    );
}

fn main() {
    let frames: usize = arg("--frames").and_then(|s| s.parse().ok()).unwrap_or(800);
    let (w, h) = arg("--size")
        .and_then(|s| {
            let (a, b) = s.split_once('x')?;
            Some((a.parse().ok()?, b.parse().ok()?))
        })
        .unwrap_or((256usize, 256usize));
    let base = arg("--dir").map(std::path::PathBuf::from);
    let tmp = match &base {
        Some(d) => tempfile::tempdir_in(d).expect("temp dir in --dir"),
        None => tempfile::tempdir().expect("temp dir"),
    };
    println!(
        "{frames} frames of {w}x{h} Mono12 in {}",
        tmp.path().display()
    );

    let sample = pixels(w, h, 7);
    println!("\nEXR compression of one raw frame (U32 samples):");
    for c in [
        Compression::Uncompressed,
        Compression::RLE,
        Compression::ZIP16,
        Compression::PIZ,
    ] {
        for parallel in [false, true] {
            let ch = AnyChannel::new(
                "Y",
                FlatSamples::U32(sample.iter().map(|&v| u32::from(v)).collect()),
            );
            let layer = Layer::new(
                (w, h),
                LayerAttributes::default(),
                Encoding {
                    compression: c,
                    blocks: Blocks::ScanLines,
                    line_order: LineOrder::Increasing,
                },
                AnyChannels::sort(SmallVec::from_vec(vec![ch])),
            );
            let img = Image::from_layer(layer);
            let mut times = Vec::new();
            let mut size = 0;
            for _ in 0..20 {
                let t0 = Instant::now();
                let mut buf = Cursor::new(Vec::new());
                let wr = img.write();
                let wr = if parallel { wr } else { wr.non_parallel() };
                wr.to_buffered(&mut buf).expect("encode");
                times.push(t0.elapsed());
                size = buf.into_inner().len();
            }
            stats(
                &format!(
                    "  {c:?} {} ({:.0} KB)",
                    if parallel { "parallel" } else { "1 thread" },
                    size as f64 / 1024.0
                ),
                times,
            );
        }
    }

    let bracket = vec![0.16, 0.35, 0.75, 1.5, 3.0];
    let patterns = frames.div_ceil(bracket.len());
    let plan: Vec<String> = (0..patterns).map(|i| format!("pat-{i:03}")).collect();
    let rig = Rig {
        camera: CameraRecord {
            vendor: "bench".into(),
            model: "bench".into(),
            serial: "0".into(),
            backend: "sim".into(),
            sensor_width: w,
            sensor_height: h,
            pixel_format: Some(PixelFormat::Mono { bits: 12 }),
            black_level: None,
        },
        projector: ProjectorRecord {
            output: "memory".into(),
            width: 1280,
            height: 800,
        },
        pattern_region: Rect::new(0, 0, 1280, 800),
        roi: Rect::new(0, 0, w, h),
        reported_roi: None,
        exposure_bracket_s: bracket.clone(),
        gain: 1.0,
        plate_albedo: 0.99,
        pixel_pitch_mm: 0.1,
        projector_black_leakage: 0.01,
        sensor_model: serde_json::Value::Null,
        software_version: "bench".into(),
        projector_calibration: None,
    };
    let frames_data: Vec<Vec<u16>> = (0..4).map(|s| pixels(w, h, s + 1)).collect();
    println!("\nPer frame, through the store:");
    let mut records: Vec<FrameRecord> = Vec::new();
    for (compression, durability) in [
        (RawCompression::Auto, Durability::PowerLoss),
        (RawCompression::None, Durability::PowerLoss),
        (RawCompression::Auto, Durability::ProcessCrash),
        (RawCompression::None, Durability::ProcessCrash),
    ] {
        let start = SessionStart {
            id: format!("mat-bench-{compression:?}-{durability:?}"),
            kind: SessionKind::Material,
            reference: Some("ref-bench".into()),
            created: Utc::now(),
            rig: rig.clone(),
            plan: plan.clone(),
            plan_exposures: None,
            replay_from: ReplayFrom::Raw,
            label: None,
            capture: None,
            estimator: None,
            replayed_from: None,
            extra: serde_json::Map::new(),
        };
        let mut writer = SessionWriter::create(tmp.path(), start).expect("create session");
        writer.set_raw_compression(compression);
        writer.set_durability(durability);
        let mut per_frame = Vec::with_capacity(frames);
        for n in 0..frames {
            let (p, k) = (n / bracket.len(), n % bracket.len());
            let frame = RawFrame {
                width: w,
                height: h,
                format: PixelFormat::Mono { bits: 12 },
                pixels: frames_data[n % 4].clone(),
                meta: FrameMeta {
                    frame_id: n as u64,
                    exposure_requested_s: bracket[k],
                    exposure_s: bracket[k],
                    gain: 1.0,
                    device_timestamp_ns: n as u64 * 1000,
                    host_time: Utc::now(),
                    status: FrameStatus::Ok,
                },
            };
            let t0 = Instant::now();
            writer.record_frame(&plan[p], k, &frame).expect("record");
            per_frame.push(t0.elapsed());
        }
        stats(
            &format!("  record_frame, {compression:?}, {durability:?}"),
            per_frame,
        );
        records = writer.session().journal().to_vec();
    }

    // What the flushes alone cost on this disk: a 100-byte atomic write.
    let mut small = Vec::with_capacity(200);
    for _ in 0..200 {
        let t0 = Instant::now();
        write_atomic(&tmp.path().join("small"), &[b'x'; 100]).expect("write");
        small.push(t0.elapsed());
    }
    stats("  atomic write of 100 bytes (fsync cost)", small);

    // The alternative design: one manifest listing every frame, atomically
    // rewritten after each frame.
    let path = tmp.path().join("whole-manifest.json");
    let mut rewrite = Vec::with_capacity(frames);
    for n in 1..=records.len() {
        let t0 = Instant::now();
        let bytes = serde_json::to_vec_pretty(&records[..n]).expect("json");
        write_atomic(&path, &bytes).expect("write");
        rewrite.push(t0.elapsed());
    }
    stats("  alternative: rewrite whole manifest", rewrite);
    let size = std::fs::metadata(&path).map(|m| m.len()).unwrap_or(0);
    println!(
        "  (final whole-manifest size {:.0} KB)",
        size as f64 / 1024.0
    );
}
