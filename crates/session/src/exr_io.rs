//! OpenEXR coding for session images: raw frames as one lossless `U32`
//! channel (EXR has no 16-bit integer type), and named `F32` planes for HDR,
//! separated and estimator images. Single-part scan-line files with standard
//! channel names only, so any EXR reader opens them; nothing scatterscan needs
//! lives in custom attributes.
//!
//! Decoding reads the header first and checks size and channel types before
//! touching the pixel data, so a hostile or corrupt header cannot make us
//! allocate a huge image; the exr decoder runs under `catch_unwind` so a
//! decoder bug on a malformed file is an error, never a crash.

use super::atomic::write_atomic_with;
use super::error::{Result, SessionError};
use exr::image::{AnyChannel, AnyChannels, Encoding, FlatSamples, Image, Layer};
use exr::meta::attribute::SampleType;
use exr::meta::header::Header;
use exr::meta::header::LayerAttributes;
use exr::prelude::{
    Blocks, Compression, LineOrder, ReadChannels, ReadLayers, SmallVec, WritableImage,
};
use scatterscan_types::image::Plane;
use std::io::{Cursor, Write};
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::path::Path;

/// First four bytes of every OpenEXR file (0x762f3101 little-endian).
pub const EXR_MAGIC: [u8; 4] = [0x76, 0x2f, 0x31, 0x01];

/// The one channel of a raw frame.
pub const RAW_CHANNEL: &str = "Y";

/// Largest width or height accepted when no size is expected (32768 covers
/// every machine-vision sensor and renderer output we know of).
const MAX_SIDE: usize = 1 << 15;

/// Longest channel name: the EXR limit without the "long names" flag, which
/// some older readers do not support.
const MAX_CHANNEL_NAME: usize = 31;

/// Images at least this many pixels are compressed on several threads: the
/// exr crate builds a thread pool per file, which costs a few ms and only
/// pays off on large images (measured by `examples/session_write_bench`).
const PARALLEL_FROM_PIXELS: usize = 1 << 20;

/// How raw frames are compressed. All are lossless and standard; a reader
/// needs no setting. See `docs/session-format.md` for measured costs.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum RawCompression {
    /// ZIP below [`PIZ_FROM_PIXELS`], PIZ from there: whichever encoded
    /// faster at that size on noisy 12-bit data.
    #[default]
    Auto,
    /// ZIP in blocks of 16 rows: ~55% of the uncompressed size; ~9 ms at
    /// 256x256 but ~100 ms at 1024x1024 on one core.
    Zip,
    /// Wavelet + Huffman: ~33% of the uncompressed size; ~20-40 ms at
    /// 256x256, ~50 ms at 1024x1024.
    Piz,
    /// Stored as is: twice the bytes of the samples (U32); ~0.1 ms at
    /// 256x256.
    None,
}

/// Frame size from which [`RawCompression::Auto`] picks PIZ over ZIP (the
/// measured crossover lies between 512x512 and 768x768).
pub const PIZ_FROM_PIXELS: usize = 640 * 640;

/// A setting from the name the config file takes, for command lines: the
/// same names, and the same message naming the allowed ones.
fn from_config_name<T: serde::de::DeserializeOwned>(name: &str) -> std::result::Result<T, String> {
    use serde::de::{value, IntoDeserializer};
    let name: value::StrDeserializer<value::Error> = name.into_deserializer();
    T::deserialize(name).map_err(|e| e.to_string())
}

/// `"auto"`, `"zip"`, `"piz"` or `"none"`, as in the config file.
impl std::str::FromStr for RawCompression {
    type Err = String;
    fn from_str(name: &str) -> std::result::Result<Self, String> {
        from_config_name(name)
    }
}

impl RawCompression {
    fn exr(self, pixels: usize) -> Compression {
        match self {
            RawCompression::Auto if pixels >= PIZ_FROM_PIXELS => Compression::PIZ,
            RawCompression::Auto | RawCompression::Zip => Compression::ZIP16,
            RawCompression::Piz => Compression::PIZ,
            RawCompression::None => Compression::Uncompressed,
        }
    }
}

