//! `scatterscan render` and `scatterscan export-sss`, run as the real binary
//! on hand-built sessions whose estimate (weights and widths) is chosen
//! here. Every expected value is computed in this file from the model's
//! definition (eq. 8 with unit-sum sampled Gaussians, `docs/estimator.md`),
//! by direct sums over the ROI, never by the code under test.

use crate::service_support;

use scatterscan::estimator::sss::read_sss;
use scatterscan::image::Plane;
use serde_json::{json, Value};
use std::path::{Path, PathBuf};

const W: usize = 64;
const H: usize = 64;

/// The discrete Gaussian of `docs/estimator.md`: `exp(-k²/2σ²)` normalised
/// to unit sum over the integers.
fn g1(sigma: f64, k: i64) -> f64 {
    let e = |j: i64| (-((j * j) as f64) / (2.0 * sigma * sigma)).exp();
    let n = (12.0 * sigma).ceil() as i64 + 1;
    let z: f64 = (-n..=n).map(e).sum();
    e(k) / z
}

/// One colour channel of a hand-built estimate.
struct Chan {
    name: &'static str,
    sigmas: Vec<f64>,
    weights: Vec<Plane<f32>>,
    /// Surface reflectance `ρ`, as an estimate of total images has it.
    rho: Option<Plane<f32>>,
}

/// Eq. 8 summed directly: `L(p) = Σ_h Σ_q ½ G_h(p - q) E(q) (W_h(q) + W_h(p))`,
/// as `½ Σ_h (G_h ∗ (E W_h) + W_h (G_h ∗ E))`, each sum over `q` taken
/// along the rows and then the columns (the sampled Gaussian is a product
/// of two one-dimensional ones).
fn expected(c: &Chan, light: &Plane<f32>) -> Vec<f64> {
    let e: Vec<f64> = light.data.iter().map(|&v| f64::from(v)).collect();
    let mut out = vec![0.0; W * H];
    for (&sigma, weights) in c.sigmas.iter().zip(&c.weights) {
        let t: Vec<f64> = (0..W.max(H) as i64).map(|k| g1(sigma, k)).collect();
        let w: Vec<f64> = weights.data.iter().map(|&v| f64::from(v)).collect();
        let ew: Vec<f64> = e.iter().zip(&w).map(|(e, w)| e * w).collect();
        let (of_ew, of_e) = (gaussian_sum(&ew, &t), gaussian_sum(&e, &t));
        for i in 0..W * H {
            out[i] += 0.5 * (of_ew[i] + w[i] * of_e[i]);
        }
    }
    out
}

/// `Σ_q G(p - q) f(q)` over the image for every `p`, with `t[k]` the
/// one-dimensional Gaussian at distance `k`: along the rows, then along
/// the columns.
fn gaussian_sum(f: &[f64], t: &[f64]) -> Vec<f64> {
    along_lines(&along_lines(f, t, 1, W), t, W, H)
}

/// `Σ_q t[|c - q|] f(line, q)` for every pixel, where a line holds `len`
/// pixels `step` apart and `c` is the pixel's place on its line.
fn along_lines(f: &[f64], t: &[f64], step: usize, len: usize) -> Vec<f64> {
    (0..W * H)
        .map(|i| {
            let c = (i / step) % len;
            let start = i - c * step;
            let mut sum = 0.0;
            for q in 0..len {
                sum += t[c.abs_diff(q)] * f[start + q * step];
            }
            sum
        })
        .collect()
}

