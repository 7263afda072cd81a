//! `scatterscan render SESSION --light SPEC --out FILE.exr [--appearance
//! subsurface|total]`: the image a stored estimate predicts under an
//! incident light ([`scatterscan::estimator::relight_as`], eq. 8 on the ROI, no
//! light or material outside it): the subsurface light (the default, what
//! the estimate is for), or the total appearance, the subsurface light plus
//! the surface reflection `ρ ⊙ E`. The total appearance needs the surface
//! reflectance `ρ`, which only an estimate fitted with `input = "total"`
//! holds (`results/weights.exr` channels `rho.<C>`); asked of any other
//! estimate (separated input, or a session estimated before `ρ` was
//! fitted), render fails naming the session and writes nothing.
//!
//! `SESSION` is a session directory holding an estimate (`results/` of a
//! material session, of a replayed one, or of a re-estimate). Lights, in
//! ROI pixel coordinates (origin at the top-left pixel, x to the right, y
//! down; the centre is `(width/2, height/2)`, integer division), value 1
//! where lit and 0 elsewhere:
//!
//! - `uniform`: every pixel of the ROI;
//! - `line`, `line:x=X`, `line:y=Y`: a one-pixel line, vertical at column X
//!   or horizontal at row Y (default: the vertical line through the centre);
//! - `disc`, `disc:r=R,cx=X,cy=Y` (any subset): the pixels whose centre
//!   lies within R of (X, Y) (defaults: R = min(width, height)/8, at least
//!   1, integer division; the centre);
//! - `point`, `point:x=X,y=Y` (either or both): one pixel (default: the
//!   centre);
//! - `image:PATH`: an ROI-sized `.exr` (channel `Y`, or `R`, `G`, `B`, or a
//!   single channel of any name) or `.png` (grey or RGB, 8 or 16 bit, alpha
//!   ignored; samples taken as linear intensities `v / max`, as the rig's
//!   projector shows them, with no sRGB decoding). A one-channel light lights
//!   every colour channel; an RGB light needs an RGB estimate. Values must
//!   be finite and ≥ 0. They are irradiance in the units the estimate was
//!   fitted with ([`process::load_input`]): the reference plate's HDR
//!   radiance divided by the plate albedo (DN per second at unit gain for a
//!   captured session). 1 is unit irradiance, not the projector's white:
//!   `uniform` relights to the total albedo `Σ_h W_h`; for the projector's
//!   full white scale the image by the plate's full-white irradiance (an
//!   estimation pattern's irradiance where it peaks, S = 1).
//!
//! The relit image is in the units of the material's light the estimate
//! was fitted to (light × albedo; `ρ` is an albedo too).
//!
//! Writes `FILE.exr` (one FLOAT channel per colour channel of the estimate,
//! `Y` or `R`, `G`, `B`) and the preview `FILE.png` beside it: each value
//! divided by the 99.5th percentile of all values of the image (all
//! channels; the maximum if that is 0), clipped to [0, 1], sRGB-encoded
//! (IEC 61966-2-1), 8 bit, grey or RGB. Both files are encoded before either
//! is written, and each is written atomically (temp, fsync, rename), so a
//! failure leaves no partial file. The last output line is one JSON object:
//! `out`, `preview`, `preview_white` (the value shown as white), `channels`,
//! `width`, `height`, `light`, `appearance` (`subsurface` or `total`),
//! `session`.

use crate::cli::exit::{Exit, ExitContext};
use anyhow::{bail, Context};
use scatterscan::engine::process::{self, StoredEstimate};
use scatterscan::estimator::Appearance;
use scatterscan::image::Plane;
use scatterscan::light::{self, Light};
use scatterscan::preview;
use scatterscan::session::atomic::write_atomic;
use scatterscan::session::exr_io::{encode_planes, PlaneCompression};
use scatterscan::session::{read_planes_file, Session};
use serde_json::json;
use std::fs::File;
use std::io::BufReader;
use std::path::{Path, PathBuf};