/// How f32 planes are compressed: a capture's HDR radiance and separated
/// images take the setting, results and standalone files the default.
/// Both are lossless (PXR24 would round to 24 bits, B44 is f16 only) and
/// any EXR reader opens them.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum PlaneCompression {
    /// ZIP in blocks of 16 rows: about half the bytes of noisy radiance,
    /// for ~33 ms a 336x336 image on one core (docs/performance.md).
    #[default]
    Zip,
    /// Stored as is: twice the bytes, ~2 ms; where encoding would hold up
    /// the processing of large frames, or the disk is no constraint.
    None,
}

/// `"zip"` or `"none"`, as in the config file.
impl std::str::FromStr for PlaneCompression {
    type Err = String;
    fn from_str(name: &str) -> std::result::Result<Self, String> {
        from_config_name(name)
    }
}

impl PlaneCompression {
    fn exr(self) -> Compression {
        match self {
            PlaneCompression::Zip => Compression::ZIP16,
            PlaneCompression::None => Compression::Uncompressed,
        }
    }
}

/// Named f32 planes of one image, all the same size, sorted by channel name
/// (the order EXR stores them in).
#[derive(Clone, Debug, PartialEq)]
pub struct Planes {
    pub width: usize,
    pub height: usize,
    pub channels: Vec<(String, Plane<f32>)>,
}

impl Planes {
    pub fn get(&self, name: &str) -> Option<&Plane<f32>> {
        self.channels
            .iter()
            .find(|(n, _)| n == name)
            .map(|(_, p)| p)
    }

    /// Moves the plane `name` out, if present.
    pub fn take(&mut self, name: &str) -> Option<Plane<f32>> {
        let i = self.channels.iter().position(|(n, _)| n == name)?;
        Some(self.channels.remove(i).1)
    }

    pub fn names(&self) -> impl Iterator<Item = &str> {
        self.channels.iter().map(|(n, _)| n.as_str())
    }
}

fn encoding(compression: Compression) -> Encoding {
    Encoding {
        compression,
        blocks: Blocks::ScanLines,
        // Row 0 is the top row, first in the file.
        line_order: LineOrder::Increasing,
    }
}

fn encode(
    channels: Vec<AnyChannel<FlatSamples>>,
    w: usize,
    h: usize,
    c: Compression,
) -> Result<Vec<u8>, exr::error::Error> {
    let layer = Layer::new(
        (w, h),
        LayerAttributes::default(),
        encoding(c),
        AnyChannels::sort(SmallVec::from_vec(channels)),
    );
    let image = Image::from_layer(layer);
    let mut bytes = Cursor::new(Vec::new());
    if w * h >= PARALLEL_FROM_PIXELS {
        image.write().to_buffered(&mut bytes)?;
    } else {
        image.write().non_parallel().to_buffered(&mut bytes)?;
    }
    Ok(bytes.into_inner())
}

/// Encodes a raw frame (row-major `u16` samples) as EXR bytes.
pub fn encode_raw(
    path: &Path,
    width: usize,
    height: usize,
    pixels: &[u16],
    compression: RawCompression,
) -> Result<Vec<u8>> {
    check_size_field(path, width, height, pixels.len())?;
    let samples: Vec<u32> = pixels.iter().map(|&v| u32::from(v)).collect();
    let channel = AnyChannel::new(RAW_CHANNEL, FlatSamples::U32(samples));
    encode(
        vec![channel],
        width,
        height,
        compression.exr(width * height),
    )
    .map_err(|e| exr_error(path, e))
}

/// Writes a raw frame atomically to `path` ([`RawCompression::Auto`]).
pub fn write_raw_file(path: &Path, width: usize, height: usize, pixels: &[u16]) -> Result<()> {
    let bytes = encode_raw(path, width, height, pixels, RawCompression::Auto)?;
    write_atomic_with(path, |f| f.write_all(&bytes))
}

fn check_size_field(path: &Path, width: usize, height: usize, len: usize) -> Result<()> {
    if width == 0 || height == 0 || width > MAX_SIDE || height > MAX_SIDE {
        return Err(SessionError::Invalid {
            session: path.display().to_string(),
            problem: format!("image size {width}x{height} is outside 1..={MAX_SIDE}"),
        });
    }
    if width * height != len {
        return Err(SessionError::Invalid {
            session: path.display().to_string(),
            problem: format!("{width}x{height} image has {len} samples"),
        });
    }
    Ok(())
}