/// Writes a material session `root/id` by hand (`docs/session-format.md`):
/// the manifest, `results/estimate.json` with each channel's widths and
/// `results/weights.exr` with `w<h>.<C>` (and `rho.<C>` where a channel has
/// `ρ`).
fn make_session(root: &Path, id: &str, chans: &[Chan]) -> PathBuf {
    let dir = root.join(id);
    std::fs::create_dir_all(dir.join("results")).unwrap();
    let manifest = json!({
        "format_version": 1,
        "id": id,
        "kind": "material",
        "reference": "ref-hand-built",
        "created": "2025-03-01T12:00:00Z",
        "finished": "2025-03-01T12:00:00Z",
        "status": { "state": "completed" },
        "replay_from": "separated",
        "rig": {
            "camera": {
                "vendor": "hand", "model": "built", "backend": "renderer",
                "sensor_width": 256, "sensor_height": 256,
                "pixel_format": { "kind": "mono", "bits": 16 }
            },
            "projector": { "output": "virtual", "width": 1280, "height": 800 },
            "pattern_region": { "x": 256, "y": 16, "width": 768, "height": 768 },
            "roi": { "x": 0, "y": 0, "width": W, "height": H },
            "exposure_bracket_s": [1.0],
            "plate_albedo": 0.99,
            "pixel_pitch_mm": 0.05,
            "software_version": "tests/cli/render_cli.rs"
        },
        "plan": ["est-x-c04-p000+sep-y-s000"]
    });
    std::fs::write(
        dir.join("manifest.json"),
        serde_json::to_vec_pretty(&manifest).unwrap(),
    )
    .unwrap();
    let summary = json!({
        "channels": chans
            .iter()
            .map(|c| json!({ "channel": c.name, "sigmas_px": c.sigmas }))
            .collect::<Vec<_>>(),
    });
    std::fs::write(
        dir.join("results/estimate.json"),
        serde_json::to_vec_pretty(&summary).unwrap(),
    )
    .unwrap();
    let named: Vec<(String, &Plane<f32>)> = chans
        .iter()
        .flat_map(|c| {
            let weights = c.weights.iter().enumerate();
            let weights = weights.map(|(h, w)| (format!("w{h}.{}", c.name), w));
            weights.chain(c.rho.iter().map(|r| (format!("rho.{}", c.name), r)))
        })
        .collect();
    let planes: Vec<(&str, &Plane<f32>)> = named.iter().map(|(n, p)| (n.as_str(), *p)).collect();
    scatterscan::session::write_planes_file(&dir.join("results/weights.exr"), &planes).unwrap();
    dir
}

/// A mono estimate whose weights rise linearly from left to right.
fn mono() -> Vec<Chan> {
    let a = [0.5f32, 0.3, 0.15];
    vec![Chan {
        name: "Y",
        sigmas: vec![3.0, 1.2, 0.5],
        weights: a
            .iter()
            .map(|&a| Plane::from_fn(W, H, |x, _| a * (1.0 + x as f32 / W as f32)))
            .collect(),
        rho: None,
    }]
}

/// An RGB estimate: constant weights, different widths per channel.
fn rgb() -> Vec<Chan> {
    let chan = |name, sigmas: Vec<f64>, w: &[f32]| Chan {
        name,
        sigmas,
        weights: w.iter().map(|&v| Plane::filled(W, H, v)).collect(),
        rho: None,
    };
    vec![
        chan("R", vec![4.0, 1.0], &[0.6, 0.2]),
        chan("G", vec![2.5, 0.8], &[0.3, 0.25]),
        chan("B", vec![1.5, 0.6], &[0.1, 0.4]),
    ]
}

/// A surface reflectance `ρ` that varies across the ROI (a transposed or
/// shifted plane would show), positive everywhere.
fn rho_plane(base: f32) -> Plane<f32> {
    Plane::from_fn(W, H, |x, y| {
        base * (1.0 + 0.5 * y as f32 / H as f32) + 0.002 * (x % 5) as f32
    })
}

/// `chans` as an estimate of total images: each channel with its own `ρ`.
fn with_rho(mut chans: Vec<Chan>) -> Vec<Chan> {
    for (k, c) in chans.iter_mut().enumerate() {
        c.rho = Some(rho_plane(0.04 + 0.03 * k as f32));
    }
    chans
}

/// The total appearance: the surface reflection `ρ(p) E(p)` plus eq. 8
/// summed directly ([`expected`]).
fn expected_total(c: &Chan, light: &Plane<f32>) -> Vec<f64> {
    let rho = c.rho.as_ref().expect("a channel with ρ");
    let mut out = expected(c, light);
    for (i, o) in out.iter_mut().enumerate() {
        let (x, y) = (i % W, i / W);
        *o += f64::from(rho.get(x, y)) * f64::from(light.get(x, y));
    }
    out
}

fn run(args: &[&str]) -> (bool, String, String) {
    service_support::run_cli(args, Path::new("."))
}

/// `render SESSION --light LIGHT --out OUT`, which must succeed; returns
/// its JSON line.
fn render(session: &Path, light: &str, out: &Path) -> Value {
    render_with(session, light, out, &[])
}

/// `render` with extra arguments (`--appearance ...`), which must succeed.
fn render_with(session: &Path, light: &str, out: &Path, extra: &[&str]) -> Value {
    let mut args = vec![
        "render",
        session.to_str().unwrap(),
        "--light",
        light,
        "--out",
        out.to_str().unwrap(),
    ];
    args.extend_from_slice(extra);
    let (ok, stdout, stderr) = run(&args);
    assert!(
        ok,
        "render --light {light} {extra:?} failed:\n{stdout}\n{stderr}"
    );
    service_support::last_json(&stdout)
}