#[derive(clap::Args, Debug)]
pub struct Args {
    /// Session directory holding an estimate (material, replayed or re-estimated).
    pub session: PathBuf,
    /// uniform | line[:x=X|y=Y] | disc[:r=R,cx=X,cy=Y] | point[:x=X,y=Y] |
    /// image:PATH (ROI pixel coordinates; default: the ROI's centre). Lit
    /// pixels are 1; an image's values are irradiance in the estimate's
    /// units: the reference plate's HDR radiance / plate albedo (DN/s at
    /// unit gain for a captured session), so 1 is unit irradiance, not the
    /// projector's white. The output is in the units of the material
    /// images the estimate was fitted to (see docs/estimator.md).
    #[arg(long, default_value = "uniform")]
    pub light: String,
    /// Output EXR; the PNG preview goes beside it with the extension `.png`.
    #[arg(long)]
    pub out: PathBuf,
    /// What to predict: the subsurface light (eq. 8), or the total
    /// appearance, subsurface plus the surface reflection ρ ⊙ E. total needs
    /// an estimate fitted with input = "total" (it stores ρ as
    /// results/weights.exr channels rho.<C>); on any other it is an error.
    #[arg(long, value_enum, default_value_t = AppearanceArg::Subsurface)]
    pub appearance: AppearanceArg,
}

/// `--appearance`.
#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
pub enum AppearanceArg {
    /// Light that entered the material and left it elsewhere (eq. 8): what
    /// the estimate is for.
    Subsurface,
    /// Subsurface light plus the surface reflection ρ ⊙ E: what a camera
    /// sees (needs ρ, fitted with input = "total").
    Total,
}

impl From<AppearanceArg> for Appearance {
    fn from(a: AppearanceArg) -> Appearance {
        match a {
            AppearanceArg::Subsurface => Appearance::Subsurface,
            AppearanceArg::Total => Appearance::Total,
        }
    }
}

/// A light image's planes: `Y`, `R, G, B`, or its only channel.
fn exr_light(path: &Path) -> anyhow::Result<Vec<Plane<f32>>> {
    let mut planes = read_planes_file(path)?;
    if let Some(y) = planes.take("Y") {
        return Ok(vec![y]);
    }
    if ["R", "G", "B"].iter().all(|c| planes.get(c).is_some()) {
        return Ok(["R", "G", "B"]
            .iter()
            .filter_map(|c| planes.take(c))
            .collect());
    }
    if planes.channels.len() == 1 {
        return Ok(planes.channels.into_iter().map(|(_, p)| p).collect());
    }
    let names: Vec<&str> = planes.names().collect();
    bail!(
        "light image {} has channels {names:?}; a light has Y, or R, G, B, or a single channel",
        path.display()
    )
}

/// A PNG light image as linear intensities `v / max` (grey: one plane, RGB:
/// three; alpha ignored).
fn png_light(path: &Path) -> anyhow::Result<Vec<Plane<f32>>> {
    let file =
        File::open(path).with_context(|| format!("opening light image {}", path.display()))?;
    let mut decoder = png::Decoder::new(BufReader::new(file));
    decoder.set_transformations(png::Transformations::EXPAND);
    let decode = || format!("decoding light image {} as PNG", path.display());
    let mut reader = decoder.read_info().with_context(decode)?;
    let mut buf = vec![0u8; reader.output_buffer_size()];
    let frame = reader.next_frame(&mut buf).with_context(decode)?;
    let (w, h) = (frame.width as usize, frame.height as usize);
    let colours = match frame.color_type {
        png::ColorType::Grayscale | png::ColorType::GrayscaleAlpha => 1,
        png::ColorType::Rgb | png::ColorType::Rgba => 3,
        png::ColorType::Indexed => bail!(
            "light image {}: an indexed PNG was not expanded",
            path.display()
        ),
    };
    let samples = frame.color_type.samples();
    let sample: Box<dyn Fn(usize) -> f32> = match frame.bit_depth {
        png::BitDepth::Sixteen => {
            Box::new(|i| f32::from(u16::from_be_bytes([buf[2 * i], buf[2 * i + 1]])) / 65535.0)
        }
        png::BitDepth::Eight => Box::new(|i| f32::from(buf[i]) / 255.0),
        other => bail!(
            "light image {}: {other:?} samples after expansion (8 or 16 bit expected)",
            path.display()
        ),
    };
    let row = frame.line_size
        / if frame.bit_depth == png::BitDepth::Sixteen {
            2
        } else {
            1
        };
    Ok((0..colours)
        .map(|c| Plane::from_fn(w, h, |x, y| sample(y * row + x * samples + c)))
        .collect())
}