/// Checks that a channel name is acceptable: 1 to 31 bytes of
/// `A-Z a-z 0-9 . _ -`, not starting or ending with `.`.
pub fn validate_channel_name(name: &str) -> Result<()> {
    let ok = !name.is_empty()
        && name.len() <= MAX_CHANNEL_NAME
        && !name.starts_with('.')
        && !name.ends_with('.')
        && !name.contains("..")
        && name
            .bytes()
            .all(|b| b.is_ascii_alphanumeric() || matches!(b, b'.' | b'_' | b'-'));
    if ok {
        Ok(())
    } else {
        Err(SessionError::UnsafeName {
            name: name.to_string(),
            what: "EXR channel name",
            why: "use 1-31 bytes of A-Z a-z 0-9 . _ -, with '.' only between layer and channel \
                  (e.g. `global.Y`)",
        })
    }
}

/// Encodes named f32 planes as EXR bytes. All planes must have the same size.
pub fn encode_planes(
    path: &Path,
    planes: &[(&str, &Plane<f32>)],
    compression: PlaneCompression,
) -> Result<Vec<u8>> {
    let Some((_, first)) = planes.first() else {
        return Err(SessionError::Invalid {
            session: path.display().to_string(),
            problem: "no planes to write".into(),
        });
    };
    let (w, h) = (first.width, first.height);
    let mut channels = Vec::with_capacity(planes.len());
    for (i, (name, plane)) in planes.iter().enumerate() {
        validate_channel_name(name)?;
        if planes[..i].iter().any(|(n, _)| n == name) {
            return Err(SessionError::Channel {
                path: path.to_path_buf(),
                channel: name.to_string(),
                problem: "given twice".into(),
            });
        }
        if plane.width != w || plane.height != h {
            return Err(SessionError::Channel {
                path: path.to_path_buf(),
                channel: name.to_string(),
                problem: format!(
                    "is {}x{} but the first plane is {w}x{h}",
                    plane.width, plane.height
                ),
            });
        }
        check_size_field(path, w, h, plane.data.len())?;
        channels.push(AnyChannel::new(*name, FlatSamples::F32(plane.data.clone())));
    }
    encode(channels, w, h, compression.exr()).map_err(|e| exr_error(path, e))
}

/// Writes named f32 planes atomically to `path` (a standalone file; inside a
/// session use `SessionWriter::write_planes`).
pub fn write_planes_file(path: &Path, planes: &[(&str, &Plane<f32>)]) -> Result<()> {
    let bytes = encode_planes(path, planes, PlaneCompression::default())?;
    write_atomic_with(path, |f| f.write_all(&bytes))
}

fn exr_error(path: &Path, e: exr::error::Error) -> SessionError {
    SessionError::Exr {
        path: path.to_path_buf(),
        message: e.to_string(),
    }
}

fn read_bytes(path: &Path, what: &str) -> Result<Vec<u8>> {
    std::fs::read(path).map_err(|e| {
        if e.kind() == std::io::ErrorKind::NotFound {
            SessionError::Missing {
                path: path.to_path_buf(),
                what: what.to_string(),
            }
        } else {
            SessionError::io(path, "read", e)
        }
    })
}

/// Reads and checks the header: the magic number, a single part, a flat
/// scan-line or tiled image whose size is sane (and equal to `expect` when
/// given).
fn read_header(path: &Path, bytes: &[u8], expect: Option<(usize, usize, &str)>) -> Result<Header> {
    if bytes.len() < 4 || bytes[..4] != EXR_MAGIC {
        return Err(SessionError::Exr {
            path: path.to_path_buf(),
            message: "does not start with the OpenEXR magic number 76 2f 31 01".into(),
        });
    }
    let meta = guarded(path, || {
        exr::meta::MetaData::read_from_buffered(Cursor::new(bytes), false)
    })?;
    if meta.headers.len() != 1 {
        return Err(SessionError::Exr {
            path: path.to_path_buf(),
            message: format!("has {} parts; one is expected", meta.headers.len()),
        });
    }
    let header = meta
        .headers
        .into_iter()
        .next()
        .ok_or_else(|| SessionError::Exr {
            path: path.to_path_buf(),
            message: "has no header".into(),
        })?;
    if header.deep {
        return Err(SessionError::Exr {
            path: path.to_path_buf(),
            message: "holds deep data; flat images are expected".into(),
        });
    }
    let (w, h) = (header.layer_size.0, header.layer_size.1);
    if let Some((ew, eh, from)) = expect {
        if (w, h) != (ew, eh) {
            return Err(SessionError::SizeMismatch {
                path: path.to_path_buf(),
                got_width: w,
                got_height: h,
                want: format!("{ew}x{eh}"),
                expected_from: from.to_string(),
            });
        }
    }
    if w == 0 || h == 0 || w > MAX_SIDE || h > MAX_SIDE {
        return Err(SessionError::Exr {
            path: path.to_path_buf(),
            message: format!("image size {w}x{h} is outside 1..={MAX_SIDE}"),
        });
    }
    for ch in header.channels.list.iter() {
        if ch.sampling.0 != 1 || ch.sampling.1 != 1 {
            return Err(SessionError::Channel {
                path: path.to_path_buf(),
                channel: ch.name.to_string(),
                problem: "is subsampled; full-resolution channels are expected".into(),
            });
        }
    }
    Ok(header)
}

