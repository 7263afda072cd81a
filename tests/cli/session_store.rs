//! The session store end to end: exact round trips, errors that name the
//! file and field, crash recovery (a torn journal, writers SIGKILLed at
//! random moments, a full disk) and path safety.
//!
//! The SIGKILL tests re-run this test binary as the child process, selected
//! by an environment variable, so the child writes through exactly the code
//! under test.

use crate::edit_json;
use crate::service_support::write_exr;
use crate::skip_support;

use chrono::{DateTime, Utc};
use scatterscan::camera::{FrameMeta, FrameStatus, PixelFormat, RawFrame};
use scatterscan::image::{Plane, Rect};
use scatterscan::session::atomic::{orphan_temps, remove_orphan_temps, write_atomic};
use scatterscan::session::{
    interrupt_orphaned_runs, list_sessions, CameraRecord, Durability, FrameRecord,
    PlaneCompression, ProjectorRecord, ReplayFrom, Rig, Session, SessionError, SessionKind,
    SessionStart, SessionWriter, Status, EXR_MAGIC, FORMAT_VERSION,
};
use std::fs;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

// ---------------------------------------------------------------- helpers

fn t(s: &str) -> DateTime<Utc> {
    DateTime::parse_from_rfc3339(s).unwrap().with_timezone(&Utc)
}

/// splitmix64: test data that does not come from the code under test.
fn mix(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9e37_79b9_7f4a_7c15);
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

fn rig(w: usize, h: usize, bits: u8, bracket: Vec<f64>) -> Rig {
    Rig {
        camera: CameraRecord {
            vendor: "Point Grey".into(),
            model: "GS3-U3-51S5M".into(),
            serial: "17045219".into(),
            backend: "sim".into(),
            sensor_width: 2448,
            sensor_height: 2048,
            pixel_format: Some(PixelFormat::Mono { bits }),
            black_level: Some(64.0),
        },
        projector: ProjectorRecord {
            output: "DUMMY1".into(),
            width: 1280,
            height: 800,
        },
        pattern_region: Rect::new(384, 144, 512, 512),
        roi: Rect::new(1000, 900, w, h),
        reported_roi: None,
        exposure_bracket_s: bracket,
        gain: 1.000_000_000_000_000_2,
        plate_albedo: 0.99,
        pixel_pitch_mm: 0.062_5,
        projector_black_leakage: 0.012_345_678_901_234_567,
        sensor_model: serde_json::json!({"read_noise_dn": 2.3, "dn_per_electron": 0.27}),
        software_version: "scatterscan 0.1.0".into(),
        projector_calibration: None,
    }
}

fn start(id: &str, kind: SessionKind, plan: &[String], rig: Rig) -> SessionStart {
    SessionStart {
        id: id.into(),
        kind,
        reference: match kind {
            SessionKind::Material => Some("ref-plate".into()),
            SessionKind::Reference => None,
        },
        created: t("2025-03-04T05:06:07.123456789Z"),
        rig,
        plan: plan.to_vec(),
        plan_exposures: None,
        replay_from: ReplayFrom::Raw,
        label: None,
        capture: None,
        estimator: None,
        replayed_from: None,
        extra: serde_json::Map::new(),
    }
}

fn plan(n: usize) -> Vec<String> {
    (0..n)
        .map(|i| format!("est-x-c04-p{i:03}+sep-s090"))
        .collect()
}

fn pixels(pattern: usize, k: usize, w: usize, h: usize, bits: u8) -> Vec<u16> {
    let max = (1u64 << bits) - 1;
    (0..w * h)
        .map(|i| (mix(((pattern as u64) << 40) ^ ((k as u64) << 32) ^ i as u64) % (max + 1)) as u16)
        .collect()
}

fn meta(pattern: usize, k: usize, bracket: &[f64]) -> FrameMeta {
    FrameMeta {
        frame_id: (pattern * 10 + k) as u64,
        exposure_requested_s: bracket[k],
        // A read-back that differs from the request in the last bits.
        exposure_s: bracket[k] * (1.0 - f64::EPSILON),
        gain: 1.0 + f64::EPSILON * (k as f64),
        device_timestamp_ns: 1_700_000_000_123_456_789 + (pattern * 1000 + k) as u64,
        host_time: t("2025-03-04T05:06:08.000000001Z")
            + chrono::Duration::nanoseconds((pattern * 7 + k) as i64),
        status: if k == 1 {
            FrameStatus::Retried { failed_attempts: 2 }
        } else {
            FrameStatus::Ok
        },
    }
}

fn frame(pattern: usize, k: usize, r: &Rig) -> RawFrame {
    RawFrame {
        width: r.roi.width,
        height: r.roi.height,
        format: r
            .camera
            .pixel_format
            .expect("a captured rig's pixel format"),
        pixels: pixels(
            pattern,
            k,
            r.roi.width,
            r.roi.height,
            r.camera
                .pixel_format
                .expect("a captured rig's pixel format")
                .bits(),
        ),
        meta: meta(pattern, k, &r.exposure_bracket_s),
    }
}

fn plane(w: usize, h: usize, seed: u64) -> Plane<f32> {
    Plane::from_fn(w, h, |x, y| {
        let v = mix(seed ^ ((y * w + x) as u64));
        f32::from_bits((v as u32 & 0x3fff_ffff) | 0x0080_0000) // finite, positive, all mantissas
    })
}

fn bits(p: &Plane<f32>) -> Vec<u32> {
    p.data.iter().map(|v| v.to_bits()).collect()
}

fn err_text(e: &SessionError) -> String {
    e.to_string()
}

// ---------------------------------------------------------------- round trip