/// An RGB light image, each channel lit in its own places (a band, a
/// lattice at half intensity, one pixel), written as an 8-bit PNG
/// (`v / 255`) in `dir`.
fn rgb_light_png(dir: &Path) -> (PathBuf, Vec<[u8; 3]>) {
    let rgb_light: Vec<[u8; 3]> = (0..W * H)
        .map(|i| {
            let (x, y) = (i % W, i / W);
            [
                if x < 20 { 255 } else { 0 },
                if (x + y) % 9 == 0 { 128 } else { 0 },
                if (x, y) == (40, 12) { 255 } else { 0 },
            ]
        })
        .collect();
    let png_light = dir.join("rgb-light.png");
    write_png(
        &png_light,
        W,
        H,
        png::ColorType::Rgb,
        png::BitDepth::Eight,
        &rgb_light.concat(),
    );
    (png_light, rgb_light)
}

/// The EXR's channels, read with the `exr` crate (not scatterscan's reader).
fn read_exr(path: &Path) -> Vec<(String, Vec<f32>)> {
    let (size, channels) = service_support::read_exr(path);
    assert_eq!(size, (W, H), "EXR size");
    channels
}

fn channel<'a>(exr: &'a [(String, Vec<f32>)], name: &str) -> &'a [f32] {
    &exr.iter()
        .find(|(n, _)| n == name)
        .unwrap_or_else(|| panic!("no channel {name}"))
        .1
}

fn assert_close(got: &[f32], want: &[f64], what: &str) {
    let peak = want.iter().cloned().fold(0.0f64, f64::max);
    assert!(peak > 0.0, "{what}: nothing lit");
    for (i, (&g, &w)) in got.iter().zip(want).enumerate() {
        assert!(
            (f64::from(g) - w).abs() <= 5e-5 * peak,
            "{what}: pixel ({}, {}) is {g}, expected {w} (peak {peak})",
            i % W,
            i / W
        );
    }
}

fn light_plane(f: impl Fn(usize, usize) -> f32) -> Plane<f32> {
    Plane::from_fn(W, H, f)
}

#[test]
fn lights_predict_eq8_over_the_whole_roi() {
    let dir = tempfile::tempdir().unwrap();
    let chans = mono();
    let session = make_session(dir.path(), "mat-hand-mono", &chans);
    let c = &chans[0];

    // Uniform light: away from the border (32 px ≥ 10 σ_max) a linear weight
    // map convolves to itself, so the centre is Σ_h W_h(centre).
    let out = dir.path().join("uniform.exr");
    let line = render(&session, "uniform", &out);
    assert_eq!(line["channels"], json!(["Y"]));
    assert_eq!(line["appearance"], json!("subsurface"), "the default");
    assert_eq!(
        (line["width"].as_u64(), line["height"].as_u64()),
        (Some(64), Some(64))
    );
    let exr = read_exr(&out);
    assert_eq!(exr.len(), 1, "one channel for a mono estimate");
    let y = channel(&exr, "Y");
    let centre: f64 = [0.5, 0.3, 0.15].iter().map(|a| a * 1.5).sum();
    let got = f64::from(y[32 * W + 32]);
    assert!(
        (got - centre).abs() < 1e-5 * centre,
        "uniform centre {got}, expected {centre}"
    );
    assert_close(y, &expected(c, &light_plane(|_, _| 1.0)), "uniform");

    // Point light at the default centre (32, 32): the profile, with the
    // symmetric weights of eq. 8: L(p) = Σ_h ½ G_h(p - c) (W_h(c) + W_h(p)).
    let out = dir.path().join("point.exr");
    render(&session, "point", &out);
    let y = read_exr(&out).remove(0).1;
    for d in [0usize, 1, 3, 7] {
        let want: f64 = c
            .sigmas
            .iter()
            .zip(&c.weights)
            .map(|(&s, w)| {
                0.5 * g1(s, d as i64) * g1(s, 0) * f64::from(w.get(32, 32) + w.get(32 + d, 32))
            })
            .sum();
        let got = f64::from(y[32 * W + 32 + d]);
        assert!(
            (got - want).abs() <= 5e-5 * want.max(1e-3),
            "point light at offset {d}: {got}, expected {want}"
        );
    }
    assert_close(
        &y,
        &expected(c, &light_plane(|x, y| ((x, y) == (32, 32)) as u8 as f32)),
        "point",
    );

    // A horizontal line: across it, the 1-D Gaussian times the weights.
    let out = dir.path().join("line.exr");
    render(&session, "line:y=20", &out);
    let y = read_exr(&out).remove(0).1;
    for d in 0..8usize {
        let want: f64 = c
            .sigmas
            .iter()
            .zip(&c.weights)
            .map(|(&s, w)| g1(s, d as i64) * f64::from(w.get(32, 0)))
            .sum();
        let got = f64::from(y[(20 + d) * W + 32]);
        assert!(
            (got - want).abs() <= 5e-5 * want.max(1e-3),
            "line light at row offset {d}: {got}, expected {want}"
        );
    }
    assert_close(
        &y,
        &expected(c, &light_plane(|_, y| (y == 20) as u8 as f32)),
        "line:y=20",
    );

    // The default line (vertical through the centre) and an explicit one.
    for (spec, lit) in [
        (
            "line",
            Box::new(|x: usize, _: usize| x == 32) as Box<dyn Fn(usize, usize) -> bool>,
        ),
        ("line:x=5", Box::new(|x: usize, _: usize| x == 5)),
        (
            "point:x=10,y=50",
            Box::new(|x: usize, y: usize| (x, y) == (10, 50)),
        ),
        // Default disc: r = 64/8 = 8 at the centre.
        (
            "disc",
            Box::new(|x: usize, y: usize| {
                let (u, v) = (x as f64 - 32.0, y as f64 - 32.0);
                u * u + v * v <= 64.0
            }),
        ),
        (
            "disc:r=5.5,cx=12,cy=40.5",
            Box::new(|x: usize, y: usize| {
                let (u, v) = (x as f64 - 12.0, y as f64 - 40.5);
                u * u + v * v <= 5.5 * 5.5
            }),
        ),
    ] {
        let out = dir.path().join("light.exr");
        render(&session, spec, &out);
        let y = read_exr(&out).remove(0).1;
        assert_close(
            &y,
            &expected(c, &light_plane(|x, y| lit(x, y) as u8 as f32)),
            spec,
        );
    }

    // An image light, as EXR (any values ≥ 0) and as 16-bit grey PNG (v / 65535).
    let ramp = light_plane(|x, y| if y < 40 { (x % 7) as f32 * 0.25 } else { 0.0 });
    let exr_light = dir.path().join("ramp.exr");
    scatterscan::session::write_planes_file(&exr_light, &[("Y", &ramp)]).unwrap();
    let out = dir.path().join("image.exr");
    render(&session, &format!("image:{}", exr_light.display()), &out);
    assert_close(
        &read_exr(&out).remove(0).1,
        &expected(c, &ramp),
        "EXR image light",
    );

    let codes: Vec<u16> = (0..W * H)
        .map(|i| {
            if i % W > 40 {
                65535
            } else {
                (i % 13) as u16 * 4000
            }
        })
        .collect();
    let png_light = dir.path().join("light16.png");
    write_png(
        &png_light,
        W,
        H,
        png::ColorType::Grayscale,
        png::BitDepth::Sixteen,
        &{
            codes
                .iter()
                .flat_map(|c| c.to_be_bytes())
                .collect::<Vec<u8>>()
        },
    );
    let out = dir.path().join("image-png.exr");
    render(&session, &format!("image:{}", png_light.display()), &out);
    let light = light_plane(|x, y| f32::from(codes[y * W + x]) / 65535.0);
    assert_close(
        &read_exr(&out).remove(0).1,
        &expected(c, &light),
        "16-bit PNG light",
    );
}