/// Runs an exr decoding step, turning both its errors and any panic inside
/// it into an error naming `path`.
fn guarded<T>(path: &Path, f: impl FnOnce() -> exr::error::Result<T>) -> Result<T> {
    match catch_unwind(AssertUnwindSafe(f)) {
        Ok(Ok(v)) => Ok(v),
        Ok(Err(e)) => Err(exr_error(path, e)),
        Err(_) => Err(SessionError::Exr {
            path: path.to_path_buf(),
            message: "the decoder failed on malformed data".into(),
        }),
    }
}

fn decode_all(path: &Path, bytes: &[u8]) -> Result<(usize, usize, Vec<AnyChannel<FlatSamples>>)> {
    let image = guarded(path, || {
        let read = exr::prelude::read()
            .no_deep_data()
            .largest_resolution_level()
            .all_channels()
            .first_valid_layer()
            .all_attributes();
        // Called from a parallel loop over files (an estimate's images),
        // the file is decoded in this thread: the loop already keeps the
        // cores busy, and `exr` would build a thread pool for every file
        // (15 % of the demo's 112 images' load, docs/performance.md).
        if rayon::current_thread_index().is_some() {
            read.non_parallel().from_buffered(Cursor::new(bytes))
        } else {
            read.from_buffered(Cursor::new(bytes))
        }
    })?;
    let layer = image.layer_data;
    let (w, h) = (layer.size.0, layer.size.1);
    let channels = layer.channel_data.list.into_vec();
    for ch in &channels {
        if ch.sample_data.len() != w * h {
            return Err(SessionError::Channel {
                path: path.to_path_buf(),
                channel: ch.name.to_string(),
                problem: format!("has {} samples for a {w}x{h} image", ch.sample_data.len()),
            });
        }
    }
    Ok((w, h, channels))
}

/// Decodes raw-frame EXR bytes: exactly one `U32` channel named `Y`, of size
/// `expect` (from `expected_from`), every sample at most `max_value`.
pub fn decode_raw(
    path: &Path,
    bytes: &[u8],
    expect: (usize, usize),
    expected_from: &str,
    max_value: u16,
) -> Result<Vec<u16>> {
    let header = read_header(path, bytes, Some((expect.0, expect.1, expected_from)))?;
    let list = &header.channels.list;
    if list.len() != 1 || list[0].name.to_string() != RAW_CHANNEL {
        let names: Vec<String> = list.iter().map(|c| c.name.to_string()).collect();
        return Err(SessionError::Exr {
            path: path.to_path_buf(),
            message: format!(
                "a raw frame has exactly one channel `{RAW_CHANNEL}`; this file has {names:?}"
            ),
        });
    }
    if list[0].sample_type != SampleType::U32 {
        return Err(SessionError::Channel {
            path: path.to_path_buf(),
            channel: RAW_CHANNEL.into(),
            problem: format!(
                "raw samples must be 32-bit unsigned integers (UINT), not {:?}",
                list[0].sample_type
            ),
        });
    }
    let (_, _, mut channels) = decode_all(path, bytes)?;
    let Some(channel) = channels.pop() else {
        return Err(SessionError::Exr {
            path: path.to_path_buf(),
            message: "no channel decoded".into(),
        });
    };
    let FlatSamples::U32(samples) = channel.sample_data else {
        return Err(SessionError::Channel {
            path: path.to_path_buf(),
            channel: RAW_CHANNEL.into(),
            problem: "decoded as a float channel".into(),
        });
    };
    let mut pixels = Vec::with_capacity(samples.len());
    for (i, &v) in samples.iter().enumerate() {
        if v > u32::from(max_value) {
            return Err(SessionError::Channel {
                path: path.to_path_buf(),
                channel: RAW_CHANNEL.into(),
                problem: format!(
                    "sample {v} at x={}, y={} exceeds the pixel format's maximum {max_value}",
                    i % expect.0,
                    i / expect.0
                ),
            });
        }
        pixels.push(v as u16);
    }
    Ok(pixels)
}