#[test]
fn write_then_read_round_trips_exactly() {
    let root = tempfile::tempdir().unwrap();
    let bracket = vec![0.16, 0.1 + 0.2, 0.7, 1.3, 3.0];
    let r = rig(40, 30, 12, bracket.clone());
    let p = plan(3);
    let mut w = SessionWriter::create(
        root.path(),
        start("mat-1", SessionKind::Material, &p, r.clone()),
    )
    .unwrap();
    for (i, _) in p.iter().enumerate() {
        for k in 0..bracket.len() {
            w.record_frame(&p[i], k, &frame(i, k, &r)).unwrap();
        }
    }
    let y = plane(40, 30, 1);
    let valid = Plane::from_fn(40, 30, |x, _| if x % 7 == 0 { 0.0 } else { 1.0 });
    let count = Plane::from_fn(40, 30, |x, _| (x % 6) as f32);
    let y_with_nan = Plane::from_fn(
        40,
        30,
        |x, yy| if x % 7 == 0 { f32::NAN } else { y.get(x, yy) },
    );
    w.write_hdr(
        &p[0],
        &[("Y", &y_with_nan), ("valid", &valid), ("count", &count)],
    )
    .unwrap();
    let g = plane(40, 30, 2);
    let d = plane(40, 30, 3);
    w.write_separated("est-x-c04-p000", &[("global.Y", &g), ("direct.Y", &d)])
        .unwrap();
    let weights: Vec<Plane<f32>> = (0..8).map(|h| plane(40, 30, 100 + h)).collect();
    let names: Vec<String> = (0..8).map(|h| format!("w{h}.Y")).collect();
    let named: Vec<(&str, &Plane<f32>)> = names
        .iter()
        .map(String::as_str)
        .zip(weights.iter())
        .collect();
    w.images()
        .write_planes("results/weights.exr", &named)
        .unwrap();
    w.write_json("results/sigmas.json", &vec![0.1f64 + 0.2, 1e-300, 7.0])
        .unwrap();
    w.finish(Status::Completed, t("2025-03-04T05:36:07.5Z"))
        .unwrap();
    drop(w);

    let s = Session::open(&root.path().join("mat-1")).unwrap();
    let m = s.manifest();
    assert_eq!(m.format_version, FORMAT_VERSION);
    assert_eq!(m.id, "mat-1");
    assert_eq!(m.kind, SessionKind::Material);
    assert_eq!(m.reference.as_deref(), Some("ref-plate"));
    assert_eq!(m.created, t("2025-03-04T05:06:07.123456789Z"));
    assert_eq!(m.finished, Some(t("2025-03-04T05:36:07.5Z")));
    assert_eq!(m.status, Status::Completed);
    assert_eq!(m.rig, r, "rig (all f64 fields bit-exact)");
    assert_eq!(
        m.rig.exposure_bracket_s[1].to_bits(),
        (0.1f64 + 0.2).to_bits()
    );
    assert_eq!(m.plan, p);
    assert_eq!(m.runs.len(), 1);
    assert_eq!(m.runs[0].exit, Some(Status::Completed));
    assert!(s.missing_frames().is_empty());
    assert_eq!(s.journal().len(), 15);
    for (seq, rec) in s.journal().iter().enumerate() {
        let (i, k) = (seq / 5, seq % 5);
        let want = FrameRecord {
            seq: seq as u64,
            run: 0,
            pattern: p[i].clone(),
            exposure_index: k,
            file: format!("raw/{}.e{k}.exr", p[i]),
            meta: meta(i, k, &bracket),
        };
        assert_eq!(rec, &want);
        let raw = s.read_raw_frame(rec).unwrap();
        assert_eq!(raw, frame(i, k, &r), "raw frame {seq}");
    }
    let hdr = s.read_hdr(&p[0]).unwrap();
    assert_eq!(bits(hdr.get("Y").unwrap()), bits(&y_with_nan));
    assert_eq!(bits(hdr.get("valid").unwrap()), bits(&valid));
    assert_eq!(bits(hdr.get("count").unwrap()), bits(&count));
    let sep = s.read_separated("est-x-c04-p000").unwrap();
    assert_eq!(bits(sep.get("global.Y").unwrap()), bits(&g));
    assert_eq!(bits(sep.get("direct.Y").unwrap()), bits(&d));
    let back = s.read_planes("results/weights.exr").unwrap();
    for (n, pl) in names.iter().zip(&weights) {
        assert_eq!(bits(back.get(n).unwrap()), bits(pl), "{n}");
    }
    let sig: Vec<f64> = s.read_json("results/sigmas.json").unwrap();
    assert_eq!(sig, vec![0.1f64 + 0.2, 1e-300, 7.0]);
    assert!(s.recovery().torn_tail.is_none() && s.recovery().orphan_temp_files.is_empty());
    let files = s.files().unwrap();
    assert!(
        files.contains(&"manifest.json".to_string()) && files.contains(&"frames.jsonl".to_string())
    );
    assert!(
        files
            .iter()
            .all(|f| !f.contains("/.") && !f.starts_with('.')),
        "{files:?}"
    );
}

#[test]
fn plane_compression_covers_hdr_and_separated_images_and_results_stay_zip() {
    use exr::compression::Compression;
    let stored = |path: &Path| {
        exr::meta::MetaData::read_from_file(path, false)
            .unwrap()
            .headers[0]
            .compression
    };
    for (setting, images) in [
        (None, Compression::ZIP16),
        (Some(PlaneCompression::Zip), Compression::ZIP16),
        (Some(PlaneCompression::None), Compression::Uncompressed),
    ] {
        let root = tempfile::tempdir().unwrap();
        let r = rig(40, 30, 12, vec![0.16, 3.0]);
        let p = plan(1);
        let mut w =
            SessionWriter::create(root.path(), start("mat-1", SessionKind::Material, &p, r))
                .unwrap();
        if let Some(c) = setting {
            w.set_plane_compression(c);
        }
        let (y, g, weight) = (plane(40, 30, 1), plane(40, 30, 2), plane(40, 30, 3));
        let hdr = root
            .path()
            .join("mat-1")
            .join(w.write_hdr(&p[0], &[("Y", &y)]).unwrap());
        let separated = w
            .write_separated("est-x-c04-p000", &[("global.Y", &g)])
            .unwrap();
        w.images()
            .write_planes("results/weights.exr", &[("w0.Y", &weight)])
            .unwrap();
        drop(w);
        let dir = root.path().join("mat-1");
        assert_eq!(stored(&hdr), images, "{setting:?}: HDR");
        assert_eq!(
            stored(&dir.join(&separated)),
            images,
            "{setting:?}: separated"
        );
        assert_eq!(
            stored(&dir.join("results/weights.exr")),
            Compression::ZIP16,
            "{setting:?}: results"
        );
        let s = Session::open(&dir).unwrap();
        assert_eq!(bits(s.read_hdr(&p[0]).unwrap().get("Y").unwrap()), bits(&y));
        let sep = s.read_separated("est-x-c04-p000").unwrap();
        assert_eq!(bits(sep.get("global.Y").unwrap()), bits(&g));
    }
}