fn write_png(
    path: &Path,
    w: usize,
    h: usize,
    colour: png::ColorType,
    depth: png::BitDepth,
    data: &[u8],
) {
    let file = std::fs::File::create(path).unwrap();
    let mut enc = png::Encoder::new(std::io::BufWriter::new(file), w as u32, h as u32);
    enc.set_color(colour);
    enc.set_depth(depth);
    let mut wr = enc.write_header().unwrap();
    wr.write_image_data(data).unwrap();
    wr.finish().unwrap();
}

/// The sRGB transfer curve (IEC 61966-2-1), as the preview is documented.
fn srgb(v: f64) -> f64 {
    if v <= 0.0031308 {
        12.92 * v
    } else {
        1.055 * v.powf(1.0 / 2.4) - 0.055
    }
}

/// Decodes a PNG: (width, height, colour type, 8-bit samples).
fn read_png(path: &Path) -> (u32, u32, png::ColorType, Vec<u8>) {
    let decoder = png::Decoder::new(std::fs::File::open(path).expect("preview exists"));
    let mut reader = decoder.read_info().expect("a valid PNG");
    let mut buf = vec![0; reader.output_buffer_size()];
    let info = reader.next_frame(&mut buf).expect("a valid PNG");
    assert_eq!(info.bit_depth, png::BitDepth::Eight);
    buf.truncate(info.buffer_size());
    (info.width, info.height, info.color_type, buf)
}