/// Reads a raw frame file; see [`decode_raw`].
pub fn read_raw_file(
    path: &Path,
    expect: (usize, usize),
    expected_from: &str,
    max_value: u16,
) -> Result<Vec<u16>> {
    let bytes = read_bytes(path, "raw frame image")?;
    decode_raw(path, &bytes, expect, expected_from, max_value)
}

/// Decodes named planes: every channel must be `F32` (a `HALF` channel is
/// widened, a `UINT` channel refused, since these are measurements). When
/// `expect` is given the image must have that size.
pub fn decode_planes(
    path: &Path,
    bytes: &[u8],
    expect: Option<(usize, usize, &str)>,
) -> Result<Planes> {
    let header = read_header(path, bytes, expect)?;
    for ch in header.channels.list.iter() {
        if ch.sample_type == SampleType::U32 {
            return Err(SessionError::Channel {
                path: path.to_path_buf(),
                channel: ch.name.to_string(),
                problem: "is an integer channel; float (FLOAT or HALF) is expected".into(),
            });
        }
    }
    let (w, h, decoded) = decode_all(path, bytes)?;
    let mut channels = Vec::with_capacity(decoded.len());
    for ch in decoded {
        let data = match ch.sample_data {
            FlatSamples::F32(v) => v,
            FlatSamples::F16(v) => v.into_iter().map(f32::from).collect(),
            FlatSamples::U32(_) => {
                return Err(SessionError::Channel {
                    path: path.to_path_buf(),
                    channel: ch.name.to_string(),
                    problem: "decoded as an integer channel".into(),
                })
            }
        };
        channels.push((
            ch.name.to_string(),
            Plane {
                width: w,
                height: h,
                data,
            },
        ));
    }
    Ok(Planes {
        width: w,
        height: h,
        channels,
    })
}