#[test]
fn written_exr_files_are_standard_openexr() {
    let root = tempfile::tempdir().unwrap();
    let r = rig(16, 8, 16, vec![0.5]);
    let p = plan(1);
    let mut w = SessionWriter::create(
        root.path(),
        start("ref-1", SessionKind::Reference, &p, r.clone()),
    )
    .unwrap();
    let f = frame(0, 0, &r);
    w.record_frame(&p[0], 0, &f).unwrap();
    let y = plane(16, 8, 9);
    w.write_hdr(&p[0], &[("Y", &y)]).unwrap();
    let dir = root.path().join("ref-1");
    for name in [format!("raw/{}.e0.exr", p[0]), format!("hdr/{}.exr", p[0])] {
        let bytes = fs::read(dir.join(&name)).unwrap();
        assert_eq!(bytes[..4], EXR_MAGIC, "{name}");
        assert_eq!(
            u32::from_le_bytes([bytes[0], bytes[1], bytes[2], bytes[3]]),
            20000630
        );
    }
    // Re-read with the exr crate's generic reader, not through the store.
    use exr::prelude::*;
    let img = read_all_flat_layers_from_file(dir.join(format!("raw/{}.e0.exr", p[0]))).unwrap();
    assert_eq!(img.layer_data.len(), 1);
    let layer = &img.layer_data[0];
    assert_eq!((layer.size.0, layer.size.1), (16, 8));
    assert_eq!(layer.channel_data.list.len(), 1);
    assert_eq!(layer.channel_data.list[0].name, Text::from("Y"));
    match &layer.channel_data.list[0].sample_data {
        FlatSamples::U32(v) => assert_eq!(
            v,
            &f.pixels.iter().map(|&x| u32::from(x)).collect::<Vec<_>>()
        ),
        other => panic!("raw channel is not UINT: {other:?}"),
    }
    let img = read_all_flat_layers_from_file(dir.join(format!("hdr/{}.exr", p[0]))).unwrap();
    match &img.layer_data[0].channel_data.list[0].sample_data {
        FlatSamples::F32(v) => {
            assert_eq!(v.iter().map(|x| x.to_bits()).collect::<Vec<_>>(), bits(&y))
        }
        other => panic!("HDR channel is not FLOAT: {other:?}"),
    }
}

// ---------------------------------------------------------------- bad input

/// A valid finished session to corrupt, and its directory.
fn good_session(root: &Path, id: &str) -> PathBuf {
    let r = rig(12, 10, 12, vec![0.16, 3.0]);
    let p = plan(2);
    let mut w =
        SessionWriter::create(root, start(id, SessionKind::Reference, &p, r.clone())).unwrap();
    for (i, pattern) in p.iter().enumerate() {
        for k in 0..2 {
            w.record_frame(pattern, k, &frame(i, k, &r)).unwrap();
        }
    }
    w.write_hdr(&p[0], &[("Y", &plane(12, 10, 5))]).unwrap();
    w.finish(Status::Completed, t("2025-03-04T06:00:00Z"))
        .unwrap();
    root.join(id)
}

fn edit_manifest(dir: &Path, f: impl FnOnce(&mut serde_json::Value)) {
    edit_json(&dir.join("manifest.json"), f);
}

#[test]
fn truncated_manifest_is_an_error_naming_it_at_every_cut() {
    let root = tempfile::tempdir().unwrap();
    let dir = good_session(root.path(), "ref-cut");
    let whole = fs::read(dir.join("manifest.json")).unwrap();
    // Every cut except the whole file and its trailing whitespace.
    let end = whole
        .iter()
        .rposition(|b| !b.is_ascii_whitespace())
        .unwrap()
        + 1;
    for cut in 0..end {
        fs::write(dir.join("manifest.json"), &whole[..cut]).unwrap();
        let e = Session::open(&dir).expect_err(&format!("manifest cut at {cut} opened"));
        assert!(err_text(&e).contains("manifest.json"), "cut {cut}: {e}");
    }
    fs::write(dir.join("manifest.json"), &whole).unwrap();
    Session::open(&dir).unwrap();
}

#[test]
fn manifest_errors_name_file_and_field() {
    let root = tempfile::tempdir().unwrap();
    let dir = good_session(root.path(), "ref-bad");
    let orig = fs::read(dir.join("manifest.json")).unwrap();
    let restore = || fs::write(dir.join("manifest.json"), &orig).unwrap();
    let expect = |needles: &[&str]| {
        let e = Session::open(&dir).unwrap_err();
        let msg = err_text(&e);
        for n in needles {
            assert!(msg.contains(n), "{msg:?} lacks {n:?}");
        }
        e
    };

    fs::remove_file(dir.join("manifest.json")).unwrap();
    assert!(matches!(
        expect(&["manifest.json", "missing"]),
        SessionError::Missing { .. }
    ));
    restore();

    fs::write(
        dir.join("manifest.json"),
        b"{\n  \"format_version\": 1,\n  \"id\": \"ref-bad\",,\n}",
    )
    .unwrap();
    match expect(&["manifest.json", "line 3"]) {
        SessionError::Json { line, column, .. } => assert_eq!((line, column), (3, 19)),
        e => panic!("{e:?}"),
    }
    restore();

    edit_manifest(&dir, |v| v["format_version"] = serde_json::json!(4));
    assert!(matches!(
        expect(&["manifest.json", "format_version 4", "reads 1, 2 and 3"]),
        SessionError::UnsupportedVersion { .. }
    ));
    restore();
    edit_manifest(&dir, |v| {
        v.as_object_mut().unwrap().remove("format_version");
    });
    expect(&["manifest.json", "`format_version`", "missing"]);
    restore();

    edit_manifest(&dir, |v| {
        v["rig"]["exposure_bracket_s"][1] = serde_json::json!(-3.0)
    });
    expect(&["manifest.json", "rig.exposure_bracket_s[1]", "-3"]);
    restore();

    // NaN cannot be written in JSON; hand editors write null or "NaN".
    edit_manifest(&dir, |v| v["rig"]["plate_albedo"] = serde_json::json!(null));
    expect(&["manifest.json", "rig.plate_albedo"]);
    restore();
    edit_manifest(&dir, |v| {
        v["rig"]["pixel_pitch_mm"] = serde_json::json!("NaN")
    });
    expect(&["manifest.json", "rig.pixel_pitch_mm"]);
    restore();

    edit_manifest(&dir, |v| {
        v["rig"]["exposure_braket_s"] = serde_json::json!([1.0])
    });
    expect(&["manifest.json", "exposure_braket_s"]);
    restore();

    edit_manifest(&dir, |v| v["rig"]["roi"]["width"] = serde_json::json!(5000));
    expect(&["manifest.json", "rig.roi", "sensor"]);
    restore();

    edit_manifest(&dir, |v| v["id"] = serde_json::json!("ref-other"));
    expect(&["manifest.json", "`id`", "directory"]);
    restore();

    edit_manifest(&dir, |v| {
        v["plan"][1] = serde_json::json!("../../etc/passwd")
    });
    expect(&["manifest.json", "plan[1]"]);
    restore();

    edit_manifest(&dir, |v| v["plan"][1] = v["plan"][0].clone());
    expect(&["manifest.json", "plan[1]", "twice"]);
    restore();

    edit_manifest(&dir, |v| v["kind"] = serde_json::json!("material"));
    expect(&["manifest.json", "`reference`"]);
    restore();

    edit_manifest(&dir, |v| {
        v["status"] = serde_json::json!({"state": "exploded"})
    });
    expect(&["manifest.json", "status"]);
    restore();

    Session::open(&dir).unwrap();
}