/// Checks the preview against the documented tone mapping: values over the
/// 99.5th percentile of all values (rank ⌈0.995 n⌉), clipped, sRGB, 8 bit.
fn check_preview(preview: &Path, exr: &[(String, Vec<f32>)], names: &[&str], reported_white: f64) {
    let mut all: Vec<f32> = names
        .iter()
        .flat_map(|n| channel(exr, n).iter().copied())
        .collect();
    all.sort_by(f32::total_cmp);
    let white = f64::from(all[(0.995 * all.len() as f64).ceil() as usize - 1]);
    assert!(
        (white - reported_white).abs() <= 1e-6 * white,
        "preview white {reported_white}, the 99.5th percentile is {white}"
    );
    let (w, h, colour, data) = read_png(preview);
    assert_eq!((w, h), (W as u32, H as u32), "preview size");
    let want_colour = if names.len() == 3 {
        png::ColorType::Rgb
    } else {
        png::ColorType::Grayscale
    };
    assert_eq!(colour, want_colour);
    let mut clipped = 0;
    for i in 0..W * H {
        for (k, n) in names.iter().enumerate() {
            let v = f64::from(channel(exr, n)[i]) / white;
            clipped += usize::from(v > 1.0);
            let want = (srgb(v.clamp(0.0, 1.0)) * 255.0).round();
            let got = f64::from(data[i * names.len() + k]);
            assert!(
                (got - want).abs() <= 1.0,
                "preview pixel {i} channel {n}: {got}, expected {want}"
            );
        }
    }
    assert!(
        clipped <= all.len() / 200,
        "at most 0.5% of the values are clipped, {clipped} were"
    );
}

#[test]
fn rgb_estimate_renders_three_channels_and_an_rgb_preview() {
    let dir = tempfile::tempdir().unwrap();
    let chans = rgb();
    let session = make_session(dir.path(), "mat-hand-rgb", &chans);

    let out = dir.path().join("relit.exr");
    let line = render(&session, "uniform", &out);
    assert_eq!(line["channels"], json!(["R", "G", "B"]));
    let preview = dir.path().join("relit.png");
    assert_eq!(line["preview"], json!(preview));
    let exr = read_exr(&out);
    let mut names: Vec<&str> = exr.iter().map(|(n, _)| n.as_str()).collect();
    names.sort_unstable();
    assert_eq!(names, ["B", "G", "R"]);
    // Constant weights under uniform light: the centre is the albedo Σ_h w_h.
    for (c, albedo) in [("R", 0.8), ("G", 0.55), ("B", 0.5)] {
        let got = f64::from(channel(&exr, c)[32 * W + 32]);
        assert!(
            (got - albedo).abs() < 1e-5,
            "{c}: centre {got}, expected {albedo}"
        );
    }
    check_preview(
        &preview,
        &exr,
        &["R", "G", "B"],
        line["preview_white"].as_f64().unwrap(),
    );

    // An RGB light image (8-bit PNG, v / 255): each channel lit by its own.
    let (png_light, rgb_light) = rgb_light_png(dir.path());
    let out = dir.path().join("rgb-lit.exr");
    let line = render(&session, &format!("image:{}", png_light.display()), &out);
    let exr = read_exr(&out);
    for (k, c) in chans.iter().enumerate() {
        let light = light_plane(|x, y| f32::from(rgb_light[y * W + x][k]) / 255.0);
        assert_close(channel(&exr, c.name), &expected(c, &light), c.name);
    }
    check_preview(
        &dir.path().join("rgb-lit.png"),
        &exr,
        &["R", "G", "B"],
        line["preview_white"].as_f64().unwrap(),
    );
}

#[test]
fn mono_preview_is_tone_mapped_as_documented() {
    let dir = tempfile::tempdir().unwrap();
    let session = make_session(dir.path(), "mat-hand-mono", &mono());
    let out = dir.path().join("disc.exr");
    let line = render(&session, "disc:r=12", &out);
    let exr = read_exr(&out);
    check_preview(
        &dir.path().join("disc.png"),
        &exr,
        &["Y"],
        line["preview_white"].as_f64().unwrap(),
    );
}