/// Reads named planes from a standalone file; see [`decode_planes`].
pub fn read_planes_file(path: &Path) -> Result<Planes> {
    let bytes = read_bytes(path, "EXR image")?;
    decode_planes(path, &bytes, None)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn p() -> &'static Path {
        Path::new("test.exr")
    }

    fn encode_raw_zip(path: &Path, w: usize, h: usize, px: &[u16]) -> Result<Vec<u8>> {
        encode_raw(path, w, h, px, RawCompression::Zip)
    }

    #[test]
    fn both_raw_compressions_round_trip() {
        let (w, h) = (64, 33);
        let px: Vec<u16> = (0..w * h).map(|i| (i * 31 % 4096) as u16).collect();
        for c in [
            RawCompression::Auto,
            RawCompression::Zip,
            RawCompression::Piz,
            RawCompression::None,
        ] {
            let bytes = encode_raw(p(), w, h, &px, c).unwrap();
            assert_eq!(
                decode_raw(p(), &bytes, (w, h), "test", 4095).unwrap(),
                px,
                "{c:?}"
            );
        }
    }

    #[test]
    fn raw_compressions_parse_by_their_config_names() {
        for (name, want) in [
            ("auto", RawCompression::Auto),
            ("zip", RawCompression::Zip),
            ("piz", RawCompression::Piz),
            ("none", RawCompression::None),
        ] {
            assert_eq!(name.parse::<RawCompression>(), Ok(want), "{name}");
        }
        let e = "ZIP16".parse::<RawCompression>().unwrap_err();
        assert!(e.contains("ZIP16") && e.contains("`piz`"), "{e}");
    }

    #[test]
    fn raw_roundtrip_full_range() {
        let (w, h) = (37, 23);
        let pixels: Vec<u16> = (0..w * h).map(|i| (i * 7919 % 65536) as u16).collect();
        let bytes = encode_raw_zip(p(), w, h, &pixels).unwrap();
        assert_eq!(bytes[..4], EXR_MAGIC);
        assert_eq!(
            decode_raw(p(), &bytes, (w, h), "test", u16::MAX).unwrap(),
            pixels
        );
    }

    #[test]
    fn raw_sample_over_bit_depth_is_refused() {
        let bytes = encode_raw_zip(p(), 2, 1, &[4095, 4096]).unwrap();
        let err = decode_raw(p(), &bytes, (2, 1), "test", 4095).unwrap_err();
        assert!(err.to_string().contains("x=1, y=0"), "{err}");
    }

    #[test]
    fn raw_size_mismatch_names_both_sizes() {
        let bytes = encode_raw_zip(p(), 4, 3, &[0; 12]).unwrap();
        let err = decode_raw(p(), &bytes, (3, 4), "the ROI", 4095).unwrap_err();
        let msg = err.to_string();
        assert!(
            msg.contains("4x3") && msg.contains("3x4") && msg.contains("the ROI"),
            "{msg}"
        );
    }

    #[test]
    fn planes_roundtrip_bit_for_bit_including_nan_and_subnormals() {
        let specials = [
            f32::NAN,
            -0.0,
            f32::MIN_POSITIVE / 8.0,
            f32::INFINITY,
            1.0e38,
            -3.5,
        ];
        let a = Plane::from_fn(5, 4, |x, y| specials[(x + 5 * y) % specials.len()]);
        let b = Plane::from_fn(5, 4, |x, y| (x as f32 + 0.1) * (y as f32 - 1.7));
        for (compression, stored) in [
            (PlaneCompression::Zip, Compression::ZIP16),
            (PlaneCompression::None, Compression::Uncompressed),
        ] {
            let bytes = encode_planes(p(), &[("w1.Y", &a), ("w0.Y", &b)], compression).unwrap();
            let meta = exr::meta::MetaData::read_from_buffered(&bytes[..], false).unwrap();
            assert_eq!(meta.headers[0].compression, stored, "{compression:?}");
            let planes = decode_planes(p(), &bytes, Some((5, 4, "test"))).unwrap();
            assert_eq!(planes.names().collect::<Vec<_>>(), ["w0.Y", "w1.Y"]);
            let bits = |pl: &Plane<f32>| pl.data.iter().map(|v| v.to_bits()).collect::<Vec<_>>();
            assert_eq!(bits(planes.get("w1.Y").unwrap()), bits(&a));
            assert_eq!(bits(planes.get("w0.Y").unwrap()), bits(&b));
        }
    }

    #[test]
    fn plane_compressions_are_named_as_in_the_config() {
        assert_eq!("zip".parse(), Ok(PlaneCompression::Zip));
        assert_eq!("none".parse(), Ok(PlaneCompression::None));
        let e = "piz".parse::<PlaneCompression>().unwrap_err();
        assert!(e.contains("zip") && e.contains("none"), "{e}");
    }

    #[test]
    fn bad_planes_are_refused_before_writing() {
        let a = Plane::filled(2, 2, 0.0f32);
        let b = Plane::filled(3, 2, 0.0f32);
        let zip = PlaneCompression::Zip;
        assert!(encode_planes(p(), &[("a", &a), ("b", &b)], zip).is_err());
        assert!(encode_planes(p(), &[("a", &a), ("a", &a)], zip).is_err());
        assert!(encode_planes(p(), &[("../a", &a)], zip).is_err());
        assert!(encode_planes(p(), &[], zip).is_err());
    }

    #[test]
    fn raw_file_read_as_planes_is_refused() {
        let bytes = encode_raw_zip(p(), 2, 2, &[1, 2, 3, 4]).unwrap();
        let err = decode_planes(p(), &bytes, None).unwrap_err();
        assert!(matches!(err, SessionError::Channel { .. }), "{err:?}");
    }

    #[test]
    fn garbage_and_truncation_are_errors_not_panics() {
        let a = Plane::from_fn(64, 64, |x, y| (x * y) as f32);
        let bytes = encode_planes(p(), &[("Y", &a)], PlaneCompression::Zip).unwrap();
        assert!(decode_planes(p(), b"not an exr", None).is_err());
        for cut in [3, 4, 20, 100, bytes.len() / 2, bytes.len() - 1] {
            let err = decode_planes(p(), &bytes[..cut], None).unwrap_err();
            assert!(err.to_string().contains("test.exr"), "{err}");
        }
    }
}