#[test]
fn corrupt_or_mismatched_images_name_the_file() {
    let root = tempfile::tempdir().unwrap();
    let dir = good_session(root.path(), "ref-img");
    let s = Session::open(&dir).unwrap();
    let rec = s.journal()[1].clone();
    let raw_path = dir.join(&rec.file);
    let whole = fs::read(&raw_path).unwrap();
    for cut in [0, 3, 4, 50, whole.len() / 2, whole.len() - 1] {
        fs::write(&raw_path, &whole[..cut]).unwrap();
        let e = s
            .read_raw_frame(&rec)
            .expect_err(&format!("cut {cut} read"));
        assert!(err_text(&e).contains(&rec.file), "cut {cut}: {e}");
    }
    // Flipped bytes in the compressed pixel data (past the header).
    let mut flipped = whole.clone();
    for b in flipped[whole.len() - 200..].iter_mut() {
        *b ^= 0x5a;
    }
    fs::write(&raw_path, &flipped).unwrap();
    match s.read_raw_frame(&rec) {
        Err(e) => assert!(err_text(&e).contains(&rec.file), "{e}"),
        // Corruption that still decodes must not pass as the original.
        Ok(f) => assert_ne!(f.pixels, frame(0, 1, s.rig()).pixels),
    }
    fs::write(&raw_path, &whole).unwrap();
    assert_eq!(
        s.read_raw_frame(&rec).unwrap().pixels,
        frame(0, 1, s.rig()).pixels
    );

    // A raw frame of another size than the ROI.
    let other = dir.join(&s.journal()[2].file);
    scatterscan::session::exr_io::write_raw_file(&other, 11, 10, &[0; 110]).unwrap();
    let e = s.read_raw_frame(&s.journal()[2]).unwrap_err();
    assert!(matches!(e, SessionError::SizeMismatch { .. }), "{e:?}");
    assert!(
        err_text(&e).contains("11x10") && err_text(&e).contains("12x10"),
        "{e}"
    );

    // An HDR image of the wrong size, and one with NaN where valid.
    let hdr = format!("hdr/{}.exr", plan(1)[0]);
    scatterscan::session::write_planes_file(&dir.join(&hdr), &[("Y", &plane(10, 12, 1))]).unwrap();
    let e = s.read_hdr(&plan(1)[0]).unwrap_err();
    assert!(
        err_text(&e).contains(&hdr) && err_text(&e).contains("10x12"),
        "{e}"
    );
    let nan = Plane::from_fn(12, 10, |x, y| if (x, y) == (3, 4) { f32::NAN } else { 1.0 });
    scatterscan::session::write_planes_file(&dir.join(&hdr), &[("Y", &nan)]).unwrap();
    let e = s.read_hdr(&plan(1)[0]).unwrap_err();
    assert!(
        err_text(&e).contains(&hdr) && err_text(&e).contains("x=3, y=4"),
        "{e}"
    );

    // A journalled frame whose image is gone: opening names line and field.
    fs::remove_file(dir.join(&s.journal()[3].file)).unwrap();
    let e = Session::open(&dir).unwrap_err();
    let msg = err_text(&e);
    assert!(
        msg.contains("frames.jsonl") && msg.contains("line 4") && msg.contains("`file`"),
        "{msg}"
    );
}

#[test]
fn journal_errors_name_the_line_and_field() {
    let root = tempfile::tempdir().unwrap();
    let dir = good_session(root.path(), "ref-jour");
    let path = dir.join("frames.jsonl");
    let orig = fs::read_to_string(&path).unwrap();
    let lines: Vec<&str> = orig.lines().collect();
    let with_line = |i: usize, new: &str| {
        let mut l: Vec<String> = lines.iter().map(|s| s.to_string()).collect();
        l[i] = new.to_string();
        fs::write(&path, l.join("\n") + "\n").unwrap();
        err_text(&Session::open(&dir).unwrap_err())
    };
    let msg = with_line(1, "{\"seq\": 1, \"garbage");
    assert!(
        msg.contains("frames.jsonl") && msg.contains("line 2"),
        "{msg}"
    );
    let msg = with_line(
        2,
        &lines[2].replace("\"exposure_index\":0", "\"exposure_index\":7"),
    );
    assert!(
        msg.contains("line 3") && msg.contains("`exposure_index`"),
        "{msg}"
    );
    let msg = with_line(2, &lines[2].replace("\"exposure_s\":", "\"exposure_s\":-"));
    assert!(
        msg.contains("line 3") && msg.contains("meta.exposure_s"),
        "{msg}"
    );
    let msg = with_line(3, &lines[1].replace("\"seq\":1", "\"seq\":3"));
    assert!(
        msg.contains("line 4") && msg.contains("already recorded on line 2"),
        "{msg}"
    );
    let msg = with_line(0, &lines[0].replace("\"seq\":0", "\"seq\":5"));
    assert!(msg.contains("line 1") && msg.contains("`seq`"), "{msg}");
    fs::write(&path, &orig).unwrap();
    Session::open(&dir).unwrap();
}

// ---------------------------------------------------------------- recovery

