//! LinSSS `.sss` files (the authors' real-time renderer, tatsy/linsss-vulkan).
//!
//! Layout, all little-endian: four `u32` (`width`, `height`, `n_gauss`,
//! `ksize`); then for each row `y` (top row first, as scatterscan stores
//! images) and column `x`, `n_gauss x 3` `f64` weights, Gaussian-major then
//! R, G, B; then `n_gauss x 3` `f64` `β = 1/σ²` (σ in texels), Gaussian-major
//! then R, G, B. LinSSS puts file row `y` at texture row `height-1-y`
//! (bottom-up textures), so the image appears upright, and clamps weights
//! at 0 (ours are ≥ 0 already).
//!
//! Kernel convention: LinSSS blurs with the sampled Gaussian normalised by
//! the sum of its taps, the estimator's own convention (`gaussian`), so σ
//! carries over exactly (LinSSS truncates its taps at 19 texels; widths
//! beyond ~6 texels are cut short there, not here). A mono estimate is
//! written to all three channels. `ksize` is a kernel-size hint for the
//! renderer; [`default_ksize`] follows LinSSS's own blur radius.

use super::relight::ScatteringModel;
use scatterscan_types::image::Plane;
use std::io::{self, Read, Write};

#[derive(Debug, thiserror::Error)]
pub enum SssError {
    #[error("an .sss file holds 1 (mono) or 3 (RGB) channels, got {0}")]
    Channels(usize),
    #[error("channel {channel}: {what}")]
    Shape { channel: usize, what: String },
    #[error("width σ = {sigma} of channel {channel}, Gaussian {gaussian}, cannot be written as β = 1/σ²")]
    Sigma {
        channel: usize,
        gaussian: usize,
        sigma: f64,
    },
    #[error("header {field} = {value} is too large")]
    Header { field: &'static str, value: usize },
    #[error("file ends early: {0}")]
    Truncated(#[source] io::Error),
    #[error("{0} bytes follow the data")]
    Trailing(usize),
    #[error("β = {beta} (channel {channel}, Gaussian {gaussian}) is not a positive finite number")]
    Beta {
        channel: usize,
        gaussian: usize,
        beta: f64,
    },
    #[error("i/o: {0}")]
    Io(#[from] io::Error),
}

/// `2·min(19, ⌈3 σ_max⌉) + 1`: LinSSS's own blur support for the widest width.
pub fn default_ksize(channels: &[ScatteringModel]) -> u32 {
    let smax = channels
        .iter()
        .flat_map(|c| c.sigmas_px.iter().copied())
        .fold(0.0f64, f64::max);
    2 * ((3.0 * smax).ceil().clamp(0.0, 19.0) as u32) + 1
}

/// Writes 1 or 3 channels (same size, same number of Gaussians) as `.sss`.
pub fn write_sss(
    mut out: impl Write,
    channels: &[ScatteringModel],
    ksize: u32,
) -> Result<(), SssError> {
    if channels.len() != 1 && channels.len() != 3 {
        return Err(SssError::Channels(channels.len()));
    }
    let first = &channels[0];
    let (w, h, ng) = (first.width(), first.height(), first.sigmas_px.len());
    for (channel, c) in channels.iter().enumerate() {
        c.check().map_err(|e| SssError::Shape {
            channel,
            what: e.to_string(),
        })?;
        if c.width() != w || c.height() != h || c.sigmas_px.len() != ng {
            return Err(SssError::Shape {
                channel,
                what: format!(
                    "{}x{} with {} Gaussians, channel 0 is {w}x{h} with {ng}",
                    c.width(),
                    c.height(),
                    c.sigmas_px.len()
                ),
            });
        }
        for (gaussian, &sigma) in c.sigmas_px.iter().enumerate() {
            let beta = 1.0 / (sigma * sigma);
            if !(beta.is_finite() && beta > 0.0) {
                return Err(SssError::Sigma {
                    channel,
                    gaussian,
                    sigma,
                });
            }
        }
    }
    let header =
        |field, v: usize| u32::try_from(v).map_err(|_| SssError::Header { field, value: v });
    let rgb: Vec<&ScatteringModel> = (0..3).map(|c| &channels[c % channels.len()]).collect();
    let mut buf = Vec::with_capacity(16 + w * h * ng * 24 + ng * 24);
    for v in [
        header("width", w)?,
        header("height", h)?,
        header("n_gauss", ng)?,
        ksize,
    ] {
        buf.extend_from_slice(&v.to_le_bytes());
    }
    for y in 0..h {
        for x in 0..w {
            for g in 0..ng {
                for c in &rgb {
                    buf.extend_from_slice(&f64::from(c.weights[g].get(x, y)).to_le_bytes());
                }
            }
        }
    }
    for g in 0..ng {
        for c in &rgb {
            let s = c.sigmas_px[g];
            buf.extend_from_slice(&(1.0 / (s * s)).to_le_bytes());
        }
    }
    out.write_all(&buf)?;
    Ok(())
}

/// The content of an `.sss` file: three channels (R, G, B) and `ksize`.
#[derive(Clone, Debug, PartialEq)]
pub struct SssFile {
    pub channels: Vec<ScatteringModel>,
    pub ksize: u32,
}

/// Reads an `.sss` file (weights narrowed to `f32`, σ = `sqrt(1/β)`).
pub fn read_sss(mut input: impl Read) -> Result<SssFile, SssError> {
    let mut head = [0u8; 16];
    input.read_exact(&mut head).map_err(SssError::Truncated)?;
    let u = |i: usize| {
        u32::from_le_bytes([
            head[4 * i],
            head[4 * i + 1],
            head[4 * i + 2],
            head[4 * i + 3],
        ]) as usize
    };
    let (w, h, ng, ksize) = (u(0), u(1), u(2), u(3) as u32);
    let count = w
        .checked_mul(h)
        .and_then(|p| p.checked_mul(ng))
        .and_then(|p| p.checked_mul(3))
        .filter(|&c| c <= 1 << 32)
        .ok_or(SssError::Header {
            field: "width x height x n_gauss",
            value: w.saturating_mul(h).saturating_mul(ng),
        })?;
    let mut body = vec![0u8; (count + 3 * ng) * 8];
    input.read_exact(&mut body).map_err(SssError::Truncated)?;
    let mut rest = Vec::new();
    input.read_to_end(&mut rest)?;
    if !rest.is_empty() {
        return Err(SssError::Trailing(rest.len()));
    }
    let f = |i: usize| {
        let mut b = [0u8; 8];
        b.copy_from_slice(&body[8 * i..8 * i + 8]);
        f64::from_le_bytes(b)
    };
    let mut channels: Vec<ScatteringModel> = (0..3)
        .map(|_| ScatteringModel {
            sigmas_px: vec![0.0; ng],
            weights: (0..ng).map(|_| Plane::filled(w, h, 0.0f32)).collect(),
            surface: None,
        })
        .collect();
    let mut i = 0;
    for y in 0..h {
        for x in 0..w {
            for g in 0..ng {
                for c in channels.iter_mut() {
                    c.weights[g].set(x, y, f(i) as f32);
                    i += 1;
                }
            }
        }
    }
    for g in 0..ng {
        for (channel, c) in channels.iter_mut().enumerate() {
            let beta = f(i);
            i += 1;
            if !(beta.is_finite() && beta > 0.0) {
                return Err(SssError::Beta {
                    channel,
                    gaussian: g,
                    beta,
                });
            }
            c.sigmas_px[g] = (1.0 / beta).sqrt();
        }
    }
    Ok(SssFile { channels, ksize })
}