#[test]
fn export_sss_writes_the_stored_weights_and_widths() {
    let dir = tempfile::tempdir().unwrap();
    for (id, make) in [
        ("mat-hand-mono", mono as fn() -> Vec<Chan>),
        ("mat-hand-rgb", rgb),
    ] {
        let chans = make();
        let session = make_session(dir.path(), id, &chans);
        let file = dir.path().join(format!("{id}.sss"));
        let (ok, stdout, stderr) = run(&[
            "export-sss",
            session.to_str().unwrap(),
            "--out",
            file.to_str().unwrap(),
        ]);
        assert!(ok, "export-sss failed:\n{stdout}\n{stderr}");
        let bytes = std::fs::read(&file).unwrap();
        // Header: width, height, n_gauss, ksize = 2 min(19, ⌈3 σ_max⌉) + 1.
        let u = |i: usize| u32::from_le_bytes(bytes[4 * i..4 * i + 4].try_into().unwrap());
        let ng = chans[0].sigmas.len();
        let smax = chans
            .iter()
            .flat_map(|c| c.sigmas.iter().copied())
            .fold(0.0, f64::max);
        assert_eq!(
            [u(0), u(1), u(2), u(3)],
            [
                W as u32,
                H as u32,
                ng as u32,
                2 * (3.0 * smax).ceil().min(19.0) as u32 + 1
            ]
        );
        let sss = read_sss(&bytes[..]).expect("read_sss");
        assert_eq!(sss.channels.len(), 3);
        for (k, got) in sss.channels.iter().enumerate() {
            // A mono estimate fills R, G and B.
            let want = &chans[k % chans.len()];
            for (g, w) in got.sigmas_px.iter().zip(&want.sigmas) {
                assert!(
                    (g - w).abs() < 1e-12 * w,
                    "{id} channel {k}: σ {g}, stored {w}"
                );
            }
            assert_eq!(got.weights, want.weights, "{id} channel {k}: weights");
        }

        // The `.sss` file is the subsurface model: an estimate with `ρ`
        // exports the very same bytes (LinSSS has no surface term).
        let rho_id = format!("{id}-rho");
        let rho_session = make_session(dir.path(), &rho_id, &with_rho(make()));
        let rho_file = dir.path().join(format!("{rho_id}.sss"));
        let (ok, stdout, stderr) = run(&[
            "export-sss",
            rho_session.to_str().unwrap(),
            "--out",
            rho_file.to_str().unwrap(),
        ]);
        assert!(ok, "export-sss with ρ failed:\n{stdout}\n{stderr}");
        assert!(
            std::fs::read(&rho_file).unwrap() == bytes,
            "{id}: the .sss of an estimate with ρ differs from the one without"
        );
    }
}

#[test]
fn read_estimate_keeps_the_surface_reflectance() {
    use scatterscan::engine::process::read_estimate;
    use scatterscan::session::Session;
    let dir = tempfile::tempdir().unwrap();
    for (id, chans) in [
        ("mat-hand-mono-rho", with_rho(mono())),
        ("mat-hand-rgb-rho", with_rho(rgb())),
        ("mat-hand-rgb", rgb()),
    ] {
        let session = make_session(dir.path(), id, &chans);
        let stored = read_estimate(&Session::open(&session).unwrap()).expect("read_estimate");
        let names: Vec<&str> = chans.iter().map(|c| c.name).collect();
        assert_eq!(stored.channels, names, "{id}");
        for (m, c) in stored.models.iter().zip(&chans) {
            assert_eq!(m.weights, c.weights, "{id} {}: weights", c.name);
            assert_eq!(m.sigmas_px, c.sigmas, "{id} {}: widths", c.name);
            assert_eq!(m.surface, c.rho, "{id} {}: rho.{}", c.name, c.name);
        }
    }
}

#[test]
fn total_appearance_adds_the_surface_reflection() {
    let dir = tempfile::tempdir().unwrap();
    let chans = with_rho(mono());
    let session = make_session(dir.path(), "mat-hand-total", &chans);
    let c = &chans[0];
    let total = ["--appearance", "total"];

    // Uniform light: at the centre, Σ_h W_h + ρ.
    let out = dir.path().join("total-uniform.exr");
    let line = render_with(&session, "uniform", &out, &total);
    assert_eq!(line["appearance"], json!("total"));
    let y = channel(&read_exr(&out), "Y").to_vec();
    let centre: f64 = [0.5, 0.3, 0.15].iter().map(|a| a * 1.5).sum::<f64>()
        + f64::from(c.rho.as_ref().unwrap().get(32, 32));
    let got = f64::from(y[32 * W + 32]);
    assert!(
        (got - centre).abs() < 1e-5 * centre,
        "total uniform centre {got}, expected {centre}"
    );
    assert_close(
        &y,
        &expected_total(c, &light_plane(|_, _| 1.0)),
        "total uniform",
    );

    let ramp = light_plane(|x, y| if y < 40 { (x % 7) as f32 * 0.25 } else { 0.0 });
    let ramp_file = dir.path().join("ramp.exr");
    scatterscan::session::write_planes_file(&ramp_file, &[("Y", &ramp)]).unwrap();
    let ramp_spec = format!("image:{}", ramp_file.display());
    let disc = |x: usize, y: usize| {
        let (u, v) = (x as f64 - 12.0, y as f64 - 40.5);
        (u * u + v * v <= 5.5 * 5.5) as u8 as f32
    };
    for (spec, light) in [
        ("disc:r=5.5,cx=12,cy=40.5", light_plane(disc)),
        (
            "point:x=10,y=50",
            light_plane(|x, y| ((x, y) == (10, 50)) as u8 as f32),
        ),
        (ramp_spec.as_str(), ramp.clone()),
    ] {
        let out = dir.path().join("total.exr");
        let line = render_with(&session, spec, &out, &total);
        assert_eq!(line["appearance"], json!("total"), "{spec}");
        let exr = read_exr(&out);
        assert_close(channel(&exr, "Y"), &expected_total(c, &light), spec);
        check_preview(
            &dir.path().join("total.png"),
            &exr,
            &["Y"],
            line["preview_white"].as_f64().unwrap(),
        );
        // The default, and asked for: the subsurface image, ρ left out.
        for extra in [&[][..], &["--appearance", "subsurface"]] {
            let out = dir.path().join("sub.exr");
            let line = render_with(&session, spec, &out, extra);
            assert_eq!(line["appearance"], json!("subsurface"), "{spec} {extra:?}");
            assert_close(
                channel(&read_exr(&out), "Y"),
                &expected(c, &light),
                &format!("{spec} {extra:?}"),
            );
        }
    }

    // RGB: each channel's own ρ under its own light (an RGB PNG, v / 255).
    let chans = with_rho(rgb());
    let session = make_session(dir.path(), "mat-hand-total-rgb", &chans);
    let (png_light, rgb_light) = rgb_light_png(dir.path());
    let out = dir.path().join("total-rgb.exr");
    let line = render_with(
        &session,
        &format!("image:{}", png_light.display()),
        &out,
        &total,
    );
    assert_eq!(line["appearance"], json!("total"));
    let exr = read_exr(&out);
    for (k, c) in chans.iter().enumerate() {
        let light = light_plane(|x, y| f32::from(rgb_light[y * W + x][k]) / 255.0);
        assert_close(channel(&exr, c.name), &expected_total(c, &light), c.name);
    }
}