#[test]
fn torn_journal_line_is_dropped_then_cut_by_the_next_writer() {
    let root = tempfile::tempdir().unwrap();
    let r = rig(8, 8, 12, vec![0.1, 0.2]);
    let p = plan(2);
    let mut w = SessionWriter::create(
        root.path(),
        start("ref-torn", SessionKind::Reference, &p, r.clone()),
    )
    .unwrap();
    w.record_frame(&p[0], 0, &frame(0, 0, &r)).unwrap();
    w.record_frame(&p[0], 1, &frame(0, 1, &r)).unwrap();
    drop(w); // a crash: no stop record
    let dir = root.path().join("ref-torn");
    let journal = dir.join("frames.jsonl");
    let good = fs::read(&journal).unwrap();
    // What a kill during the third append leaves: the image, half a line,
    // and an orphan temp file from an image write that never finished.
    let third = serde_json::to_string(&FrameRecord {
        seq: 2,
        run: 0,
        pattern: p[1].clone(),
        exposure_index: 0,
        file: format!("raw/{}.e0.exr", p[1]),
        meta: meta(1, 0, &r.exposure_bracket_s),
    })
    .unwrap();
    let mut torn = good.clone();
    torn.extend_from_slice(&third.as_bytes()[..third.len() / 2]);
    fs::write(&journal, &torn).unwrap();
    fs::write(
        dir.join("raw").join(format!(".{}.e1.exr.tmp-999-0", p[1])),
        b"partial",
    )
    .unwrap();

    let s = Session::open(&dir).unwrap();
    assert_eq!(s.journal().len(), 2);
    let tail = s.recovery().torn_tail.clone().expect("torn tail reported");
    assert_eq!(tail.kept_len, good.len() as u64);
    assert_eq!(tail.dropped_bytes, (third.len() / 2) as u64);
    assert_eq!(s.recovery().orphan_temp_files.len(), 1);
    assert_eq!(
        fs::read(&journal).unwrap(),
        torn,
        "a reader changes nothing"
    );
    assert_eq!(s.status(), &Status::Running);
    assert!(!s.writer_alive());
    let missing: Vec<(String, usize)> = s
        .missing_frames()
        .into_iter()
        .map(|f| (f.pattern, f.exposure_index))
        .collect();
    assert_eq!(missing, vec![(p[1].clone(), 0), (p[1].clone(), 1)]);

    let mut w = SessionWriter::reopen(&dir).unwrap();
    assert_eq!(
        fs::read(&journal).unwrap(),
        good,
        "the writer cut the torn tail"
    );
    assert!(
        orphan_temps(&dir.join("raw")).unwrap().is_empty(),
        "and removed the temp file"
    );
    w.start_run(t("2025-03-04T07:00:00Z")).unwrap();
    w.record_frame(&p[1], 0, &frame(1, 0, &r)).unwrap();
    w.record_frame(&p[1], 1, &frame(1, 1, &r)).unwrap();
    w.finish(Status::Completed, t("2025-03-04T07:01:00Z"))
        .unwrap();
    drop(w);
    let s = Session::open(&dir).unwrap();
    assert_eq!(s.journal().len(), 4);
    assert!(s.missing_frames().is_empty());
    assert_eq!(s.journal()[2].run, 1);
    let runs = &s.manifest().runs;
    assert_eq!(runs.len(), 2);
    assert!(
        matches!(runs[0].exit, Some(Status::Interrupted { .. })),
        "{runs:?}"
    );
    assert_eq!(runs[1].exit, Some(Status::Completed));
}

#[test]
fn last_record_without_newline_is_kept() {
    let root = tempfile::tempdir().unwrap();
    let dir = good_session(root.path(), "ref-nonl");
    let journal = dir.join("frames.jsonl");
    let text = fs::read_to_string(&journal).unwrap();
    fs::write(&journal, text.trim_end()).unwrap();
    let s = Session::open(&dir).unwrap();
    assert_eq!(s.journal().len(), 4);
    assert!(s.recovery().torn_tail.is_none());
}

#[test]
fn one_writer_at_a_time_and_orphaned_runs_are_marked_interrupted() {
    let root = tempfile::tempdir().unwrap();
    let r = rig(8, 8, 12, vec![0.1]);
    let p = plan(2);
    let mut w = SessionWriter::create(
        root.path(),
        start("ref-lock", SessionKind::Reference, &p, r.clone()),
    )
    .unwrap();
    w.record_frame(&p[0], 0, &frame(0, 0, &r)).unwrap();
    let dir = root.path().join("ref-lock");
    assert!(Session::open(&dir).unwrap().writer_alive());
    assert!(matches!(
        SessionWriter::reopen(&dir),
        Err(SessionError::Locked { .. })
    ));
    // A live writer's session is left alone.
    assert!(
        interrupt_orphaned_runs(root.path(), "daemon restarted", t("2025-03-04T08:00:00Z"))
            .unwrap()
            .is_empty()
    );
    drop(w);
    let marked =
        interrupt_orphaned_runs(root.path(), "daemon restarted", t("2025-03-04T08:00:00Z"))
            .unwrap();
    assert_eq!(marked, vec!["ref-lock".to_string()]);
    let s = Session::open(&dir).unwrap();
    assert_eq!(
        s.status(),
        &Status::Interrupted {
            reason: "daemon restarted".into()
        }
    );
    assert_eq!(s.manifest().finished, Some(t("2025-03-04T08:00:00Z")));
    assert_eq!(s.missing_frames().len(), 1);
    assert!(
        interrupt_orphaned_runs(root.path(), "again", t("2025-03-04T09:00:00Z"))
            .unwrap()
            .is_empty()
    );
}

#[test]
fn record_frame_and_finish_refuse_what_does_not_fit() {
    let root = tempfile::tempdir().unwrap();
    let r = rig(8, 6, 12, vec![0.1, 0.2]);
    let p = plan(2);
    let mut w = SessionWriter::create(
        root.path(),
        start("ref-refuse", SessionKind::Reference, &p, r.clone()),
    )
    .unwrap();
    let good = frame(0, 0, &r);
    assert!(w.record_frame("not-planned", 0, &good).is_err());
    assert!(w.record_frame(&p[0], 2, &good).is_err());
    let mut small = good.clone();
    small.width = 6;
    small.pixels.truncate(36);
    assert!(w.record_frame(&p[0], 0, &small).is_err());
    let mut hot = good.clone();
    hot.pixels[5] = 4096;
    let e = w.record_frame(&p[0], 0, &hot).unwrap_err();
    assert!(err_text(&e).contains("4096"), "{e}");
    let mut nan = good.clone();
    nan.meta.exposure_s = f64::NAN;
    let e = w.record_frame(&p[0], 0, &nan).unwrap_err();
    assert!(err_text(&e).contains("meta.exposure_s"), "{e}");
    w.record_frame(&p[0], 0, &good).unwrap();
    assert!(w.record_frame(&p[0], 0, &good).is_err(), "recorded twice");
    let e = w
        .finish(Status::Completed, t("2025-03-04T06:00:00Z"))
        .unwrap_err();
    assert!(err_text(&e).contains("3 planned frames are missing"), "{e}");
    assert!(w
        .finish(Status::Running, t("2025-03-04T06:00:00Z"))
        .is_err());
    w.finish(Status::Cancelled, t("2025-03-04T06:00:00Z"))
        .unwrap();
    assert!(
        w.record_frame(&p[0], 1, &frame(0, 1, &r)).is_err(),
        "not running"
    );
    assert!(
        w.finish(Status::Completed, t("2025-03-04T06:00:01Z"))
            .is_err(),
        "already ended"
    );
    drop(w);
    let s = Session::open(&root.path().join("ref-refuse")).unwrap();
    assert_eq!(s.status(), &Status::Cancelled);
    assert_eq!(s.journal().len(), 1);
    // Duplicate session ids are refused.
    let e = SessionWriter::create(
        root.path(),
        start("ref-refuse", SessionKind::Reference, &p, r),
    )
    .unwrap_err();
    assert!(matches!(e, SessionError::AlreadyExists { .. }), "{e:?}");
}

