//! `scatterscan patterns --out DIR`: every projector pattern as an 8-bit
//! grey PNG named by its id, plus `index.json` (layout in docs/patterns.md).

use anyhow::{bail, Context};
use scatterscan::image::Rect;
use scatterscan::patterns::{self, PatternId, PatternKind, SEPARATION_CYCLES};
use serde::Serialize;
use std::fs;
use std::io::BufWriter;
use std::path::{Path, PathBuf};

#[derive(clap::Args, Debug)]
pub struct Args {
    /// Directory to write into (created if missing).
    #[arg(long)]
    pub out: PathBuf,
    /// Projector raster width in pixels.
    #[arg(long, default_value_t = 1280)]
    pub width: usize,
    /// Projector raster height in pixels.
    #[arg(long, default_value_t = 800)]
    pub height: usize,
    /// Pattern region X,Y,W,H in projector pixels; default: the largest
    /// centred square whose side is a multiple of 256 (1280x800: 256,16,768,768).
    #[arg(long, value_parser = parse_region)]
    pub region: Option<Rect>,
}

fn parse_region(s: &str) -> Result<Rect, String> {
    let parts: Vec<&str> = s.split(',').map(str::trim).collect();
    let [x, y, w, h] = parts[..] else {
        return Err(format!("expected X,Y,W,H (four integers), got {s:?}"));
    };
    let num = |name: &str, v: &str| {
        v.parse::<usize>()
            .map_err(|_| format!("region {name} {v:?} is not a non-negative integer"))
    };
    Ok(Rect::new(
        num("X", x)?,
        num("Y", y)?,
        num("W", w)?,
        num("H", h)?,
    ))
}

#[derive(Serialize)]
struct Index {
    format: &'static str,
    version: u32,
    raster: Raster,
    region: Rect,
    quantization: &'static str,
    separation_cycles: u32,
    patterns: Vec<Entry>,
}

#[derive(Serialize)]
struct Raster {
    width: usize,
    height: usize,
}

#[derive(Serialize)]
struct Entry {
    id: PatternId,
    file: String,
    kind: PatternKind,
    axis: Option<patterns::Axis>,
    cycles: Option<u32>,
    phase_deg: Option<u32>,
    separation_axis: Option<patterns::Axis>,
    shift_deg: Option<u32>,
}

pub fn run(args: Args) -> anyhow::Result<()> {
    let region = args
        .region
        .unwrap_or_else(|| patterns::default_region(args.width, args.height));
    if !region.fits_in(args.width, args.height) {
        bail!(
            "--region {},{},{},{} does not fit in the {}x{} raster (or is empty)",
            region.x,
            region.y,
            region.width,
            region.height,
            args.width,
            args.height
        );
    }
    let _span = tracing::info_span!("patterns", out = %args.out.display(), ?region).entered();
    fs::create_dir_all(&args.out)
        .with_context(|| format!("creating output directory {}", args.out.display()))?;

    let mut entries = Vec::new();
    for id in patterns::all_patterns() {
        let file = format!("{id}.png");
        let image = patterns::render(&id, args.width, args.height, region)?;
        let path = args.out.join(&file);
        write_png(&path, args.width, args.height, &image.data)
            .with_context(|| format!("writing pattern {id} to {}", path.display()))?;
        let estimation = id.estimation();
        let separation = id.separation();
        entries.push(Entry {
            id,
            file,
            kind: id.kind(),
            axis: estimation.map(|e| e.axis),
            cycles: estimation.map(|e| e.cycles),
            phase_deg: estimation.map(|e| e.phase_deg),
            separation_axis: separation.map(|s| s.axis),
            shift_deg: separation.map(|s| s.shift_deg),
        });
    }
    tracing::info!(count = entries.len(), "patterns written");

    let index = Index {
        format: "scatterscan-patterns",
        version: 1,
        raster: Raster {
            width: args.width,
            height: args.height,
        },
        region,
        quantization: "round(255*v)",
        separation_cycles: SEPARATION_CYCLES,
        patterns: entries,
    };
    let path = args.out.join("index.json");
    let json = serde_json::to_string_pretty(&index)?;
    fs::write(&path, json + "\n").with_context(|| format!("writing {}", path.display()))?;
    println!(
        "wrote {} patterns and index.json to {}",
        index.patterns.len(),
        args.out.display()
    );
    Ok(())
}

fn write_png(path: &Path, width: usize, height: usize, data: &[u8]) -> anyhow::Result<()> {
    let file = fs::File::create(path)?;
    let mut encoder =
        png::Encoder::new(BufWriter::new(file), width.try_into()?, height.try_into()?);
    encoder.set_color(png::ColorType::Grayscale);
    encoder.set_depth(png::BitDepth::Eight);
    let mut writer = encoder.write_header()?;
    writer.write_image_data(data)?;
    writer.finish()?;
    Ok(())
}