/// The planes of the light image at `path` (`.exr` or `.png`), as stored;
/// [`light::check_image`] checks them against the ROI.
fn read_light_image(path: &Path) -> anyhow::Result<Vec<Plane<f32>>> {
    let ext = path
        .extension()
        .and_then(|e| e.to_str())
        .map(str::to_ascii_lowercase);
    match ext.as_deref() {
        Some("exr") => exr_light(path),
        Some("png") => png_light(path),
        _ => bail!(
            "light image {}: give an .exr or a .png file",
            path.display()
        ),
    }
}

/// The light `spec` on a `width x height` ROI: rasterised, or read from
/// its image file and checked.
fn light_planes(light: &Light, width: usize, height: usize) -> anyhow::Result<Vec<Plane<f32>>> {
    Ok(match light {
        Light::Image(path) => light::check_image(path, read_light_image(path)?, width, height)?,
        other => other.planes(width, height)?,
    })
}

/// The estimate stored in the session at `dir`, with context naming it.
pub fn stored_estimate(dir: &Path) -> anyhow::Result<StoredEstimate> {
    let session = Session::open(dir)
        .with_context(|| format!("opening session {}", dir.display()))
        .exit_with(Exit::Usage)?;
    process::read_estimate(&session)
        .with_context(|| format!("reading the estimate stored in {}", dir.display()))
        .exit_with(Exit::Usage)
}

/// `--appearance total` needs the surface reflectance `ρ` of every colour
/// channel; an estimate without it (separated input, or stored before `ρ`
/// was fitted) is refused rather than rendered as its subsurface image.
fn check_surface(dir: &Path, estimate: &StoredEstimate) -> anyhow::Result<()> {
    let missing: Vec<String> = estimate
        .channels
        .iter()
        .zip(&estimate.models)
        .filter(|(_, m)| m.surface.is_none())
        .map(|(c, _)| format!("{}{c}", process::SURFACE_PREFIX))
        .collect();
    if !missing.is_empty() {
        bail!(
            "--appearance total: session {} has no surface reflectance ρ ({} lacks {}): \
             no surface reflectance was fitted, as for an estimate of separated images or one \
             stored before ρ existed. Estimate with input = \"total\" to render the total \
             appearance, or render --appearance subsurface",
            dir.display(),
            process::WEIGHTS_FILE,
            missing.join(", ")
        );
    }
    Ok(())
}

pub fn run(args: Args) -> anyhow::Result<()> {
    let light: Light = args
        .light
        .parse()
        .map_err(|why| anyhow::anyhow!("--light {:?}: {why}", args.light))?;
    if args.out.extension().and_then(|e| e.to_str()) != Some("exr") {
        bail!(
            "--out {}: the output must be an .exr file (the preview goes beside it as .png)",
            args.out.display()
        );
    }
    let preview = args.out.with_extension("png");
    let estimate = stored_estimate(&args.session)?;
    let appearance = Appearance::from(args.appearance);
    if appearance == Appearance::Total {
        check_surface(&args.session, &estimate)?;
    }
    let (w, h) = (estimate.models[0].width(), estimate.models[0].height());
    let lights = light_planes(&light, w, h).with_context(|| format!("--light {:?}", args.light))?;
    if lights.len() == 3 && estimate.channels.len() == 1 {
        bail!(
            "--light {:?}: the light image has R, G, B but the estimate is mono (Y); give a one-channel image",
            args.light
        );
    }
    let images = estimate
        .relight(&lights, appearance)
        .with_context(|| format!("--light {:?}", args.light))?;
    let named: Vec<(&str, &Plane<f32>)> = estimate
        .channels
        .iter()
        .map(String::as_str)
        .zip(&images)
        .collect();
    let exr = encode_planes(&args.out, &named, PlaneCompression::default())?;
    let white = preview::white_point(&images);
    let png = preview::png(&images, white)
        .with_context(|| format!("encoding the preview {}", preview.display()))?;
    write_atomic(&args.out, &exr)?;
    write_atomic(&preview, &png)?;
    println!(
        "{}",
        json!({
            "out": args.out,
            "preview": preview,
            "preview_white": white,
            "channels": estimate.channels,
            "width": w,
            "height": h,
            "light": args.light,
            "appearance": appearance,
            "session": args.session,
        })
    );
    Ok(())
}