#[test]
fn total_appearance_without_rho_fails_naming_the_session() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("never.exr");
    let o = out.to_str().unwrap();
    // An estimate of separated images (or one stored before ρ): no `rho.Y`.
    let session = make_session(dir.path(), "mat-hand-separated", &mono());
    let s = session.to_str().unwrap();
    fails(
        &["render", s, "--appearance", "total", "--out", o],
        &out,
        &[
            "mat-hand-separated",
            "no surface reflectance was fitted",
            "rho.Y",
            "weights.exr",
            "input = \"total\"",
        ],
    );
    // ρ for some colour channels only: the missing ones are named.
    let mut chans = rgb();
    chans[0].rho = Some(rho_plane(0.05));
    let partial = make_session(dir.path(), "mat-hand-partial", &chans);
    fails(
        &[
            "render",
            partial.to_str().unwrap(),
            "--appearance",
            "total",
            "--out",
            o,
        ],
        &out,
        &["mat-hand-partial", "rho.G, rho.B"],
    );
    // Not an appearance.
    fails(
        &["render", s, "--appearance", "glossy", "--out", o],
        &out,
        &["glossy", "subsurface", "total"],
    );
    // The same session renders its subsurface image.
    let line = render_with(&session, "uniform", &out, &["--appearance", "subsurface"]);
    assert_eq!(line["appearance"], json!("subsurface"));
}

/// Runs `render` expecting failure: the message must contain every one of
/// `needles`, and no output may be left behind.
fn fails(args: &[&str], out: &Path, needles: &[&str]) {
    let (ok, stdout, stderr) = run(args);
    assert!(!ok, "{args:?} succeeded:\n{stdout}");
    assert!(!stderr.contains("panicked"), "{args:?} panicked:\n{stderr}");
    for n in needles {
        assert!(
            stderr.contains(n),
            "{args:?}: {n:?} not in the message:\n{stderr}"
        );
    }
    assert!(!out.exists(), "{args:?} left {}", out.display());
    assert!(
        !out.with_extension("png").exists(),
        "{args:?} left a preview"
    );
}