// ---------------------------------------------------------------- paths

#[test]
fn names_from_outside_cannot_escape_the_session() {
    let root = tempfile::tempdir().unwrap();
    let dir = good_session(root.path(), "ref-paths");
    fs::write(root.path().join("secret.txt"), b"secret").unwrap();
    for id in ["..", "../ref-paths", "/etc", "ref-paths/..", ".hidden", ""] {
        assert!(Session::open_in(root.path(), id).is_err(), "{id:?}");
    }
    let s = Session::open_in(root.path(), "ref-paths").unwrap();
    for name in [
        "../secret.txt",
        "/etc/passwd",
        "raw/../../secret.txt",
        ".lock",
        ".reserve",
        "raw/",
        "",
        "raw\\x",
    ] {
        assert!(s.file_path(name).is_err(), "{name:?} served");
    }
    std::os::unix::fs::symlink(
        root.path().join("secret.txt"),
        dir.join("results").join("link.txt"),
    )
    .unwrap();
    let e = s.file_path("results/link.txt").unwrap_err();
    assert!(err_text(&e).contains("outside"), "{e}");
    assert!(s.file_path("hdr").is_err(), "a directory is not a file");
    let ok = s.file_path("manifest.json").unwrap();
    assert!(ok.ends_with("ref-paths/manifest.json"));
    assert!(s.read_planes("../x.exr").is_err());
    assert!(s.read_hdr("../../x").is_err());
}

#[test]
fn listing_shows_good_sessions_and_reports_broken_ones() {
    let root = tempfile::tempdir().unwrap();
    good_session(root.path(), "ref-a");
    good_session(root.path(), "ref-b");
    let broken = good_session(root.path(), "ref-c");
    fs::write(broken.join("manifest.json"), b"{").unwrap();
    fs::create_dir(root.path().join(".ref-d.creating-1-0")).unwrap();
    fs::write(root.path().join("stray-file"), b"x").unwrap();
    let list = list_sessions(root.path()).unwrap();
    let ids: Vec<&str> = list
        .sessions
        .iter()
        .map(|s| s.manifest.id.as_str())
        .collect();
    assert_eq!(ids, ["ref-a", "ref-b"]);
    assert_eq!(list.unreadable.len(), 1);
    assert!(err_text(&list.unreadable[0].1).contains("ref-c"));
    assert!(list_sessions(&root.path().join("none"))
        .unwrap()
        .sessions
        .is_empty());
}

// ---------------------------------------------------------------- hand-built

/// The example manifest in docs/session-format.md, with a session built by
/// hand around it (HDR images written with the exr crate directly, as
/// another tool would), opens and reads.
#[test]
fn documented_example_builds_a_replayable_hdr_session() {
    let (json, example) = crate::doc_manifest("<!-- example-manifest -->");
    let id = example["id"].as_str().unwrap().to_string();
    let root = tempfile::tempdir().unwrap();
    let dir = root.path().join(&id);
    fs::create_dir_all(&dir).unwrap();
    fs::write(dir.join("manifest.json"), &json).unwrap();
    let (w, h) = (
        example["rig"]["roi"]["width"].as_u64().unwrap() as usize,
        example["rig"]["roi"]["height"].as_u64().unwrap() as usize,
    );
    fs::create_dir(dir.join("hdr")).unwrap();
    for (i, pattern) in example["plan"].as_array().unwrap().iter().enumerate() {
        let pattern = pattern.as_str().unwrap();
        let y: Vec<f32> = (0..w * h).map(|j| (i * 1000 + j) as f32 * 1e-3).collect();
        write_exr(
            &dir.join("hdr").join(format!("{pattern}.exr")),
            (w, h),
            vec![("Y".into(), y)],
        );
    }
    let s = Session::open(&dir).unwrap();
    assert_eq!(s.manifest().replay_from, ReplayFrom::Hdr);
    assert!(s.journal().is_empty());
    assert_eq!(
        s.rig().camera.pixel_format,
        None,
        "the renderer example has no pixel format"
    );
    for (i, pattern) in s.manifest().plan.clone().iter().enumerate() {
        assert!(s.has_hdr(pattern));
        let hdr = s.read_hdr(pattern).unwrap();
        assert_eq!(
            hdr.get("Y").unwrap().get(3, 0),
            (i * 1000 + 3) as f32 * 1e-3
        );
    }
}

/// A session built from processed images may leave `rig.camera.pixel_format`
/// out (a renderer has none); one replayed from raw frames may not, and a
/// black level (a raw sample value) needs it.
#[test]
fn pixel_format_is_needed_only_for_raw_frames() {
    let root = tempfile::tempdir().unwrap();
    let write = |id: &str, edit: &dyn Fn(&mut serde_json::Value)| {
        let dir = root.path().join(id);
        fs::create_dir_all(&dir).unwrap();
        let mut v = serde_json::json!({
            "format_version": 1, "id": id, "kind": "reference",
            "created": "2025-03-01T12:00:00Z", "finished": "2025-03-01T12:00:00Z",
            "status": { "state": "completed" }, "replay_from": "hdr",
            "rig": {
                "camera": { "backend": "renderer", "sensor_width": 8, "sensor_height": 8 },
                "projector": { "width": 64, "height": 64 },
                "pattern_region": { "x": 0, "y": 0, "width": 64, "height": 64 },
                "roi": { "x": 0, "y": 0, "width": 8, "height": 8 },
                "exposure_bracket_s": [1.0], "plate_albedo": 0.9, "pixel_pitch_mm": 0.1,
                "software_version": "test"
            },
            "plan": ["est-x-c04-p000"]
        });
        edit(&mut v);
        fs::write(dir.join("manifest.json"), v.to_string()).unwrap();
        fs::write(dir.join("frames.jsonl"), "").unwrap();
        Session::open(&dir)
    };
    let s = write("hdr-none", &|_| {}).unwrap();
    assert_eq!(s.rig().camera.pixel_format, None);
    let s = write("hdr-mono", &|v| {
        v["rig"]["camera"]["pixel_format"] = serde_json::json!({"kind": "mono", "bits": 16})
    })
    .unwrap();
    assert_eq!(
        s.rig().camera.pixel_format,
        Some(PixelFormat::Mono { bits: 16 })
    );
    let e = err_text(&write("raw-none", &|v| v["replay_from"] = "raw".into()).unwrap_err());
    assert!(
        e.contains("raw-none") && e.contains("field `rig.camera.pixel_format`"),
        "{e}"
    );
    let e = err_text(
        &write("black-none", &|v| {
            v["rig"]["camera"]["black_level"] = 64.0.into()
        })
        .unwrap_err(),
    );
    assert!(e.contains("field `rig.camera.black_level`"), "{e}");
}

