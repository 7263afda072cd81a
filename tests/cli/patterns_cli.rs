//! `scatterscan patterns --out DIR` end to end: the binary writes 166 PNGs
//! and an index, and the PNGs hold the documented formulas.

use std::collections::HashSet;
use std::path::Path;
use std::process::Command;

fn run(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_scatterscan"))
        .args(args)
        .output()
        .expect("the scatterscan binary runs")
}

/// (width, height, grey samples) of an 8-bit grey PNG.
fn decode(path: &Path) -> (u32, u32, Vec<u8>) {
    let decoder = png::Decoder::new(std::fs::File::open(path).unwrap());
    let mut reader = decoder.read_info().unwrap();
    let mut buf = vec![0; reader.output_buffer_size()];
    let info = reader.next_frame(&mut buf).unwrap();
    assert_eq!(
        info.color_type,
        png::ColorType::Grayscale,
        "{}",
        path.display()
    );
    assert_eq!(info.bit_depth, png::BitDepth::Eight, "{}", path.display());
    buf.truncate(info.buffer_size());
    (info.width, info.height, buf)
}

fn level(v: f64) -> u8 {
    (255.0 * v + 0.5).floor() as u8
}

#[test]
fn writes_166_pngs_and_an_index_with_the_default_region() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("pat");
    let result = run(&["patterns", "--out", out.to_str().unwrap()]);
    assert!(
        result.status.success(),
        "{}",
        String::from_utf8_lossy(&result.stderr)
    );

    let pngs: HashSet<String> = std::fs::read_dir(&out)
        .unwrap()
        .map(|e| e.unwrap().file_name().into_string().unwrap())
        .filter(|n| n.ends_with(".png"))
        .collect();
    assert_eq!(pngs.len(), 166);

    let index: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("index.json")).unwrap()).unwrap();
    assert_eq!(index["raster"]["width"], 1280);
    assert_eq!(index["raster"]["height"], 800);
    let region = &index["region"];
    assert_eq!(
        (
            &region["x"],
            &region["y"],
            &region["width"],
            &region["height"]
        ),
        (&256.into(), &16.into(), &768.into(), &768.into())
    );
    let entries = index["patterns"].as_array().unwrap();
    assert_eq!(entries.len(), 166);
    let files: HashSet<String> = entries
        .iter()
        .map(|e| e["file"].as_str().unwrap().to_string())
        .collect();
    assert_eq!(files, pngs);
    let kinds = |k: &str| entries.iter().filter(|e| e["kind"] == k).count();
    assert_eq!(
        [
            kinds("estimation"),
            kinds("separation"),
            kinds("product"),
            kinds("black"),
            kinds("white")
        ],
        [32, 4, 128, 1, 1]
    );
    let product = entries
        .iter()
        .find(|e| e["id"] == "est-y-c16-p090+sep-x-s180")
        .expect("product entry");
    assert_eq!(product["file"], "est-y-c16-p090+sep-x-s180.png");
    assert_eq!(product["axis"], "y");
    assert_eq!(product["cycles"], 16);
    assert_eq!(product["phase_deg"], 90);
    assert_eq!(product["separation_axis"], "x");
    assert_eq!(product["shift_deg"], 180);

    // The product, decoded, against the formula: sinusoid along y times a
    // 64-cycle square wave along x, black outside the region.
    let (w, h, px) = decode(&out.join("est-y-c16-p090+sep-x-s180.png"));
    assert_eq!((w, h), (1280, 800));
    for y in 0..800usize {
        for x in 0..1280usize {
            let inside = (256..1024).contains(&x) && (16..784).contains(&y);
            let want = if inside {
                let (i, j) = ((x - 256) as f64, (y - 16) as f64);
                let s = 0.5
                    + 0.5
                        * (2.0 * std::f64::consts::PI * 16.0 * (j + 0.5) / 768.0
                            + std::f64::consts::FRAC_PI_2)
                            .sin();
                let t = 64.0 * (i + 0.5) / 768.0 + 0.5;
                let q = if t - t.floor() < 0.5 { 1.0 } else { 0.0 };
                level(s * q)
            } else {
                0
            };
            assert_eq!(px[y * 1280 + x], want, "at {x},{y}");
        }
    }
    let (_, _, white) = decode(&out.join("white.png"));
    assert_eq!(white.iter().filter(|&&v| v == 255).count(), 768 * 768);
    assert_eq!(
        white.iter().filter(|&&v| v == 0).count(),
        1280 * 800 - 768 * 768
    );
}

#[test]
fn honours_raster_and_region_options() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path();
    let result = run(&[
        "patterns",
        "--out",
        out.to_str().unwrap(),
        "--width",
        "640",
        "--height",
        "480",
        "--region",
        "10,20,300,200",
    ]);
    assert!(
        result.status.success(),
        "{}",
        String::from_utf8_lossy(&result.stderr)
    );
    let (w, h, px) = decode(&out.join("est-x-c04-p045.png"));
    assert_eq!((w, h), (640, 480));
    for x in 0..300usize {
        let s = 0.5
            + 0.5
                * (2.0 * std::f64::consts::PI * 4.0 * (x as f64 + 0.5) / 300.0
                    + std::f64::consts::FRAC_PI_4)
                    .sin();
        assert_eq!(px[25 * 640 + 10 + x], level(s), "column {x}");
        assert_eq!(px[19 * 640 + 10 + x], 0);
        assert_eq!(px[220 * 640 + 10 + x], 0);
    }
}

#[test]
fn a_region_outside_the_raster_fails_clearly() {
    let dir = tempfile::tempdir().unwrap();
    let result = run(&[
        "patterns",
        "--out",
        dir.path().to_str().unwrap(),
        "--region",
        "1000,0,500,100",
    ]);
    assert!(!result.status.success());
    let stderr = String::from_utf8_lossy(&result.stderr);
    assert!(
        stderr.contains("1000,0,500,100") && stderr.contains("1280x800"),
        "{stderr}"
    );

    let result = run(&["patterns", "--out", "x", "--region", "1,2,3"]);
    assert!(!result.status.success());
    assert!(String::from_utf8_lossy(&result.stderr).contains("X,Y,W,H"));
}