#[test]
fn bad_input_fails_naming_the_problem_and_writes_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let session = make_session(dir.path(), "mat-hand-mono", &mono());
    let s = session.to_str().unwrap();
    let out = dir.path().join("never.exr");
    let o = out.to_str().unwrap();
    let small = dir.path().join("small.png");
    write_png(
        &small,
        10,
        8,
        png::ColorType::Grayscale,
        png::BitDepth::Eight,
        &[7u8; 80],
    );
    let small_light = format!("image:{}", small.display());
    let missing_light = format!("image:{}", dir.path().join("nowhere.exr").display());
    let text = dir.path().join("light.txt");
    std::fs::write(&text, "1 2 3").unwrap();
    let text_light = format!("image:{}", text.display());
    for (light, needles) in [
        ("blob", &["blob"][..]),
        ("disc:r=-2", &["r", "-2"]),
        ("disc:r=abc", &["r", "abc"]),
        ("disc:radius=3", &["radius"]),
        ("point:x=64", &["x = 64", "64x64"]),
        ("point:x=1,x=2", &["x", "twice"]),
        ("line:x=1,y=2", &["not both"]),
        ("line:y=-1", &["y", "-1"]),
        ("uniform:x=1", &["uniform"]),
        ("disc:r=2,cx=500", &["lights no pixel"]),
        (small_light.as_str(), &["small.png", "10x8", "64x64"]),
        (missing_light.as_str(), &["nowhere.exr"]),
        (text_light.as_str(), &["light.txt"]),
    ] {
        fails(&["render", s, "--light", light, "--out", o], &out, needles);
    }
    // Not an .exr output.
    let jpg = dir.path().join("out.jpg");
    fails(
        &["render", s, "--out", jpg.to_str().unwrap()],
        &jpg,
        &["out.jpg", ".exr"],
    );
    // No such session.
    let nowhere = dir.path().join("no-such-session");
    fails(
        &["render", nowhere.to_str().unwrap(), "--out", o],
        &out,
        &["no-such-session"],
    );
    // The summary lists three widths, the weights file has two maps.
    let broken = make_session(dir.path(), "mat-hand-broken", &mono());
    let w = mono().remove(0).weights;
    scatterscan::session::write_planes_file(
        &broken.join("results/weights.exr"),
        &[("w0.Y", &w[0]), ("w1.Y", &w[1])],
    )
    .unwrap();
    fails(
        &["render", broken.to_str().unwrap(), "--out", o],
        &out,
        &["w2.Y", "weights.exr"],
    );
    // A negative width in the summary.
    let negative = make_session(dir.path(), "mat-hand-negative", &mono());
    std::fs::write(
        negative.join("results/estimate.json"),
        r#"{"channels": [{"channel": "Y", "sigmas_px": [3.0, -1.0, 0.5]}]}"#,
    )
    .unwrap();
    fails(
        &["render", negative.to_str().unwrap(), "--out", o],
        &out,
        &["-1"],
    );
    // An RGB light for a mono estimate.
    let rgb_png = dir.path().join("rgb.png");
    write_png(
        &rgb_png,
        W,
        H,
        png::ColorType::Rgb,
        png::BitDepth::Eight,
        &vec![9u8; W * H * 3],
    );
    fails(
        &[
            "render",
            s,
            "--light",
            &format!("image:{}", rgb_png.display()),
            "--out",
            o,
        ],
        &out,
        &["mono"],
    );
}

/// The Python with OpenEXR and numpy that `scripts/install-deps.sh` puts
/// in `/opt/scatterscan-python` (or `$SCATTERSCAN_PYTHON`).
fn python_with_openexr() -> Option<PathBuf> {
    let python = std::env::var_os("SCATTERSCAN_PYTHON")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from("/opt/scatterscan-python/bin/python3"));
    let works = std::process::Command::new(&python)
        .args(["-c", "import OpenEXR, numpy"])
        .output()
        .is_ok_and(|o| o.status.success());
    works.then_some(python)
}

/// `examples/python/read_estimate.py`, the documented way to read a
/// session's estimate outside scatterscan, reads what a session stores
/// through the reference OpenEXR library: the widths, the region and the
/// weights (their mean sums, computed here from the planes written).
#[test]
fn the_python_example_reads_a_stored_estimate_with_openexr_and_numpy() {
    let Some(python) = python_with_openexr() else {
        crate::skip_support::skip(
            "the Python example",
            "no Python with OpenEXR and numpy (/opt/scatterscan-python)",
        );
        return;
    };
    let root = tempfile::tempdir().unwrap();
    let mut chans = mono();
    chans[0].rho = Some(Plane::filled(W, H, 0.04));
    let dir = make_session(root.path(), "mat-python", &chans);
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("examples/python/read_estimate.py");
    let out = std::process::Command::new(python)
        .arg(script)
        .arg(&dir)
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stderr}");
    let report: Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(report["channels"], json!(["Y"]));
    assert_eq!(report["sigmas_px"]["Y"], json!(chans[0].sigmas));
    assert_eq!(
        (report["width"].as_u64(), report["height"].as_u64()),
        (Some(W as u64), Some(H as u64))
    );
    let n = (W * H) as f64;
    let albedo: f64 = (0..W * H)
        .map(|i| {
            chans[0]
                .weights
                .iter()
                .map(|w| f64::from(w.data[i]))
                .sum::<f64>()
        })
        .sum::<f64>()
        / n;
    let read = report["albedo_mean"]["Y"].as_f64().unwrap();
    assert!((read - albedo).abs() < 1e-5 * albedo, "{read} vs {albedo}");
    let rho = report["rho_mean"]["Y"].as_f64().unwrap();
    assert!((rho - 0.04).abs() < 1e-6, "{rho}");
}