// ---------------------------------------------------------------- SIGKILL

const CHILD_ENV: &str = "SCATTERSCAN_SESSION_TEST_CHILD";
const DURABILITY_ENV: &str = "SCATTERSCAN_SESSION_TEST_DURABILITY";
const CHILD_DEADLINE: Duration = Duration::from_secs(60);

/// Re-runs this test binary, running only `test_name` (a test of this
/// module), in child mode.
fn spawn_child(test_name: &str, arg: &Path, durability: Durability) -> Child {
    // `--exact` wants the name as the binary lists it: this module's path
    // without the binary's own name (`session_store::TEST`).
    let module = module_path!()
        .split_once("::")
        .map_or(module_path!(), |(_binary, module)| module);
    let name = format!("{module}::{test_name}");
    Command::new(std::env::current_exe().unwrap())
        .args([name.as_str(), "--exact", "--nocapture", "--test-threads=1"])
        .env(CHILD_ENV, arg)
        .env(DURABILITY_ENV, format!("{durability:?}"))
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap()
}

/// A seeded xorshift for kill delays; set SCATTERSCAN_KILL_SEED to replay.
struct Rng(u64);
impl Rng {
    fn new() -> Rng {
        let seed = std::env::var("SCATTERSCAN_KILL_SEED")
            .ok()
            .and_then(|s| s.parse().ok())
            .unwrap_or_else(|| {
                std::time::SystemTime::now()
                    .duration_since(std::time::UNIX_EPOCH)
                    .unwrap()
                    .as_nanos() as u64
            });
        eprintln!("kill-delay seed {seed} (SCATTERSCAN_KILL_SEED={seed} to replay)");
        Rng(mix(seed) | 1)
    }
    fn below(&mut self, n: u64) -> u64 {
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 7;
        self.0 ^= self.0 << 17;
        self.0 % n
    }
}

fn wait_until(what: &str, mut done: impl FnMut() -> bool) {
    let t0 = Instant::now();
    while !done() {
        assert!(
            t0.elapsed() < Duration::from_secs(30),
            "timed out waiting for {what}"
        );
        std::thread::sleep(Duration::from_millis(1));
    }
}

/// Bytes of the block a version's body repeats.
const VERSION_BLOCK: usize = 4096;

/// A version of the big file: header (version, body length), a body that is
/// a function of the version, trailer (version). The body repeats one block
/// that holds the version in every 8 bytes, so any two versions differ in
/// every word, and it is built by whole-block copies: built byte by byte,
/// its cost grew with the test crate's opt-level until, unoptimised, the
/// child spent its time building versions instead of writing them and no
/// kill landed mid-write.
fn versioned(v: u64, len: usize) -> Vec<u8> {
    let block: Vec<u8> = (0..VERSION_BLOCK as u64 / 8)
        .flat_map(|i| (v ^ i.wrapping_mul(0x9e37_79b9_7f4a_7c15)).to_le_bytes())
        .collect();
    let mut b = Vec::with_capacity(len + 24);
    b.extend_from_slice(&v.to_le_bytes());
    b.extend_from_slice(&(len as u64).to_le_bytes());
    for start in (0..len).step_by(VERSION_BLOCK) {
        b.extend_from_slice(&block[..VERSION_BLOCK.min(len - start)]);
    }
    b.extend_from_slice(&v.to_le_bytes());
    b
}

/// The version a complete file holds; panics on a partial or mixed file.
fn check_versioned(bytes: &[u8]) -> u64 {
    assert!(
        bytes.len() >= 24,
        "file of {} bytes is truncated",
        bytes.len()
    );
    let v = u64::from_le_bytes(bytes[..8].try_into().unwrap());
    let len = u64::from_le_bytes(bytes[8..16].try_into().unwrap()) as usize;
    assert_eq!(
        bytes.len(),
        len + 24,
        "version {v}: length differs from its header"
    );
    assert!(
        bytes == versioned(v, len),
        "version {v}: content is not that version's"
    );
    v
}

const BIG_FILE_BODY: usize = 12 << 20;

#[test]
fn sigkill_during_atomic_writes_never_exposes_a_partial_file() {
    if let Some(path) = std::env::var_os(CHILD_ENV) {
        // Child: write ever newer versions until killed.
        let path = PathBuf::from(path);
        let mut v = fs::read(&path).map(|b| check_versioned(&b)).unwrap_or(0);
        let t0 = Instant::now();
        while t0.elapsed() < CHILD_DEADLINE {
            v += 1;
            write_atomic(&path, &versioned(v, BIG_FILE_BODY)).unwrap();
        }
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("big.bin");
    let mut rng = Rng::new();
    let mut last = 0;
    let mut temps_seen = 0;
    for round in 0..20 {
        let mut child = spawn_child(
            "sigkill_during_atomic_writes_never_exposes_a_partial_file",
            &path,
            Durability::PowerLoss,
        );
        wait_until("the child's first write", || {
            fs::read(&path).is_ok_and(|b| {
                b.len() >= 8 && u64::from_le_bytes(b[..8].try_into().unwrap()) > last
            })
        });
        std::thread::sleep(Duration::from_millis(rng.below(120)));
        child.kill().unwrap();
        child.wait().unwrap();
        let v = check_versioned(&fs::read(&path).unwrap());
        assert!(v > last, "round {round}: version went from {last} to {v}");
        last = v;
        temps_seen += remove_orphan_temps(dir.path()).unwrap().len();
    }
    eprintln!("20 kills: final version {last}, {temps_seen} kills landed mid-write");
    assert!(
        temps_seen > 0,
        "no kill landed during a write; the test proved nothing"
    );
}

const KILL_PLAN: usize = 120;

fn kill_rig() -> Rig {
    rig(128, 96, 12, vec![0.16, 3.0])
}

#[test]
fn sigkill_during_capture_leaves_a_resumable_session() {
    let p = plan(KILL_PLAN);
    let r = kill_rig();
    if let Some(root) = std::env::var_os(CHILD_ENV) {
        // Child: capture (or resume) until done or killed.
        let root = PathBuf::from(root);
        let dir = root.join("mat-kill");
        let mut w = if dir.exists() {
            let mut w = SessionWriter::reopen(&dir).unwrap();
            w.start_run(Utc::now().max(t("2025-03-04T05:06:07.123456789Z")))
                .unwrap();
            w
        } else {
            SessionWriter::create(
                &root,
                start("mat-kill", SessionKind::Material, &p, r.clone()),
            )
            .unwrap()
        };
        if std::env::var(DURABILITY_ENV).as_deref() == Ok("ProcessCrash") {
            w.set_durability(Durability::ProcessCrash);
        }
        for f in w.session().missing_frames() {
            let i = p.iter().position(|x| *x == f.pattern).unwrap();
            w.record_frame(
                &f.pattern,
                f.exposure_index,
                &frame(i, f.exposure_index, &r),
            )
            .unwrap();
        }
        w.finish(Status::Completed, Utc::now()).unwrap();
        return;
    }
    let root = tempfile::tempdir().unwrap();
    let dir = root.path().join("mat-kill");
    let journal_len = || fs::metadata(dir.join("frames.jsonl")).map_or(0, |m| m.len());
    let mut rng = Rng::new();
    let (mut launches, mut temps, mut torn) = (0, 0, 0);
    let verify = |s: &Session| {
        for rec in s.journal() {
            let i = p.iter().position(|x| *x == rec.pattern).unwrap();
            assert_eq!(
                s.read_raw_frame(rec).unwrap(),
                frame(i, rec.exposure_index, &r),
                "{}",
                rec.file
            );
        }
    };
    for _ in 0..20 {
        let before = journal_len();
        // Alternate the two durabilities: both must survive a kill.
        let durability = if launches % 2 == 0 {
            Durability::PowerLoss
        } else {
            Durability::ProcessCrash
        };
        let mut child = spawn_child(
            "sigkill_during_capture_leaves_a_resumable_session",
            root.path(),
            durability,
        );
        launches += 1;
        wait_until("the child to record a frame", || journal_len() > before);
        std::thread::sleep(Duration::from_millis(rng.below(100)));
        child.kill().unwrap();
        child.wait().unwrap();
        let s = Session::open(&dir).unwrap();
        verify(&s);
        temps += s.recovery().orphan_temp_files.len();
        torn += usize::from(s.recovery().torn_tail.is_some());
        if s.status() == &Status::Completed {
            break;
        }
        assert_eq!(s.status(), &Status::Running);
        assert!(
            !s.writer_alive(),
            "the kernel released the dead writer's lock"
        );
    }
    eprintln!("{launches} kills: {temps} left temp files, {torn} left a torn journal line");
    // Resume in this process and finish the capture.
    let mut w = SessionWriter::reopen(&dir).unwrap();
    if w.session().status().is_running() {
        w.start_run(Utc::now()).unwrap();
        for f in w.session().missing_frames() {
            let i = p.iter().position(|x| *x == f.pattern).unwrap();
            w.record_frame(
                &f.pattern,
                f.exposure_index,
                &frame(i, f.exposure_index, &r),
            )
            .unwrap();
        }
        w.finish(Status::Completed, Utc::now()).unwrap();
    }
    drop(w);
    let s = Session::open(&dir).unwrap();
    assert_eq!(s.status(), &Status::Completed);
    assert!(s.missing_frames().is_empty());
    assert_eq!(s.journal().len(), KILL_PLAN * 2);
    verify(&s);
    let runs = &s.manifest().runs;
    assert!(
        runs.len() >= launches,
        "{} runs for {launches} launches",
        runs.len()
    );
    assert!(runs[..runs.len() - 1]
        .iter()
        .all(|r| matches!(r.exit, Some(Status::Interrupted { .. }))));
}

// ---------------------------------------------------------------- disk full

struct Mount(PathBuf);
impl Drop for Mount {
    fn drop(&mut self) {
        let c = std::ffi::CString::new(self.0.as_os_str().as_encoded_bytes()).unwrap();
        // SAFETY: a valid path; detaching our own test mount.
        unsafe { libc::umount2(c.as_ptr(), libc::MNT_DETACH) };
    }
}

fn mount_small_tmpfs(at: &Path, size: &str) -> Option<Mount> {
    use std::ffi::CString;
    let target = CString::new(at.as_os_str().as_encoded_bytes()).unwrap();
    let opts = CString::new(format!("size={size}")).unwrap();
    // SAFETY: valid NUL-terminated strings for the duration of the call.
    let rc = unsafe {
        libc::mount(
            c"tmpfs".as_ptr(),
            target.as_ptr(),
            c"tmpfs".as_ptr(),
            0,
            opts.as_ptr().cast(),
        )
    };
    (rc == 0).then(|| Mount(at.to_path_buf()))
}

#[test]
fn full_disk_gives_a_clear_error_and_a_consistent_session() {
    let tmp = tempfile::tempdir().unwrap();
    let Some(mount) = mount_small_tmpfs(tmp.path(), "2m") else {
        skip_support::skip(
            "full_disk test",
            &format!(
                "cannot mount a tmpfs here ({}); needs root or CAP_SYS_ADMIN. \
                 The ENOSPC path is also covered by session::atomic's unit test.",
                std::io::Error::last_os_error()
            ),
        );
        return;
    };
    let r = rig(256, 256, 16, vec![0.5]);
    let p = plan(40);
    let mut w = SessionWriter::create(
        tmp.path(),
        start("mat-full", SessionKind::Material, &p, r.clone()),
    )
    .unwrap();
    let mut recorded = 0;
    let err = loop {
        match w.record_frame(&p[recorded], 0, &frame(recorded, 0, &r)) {
            Ok(_) => recorded += 1,
            Err(e) => break e,
        }
        assert!(recorded < p.len(), "2 MB tmpfs never filled");
    };
    let msg = err_text(&err);
    assert!(matches!(err, SessionError::NoSpace { .. }), "{err:?}");
    assert!(
        msg.contains(&format!("raw/{}.e0.exr", p[recorded])) && msg.contains("disk full"),
        "{msg}"
    );
    assert!(recorded >= 1, "not even one frame fitted");
    let dir = tmp.path().join("mat-full");
    assert!(
        orphan_temps(&dir.join("raw")).unwrap().is_empty(),
        "a half-written temp file was left"
    );
    let s = Session::open(&dir).unwrap();
    assert_eq!(s.journal().len(), recorded);
    for (i, rec) in s.journal().iter().enumerate() {
        assert_eq!(
            s.read_raw_frame(rec).unwrap().pixels,
            frame(i, 0, &r).pixels
        );
    }
    assert_eq!(s.missing_frames().len(), p.len() - recorded);
    // The stop record still fits: the store held space back for it.
    w.finish(
        Status::Failed {
            reason: msg.clone(),
        },
        t("2025-03-04T06:00:00Z"),
    )
    .unwrap();
    drop(w);
    let s = Session::open(&dir).unwrap();
    assert_eq!(s.status(), &Status::Failed { reason: msg });
    drop(mount);
}
