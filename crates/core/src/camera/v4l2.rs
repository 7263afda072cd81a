//! UVC and other V4L2 cameras through the `v4l` crate, mmap streaming.
//!
//! A node counts as a camera only if `VIDIOC_QUERYCAP` succeeds, reports
//! video capture with streaming I/O, and it lists at least one capture
//! format: opening a path proves nothing (`/dev/null` opens).
//!
//! V4L2 cameras free-run; there is no software trigger. The stale-frame
//! guard therefore works on the buffers' timestamps and sequence numbers:
//! after the exposure is set (and read back), a frame is accepted only if
//! its exposure provably began after that moment (start-of-exposure
//! timestamp ≥ request, or end-of-frame timestamp − exposure − one frame
//! interval ≥ request), its sequence number is newer than the last frame
//! returned, and, after an exposure change, `settle_frames` such frames
//! have already been thrown away (UVC cameras apply controls a frame or two
//! late). Drivers whose timestamps are not on CLOCK_MONOTONIC fall back to
//! discarding every buffer that could have been queued before the request
//! (`n_buffers` + 1) plus the settle frames.
//!
//! ROI is applied in software (the full frame is read and cropped): V4L2's
//! selection API is rarely implemented by UVC cameras. Binning is not
//! offered. MJPEG is refused (see `v4l2_formats`).

use std::io;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use v4l::buffer::{Flags as BufFlags, Type as BufType};
use v4l::capability::Flags as CapFlags;
use v4l::control::{Control, Description, Type as CtrlType, Value};
use v4l::format::{Format, FourCC};
use v4l::framesize::FrameSizeEnum;
use v4l::io::traits::CaptureStream;
use v4l::prelude::*;
use v4l::video::Capture;

use super::v4l2_formats::{self, fourcc_name, V4l2Layout};
use super::{
    Camera, CameraBackend, CameraError, CameraInfo, CameraListing, CameraSettings, FrameMeta,
    FrameStatus, PixelFormat, RawFrame,
};
use crate::image::Rect;

const BACKEND: &str = "v4l2";

// Control ids from <linux/v4l2-controls.h>.
const CID_AUTO_WHITE_BALANCE: u32 = 0x0098_090c;
const CID_GAMMA: u32 = 0x0098_0910;
const CID_AUTOGAIN: u32 = 0x0098_0912;
const CID_GAIN: u32 = 0x0098_0913;
const CID_EXPOSURE_AUTO: u32 = 0x009a_0901;
const CID_EXPOSURE_ABSOLUTE: u32 = 0x009a_0902;
/// `V4L2_EXPOSURE_MANUAL` in the `exposure_auto` menu.
const EXPOSURE_MANUAL: i64 = 1;
/// `exposure_absolute` counts 100 µs units.
const EXPOSURE_UNIT_S: f64 = 100e-6;
/// UVC's gamma control is γ × 100, so 100 is a linear response.
const GAMMA_LINEAR: i64 = 100;

/// Longest a dequeue blocks before the deadline is checked again.
const POLL_SLICE: Duration = Duration::from_millis(100);

#[derive(Clone, Debug, PartialEq)]
pub struct V4l2Options {
    /// Fresh frames discarded after an exposure change.
    pub settle_frames: u32,
    pub n_buffers: u32,
    /// Time allowed beyond the frames the guard must wait for.
    pub frame_timeout_margin: Duration,
    /// dB per step of the unitless `gain` control, counted from its
    /// minimum. `None`: only gain 1.0 (= the control's minimum) is accepted.
    pub gain_db_per_step: Option<f64>,
}

impl Default for V4l2Options {
    fn default() -> Self {
        V4l2Options {
            settle_frames: 2,
            n_buffers: 4,
            frame_timeout_margin: Duration::from_secs(2),
            gain_db_per_step: None,
        }
    }
}

#[derive(Clone, Debug, Default)]
pub struct V4l2Backend {
    options: V4l2Options,
}

/// Why a `/dev/video*` node is or is not a usable camera.
#[derive(Debug)]
pub struct Probe {
    pub path: PathBuf,
    pub result: Result<CameraListing, String>,
}

impl V4l2Backend {
    pub fn new() -> Self {
        V4l2Backend::default()
    }

    pub fn with_options(mut self, options: V4l2Options) -> Self {
        self.options = options;
        self
    }

    /// Every `/dev/video*` node, with the listing or the reason it is not a
    /// usable camera.
    pub fn probe(&self) -> Vec<Probe> {
        let mut paths: Vec<PathBuf> = std::fs::read_dir("/dev")
            .map(|entries| {
                entries
                    .filter_map(|e| e.ok())
                    .filter(|e| e.file_name().to_string_lossy().starts_with("video"))
                    .map(|e| e.path())
                    .collect()
            })
            .unwrap_or_default();
        paths.sort();
        paths
            .into_iter()
            .map(|path| Probe {
                result: probe_node(&path).map(|(listing, _)| listing),
                path,
            })
            .collect()
    }

    pub fn open_camera(&self, id_or_serial: &str) -> Result<V4l2Camera, CameraError> {
        let _span = tracing::info_span!("v4l2_open", camera = %id_or_serial).entered();
        let path = if id_or_serial.starts_with('/') {
            PathBuf::from(id_or_serial)
        } else {
            self.probe()
                .into_iter()
                .find(|p| {
                    p.result
                        .as_ref()
                        .is_ok_and(|l| l.serial == id_or_serial || l.model == id_or_serial)
                })
                .map(|p| p.path)
                .ok_or_else(|| CameraError::NotFound(id_or_serial.to_string()))?
        };
        let (listing, device) = probe_node(&path).map_err(|why| {
            if path.exists() {
                CameraError::Device {
                    camera: path.display().to_string(),
                    why,
                }
            } else {
                CameraError::NotFound(id_or_serial.to_string())
            }
        })?;
        V4l2Camera::open(listing, device, self.options.clone())
    }
}

impl CameraBackend for V4l2Backend {
    fn name(&self) -> &'static str {
        BACKEND
    }

    fn enumerate(&self) -> Result<Vec<CameraListing>, CameraError> {
        Ok(self
            .probe()
            .into_iter()
            .filter_map(|p| p.result.ok())
            .collect())
    }

    fn open(&self, id_or_serial: &str) -> Result<Box<dyn Camera>, CameraError> {
        Ok(Box::new(self.open_camera(id_or_serial)?))
    }
}

/// Open a node and prove it is a streaming capture device with formats.
fn probe_node(path: &Path) -> Result<(CameraListing, Device), String> {
    let device = Device::with_path(path).map_err(|e| format!("open: {e}"))?;
    let caps = device
        .query_caps()
        .map_err(|e| format!("VIDIOC_QUERYCAP failed ({e}): not a V4L2 device"))?;
    if !caps.capabilities.contains(CapFlags::VIDEO_CAPTURE) {
        return Err(format!(
            "{} ({}) has no single-planar video capture (caps {})",
            caps.card, caps.driver, caps.capabilities
        ));
    }
    if !caps.capabilities.contains(CapFlags::STREAMING) {
        return Err(format!("{} has no streaming I/O", caps.card));
    }
    let formats = device
        .enum_formats()
        .map_err(|e| format!("VIDIOC_ENUM_FMT failed: {e}"))?;
    if formats.is_empty() {
        return Err(format!("{} lists no capture formats", caps.card));
    }
    Ok((
        CameraListing {
            id: path.display().to_string(),
            vendor: caps.driver.clone(),
            model: caps.card.clone(),
            // V4L2 exposes no serial number; the bus position identifies
            // the camera across reboots as long as it stays in its port.
            serial: caps.bus.clone(),
            backend: BACKEND.to_string(),
        },
        device,
    ))
}

/// Decides, frame by frame, whether a dequeued buffer may be returned.
#[derive(Clone, Debug)]
struct FreshnessGuard {
    /// CLOCK_MONOTONIC when the exposure had been applied, ns.
    request_ns: i64,
    exposure_ns: i64,
    frame_interval_ns: i64,
    /// Buffer timestamps are CLOCK_MONOTONIC (else only counting helps).
    monotonic: bool,
    /// Dequeues that may still hold frames queued before the request.
    blind_dequeues: u32,
    settle_left: u32,
    last_sequence: Option<u32>,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Verdict {
    Stale,
    Settling,
    Fresh,
}

impl FreshnessGuard {
    fn judge(&mut self, sequence: u32, timestamp_ns: i64, start_of_exposure: bool) -> Verdict {
        if self.last_sequence.is_some_and(|last| sequence <= last) {
            return Verdict::Stale;
        }
        let after_request = if self.monotonic {
            let started = if start_of_exposure {
                timestamp_ns
            } else {
                // End-of-frame stamp: readout can take up to a frame
                // interval, so this bound errs towards "stale".
                timestamp_ns - self.exposure_ns - self.frame_interval_ns
            };
            started >= self.request_ns
        } else if self.blind_dequeues > 0 {
            self.blind_dequeues -= 1;
            false
        } else {
            true
        };
        if !after_request {
            return Verdict::Stale;
        }
        if self.settle_left > 0 {
            self.settle_left -= 1;
            return Verdict::Settling;
        }
        Verdict::Fresh
    }
}

fn monotonic_ns() -> i64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: `ts` is a valid out-pointer; CLOCK_MONOTONIC always exists.
    unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts) };
    timespec_ns(&ts)
}

// `time_t` and `c_long` are i32 on 32-bit targets: the conversions are
// no-ops only on 64-bit ones.
#[allow(clippy::useless_conversion)]
fn timespec_ns(ts: &libc::timespec) -> i64 {
    i64::from(ts.tv_sec) * 1_000_000_000 + i64::from(ts.tv_nsec)
}

#[allow(clippy::useless_conversion)]
fn timestamp_ns(t: &v4l::timestamp::Timestamp) -> i64 {
    i64::from(t.sec) * 1_000_000_000 + i64::from(t.usec) * 1000
}

fn exposure_units(exposure_s: f64) -> i64 {
    (exposure_s / EXPOSURE_UNIT_S).round() as i64
}

struct Active {
    layout: V4l2Layout,
    width: usize,
    height: usize,
    stride: usize,
    roi: Option<Rect>,
    gain: f64,
}

/// An opened V4L2 camera.
pub struct V4l2Camera {
    // Field order matters: the stream's buffers are unmapped before the
    // device node is closed.
    stream: Option<MmapStream<'static>>,
    device: Device,
    info: CameraInfo,
    options: V4l2Options,
    controls: Vec<Description>,
    active: Option<Active>,
    exposure_units: Option<i64>,
    last_sequence: Option<u32>,
}

impl V4l2Camera {
    fn open(
        listing: CameraListing,
        device: Device,
        options: V4l2Options,
    ) -> Result<Self, CameraError> {
        let controls = device.query_controls().unwrap_or_default();
        let mut cam = V4l2Camera {
            stream: None,
            device,
            info: CameraInfo {
                id: listing.id.clone(),
                vendor: listing.vendor,
                model: listing.model,
                serial: listing.serial,
                backend: BACKEND.to_string(),
                sensor_width: 0,
                sensor_height: 0,
                pixel_formats: Vec::new(),
                exposure_range: (0.0, 0.0),
                gain_range: (1.0, 1.0),
            },
            options,
            controls,
            active: None,
            exposure_units: None,
            last_sequence: None,
        };
        cam.describe()?;
        cam.manual_controls()?;
        Ok(cam)
    }

    fn device_error(&self, why: String) -> CameraError {
        CameraError::Device {
            camera: self.info.id.clone(),
            why,
        }
    }

    fn io_error(&self, context: &str, e: io::Error) -> CameraError {
        if e.raw_os_error() == Some(libc::ENODEV) {
            CameraError::Disconnected {
                camera: self.info.id.clone(),
                why: format!("{context}: {e}"),
            }
        } else {
            self.device_error(format!("{context}: {e}"))
        }
    }

    fn control(&self, id: u32) -> Option<&Description> {
        self.controls
            .iter()
            .find(|c| c.id == id && !c.flags.contains(v4l::control::Flags::DISABLED))
    }

    fn set(&self, id: u32, value: i64) -> Result<(), CameraError> {
        let Some(desc) = self.control(id) else {
            return Ok(());
        };
        let value = if desc.typ == CtrlType::Boolean {
            Value::Boolean(value != 0)
        } else {
            Value::Integer(value)
        };
        self.device
            .set_control(Control { id, value })
            .map_err(|e| self.io_error(&format!("set control {:?}", desc.name), e))
    }

    fn get(&self, id: u32) -> Result<i64, CameraError> {
        let ctrl = self
            .device
            .control(id)
            .map_err(|e| self.io_error(&format!("read control 0x{id:08x}"), e))?;
        match ctrl.value {
            Value::Integer(v) => Ok(v),
            Value::Boolean(b) => Ok(i64::from(b)),
            other => {
                Err(self.device_error(format!("control 0x{id:08x} has unexpected value {other:?}")))
            }
        }
    }

    /// Turn off everything that changes the response between frames.
    fn manual_controls(&mut self) -> Result<(), CameraError> {
        if self.control(CID_EXPOSURE_AUTO).is_some() {
            self.set(CID_EXPOSURE_AUTO, EXPOSURE_MANUAL)?;
        }
        self.set(CID_AUTOGAIN, 0)?;
        self.set(CID_AUTO_WHITE_BALANCE, 0)?;
        if let Some(g) = self.control(CID_GAMMA) {
            if (g.minimum..=g.maximum).contains(&GAMMA_LINEAR) {
                self.set(CID_GAMMA, GAMMA_LINEAR)?;
            } else {
                tracing::warn!(camera = %self.info.id, min = g.minimum, max = g.maximum,
                    "gamma control cannot be set to 100 (linear); response may be non-linear");
            }
        }
        Ok(())
    }

    fn usable_layouts(&self) -> Result<Vec<(V4l2Layout, FourCC)>, CameraError> {
        let formats = self
            .device
            .enum_formats()
            .map_err(|e| self.io_error("VIDIOC_ENUM_FMT", e))?;
        Ok(formats
            .iter()
            .filter_map(|f| {
                V4l2Layout::from_fourcc(&f.fourcc.repr)
                    .ok()
                    .map(|l| (l, f.fourcc))
            })
            .collect())
    }

    fn largest_size(&self, fourcc: FourCC) -> Result<(u32, u32), CameraError> {
        let sizes = self.device.enum_framesizes(fourcc).unwrap_or_default();
        let best = sizes
            .into_iter()
            .map(|s| match s.size {
                FrameSizeEnum::Discrete(d) => (d.width, d.height),
                FrameSizeEnum::Stepwise(s) => (s.max_width, s.max_height),
            })
            .max_by_key(|&(w, h)| u64::from(w) * u64::from(h));
        match best {
            Some(size) => Ok(size),
            None => {
                let f = self
                    .device
                    .format()
                    .map_err(|e| self.io_error("VIDIOC_G_FMT", e))?;
                Ok((f.width, f.height))
            }
        }
    }

    fn describe(&mut self) -> Result<(), CameraError> {
        let layouts = self.usable_layouts()?;
        let mut formats = Vec::new();
        let (mut w, mut h) = (0, 0);
        for (layout, fourcc) in &layouts {
            let pf = layout.pixel_format();
            if !formats.contains(&pf) {
                formats.push(pf);
            }
            let (fw, fh) = self.largest_size(*fourcc)?;
            if u64::from(fw) * u64::from(fh) > u64::from(w) * u64::from(h) {
                (w, h) = (fw, fh);
            }
        }
        self.info.pixel_formats = formats;
        self.info.sensor_width = w as usize;
        self.info.sensor_height = h as usize;
        if let Some(e) = self.control(CID_EXPOSURE_ABSOLUTE) {
            self.info.exposure_range = (
                e.minimum as f64 * EXPOSURE_UNIT_S,
                e.maximum as f64 * EXPOSURE_UNIT_S,
            );
        }
        self.info.gain_range = match (self.control(CID_GAIN), self.options.gain_db_per_step) {
            (Some(g), Some(db)) => (1.0, db_to_linear((g.maximum - g.minimum) as f64 * db)),
            _ => (1.0, 1.0),
        };
        Ok(())
    }

    fn configure_gain(&self, gain: f64) -> Result<f64, CameraError> {
        let out_of_range = |range: String| CameraError::OutOfRange {
            camera: self.info.id.clone(),
            what: "gain",
            value: gain.to_string(),
            range,
        };
        let unity = (gain - 1.0).abs() < 1e-9;
        let Some(g) = self.control(CID_GAIN) else {
            return if unity {
                Ok(1.0)
            } else {
                Err(out_of_range("1 (camera has no gain control)".into()))
            };
        };
        let (min, max) = (g.minimum, g.maximum);
        let raw = match self.options.gain_db_per_step {
            _ if unity => min,
            None => {
                return Err(out_of_range(
                    "1 (the V4L2 gain control has no unit; set V4l2Options::gain_db_per_step)"
                        .into(),
                ))
            }
            Some(db) => {
                let raw = min as f64 + 20.0 * gain.log10() / db;
                if !(gain > 0.0 && raw.round() >= min as f64 && raw.round() <= max as f64) {
                    let (lo, hi) = self.info.gain_range;
                    return Err(out_of_range(format!(
                        "{lo}..={hi} (gain control {min}..={max})"
                    )));
                }
                raw.round() as i64
            }
        };
        self.set(CID_GAIN, raw)?;
        let got = self.get(CID_GAIN)?;
        Ok(match self.options.gain_db_per_step {
            Some(db) => db_to_linear((got - min) as f64 * db),
            None => 1.0,
        })
    }

    fn frame_interval_s(&self) -> f64 {
        self.device
            .params()
            .ok()
            .filter(|p| p.interval.denominator != 0)
            .map(|p| f64::from(p.interval.numerator) / f64::from(p.interval.denominator))
            .unwrap_or(0.1)
    }

    fn apply_exposure(&mut self, exposure_s: f64) -> Result<(bool, f64), CameraError> {
        let Some(desc) = self.control(CID_EXPOSURE_ABSOLUTE) else {
            return Err(self.device_error(
                "no exposure_absolute control: manual exposure is impossible".into(),
            ));
        };
        let units = exposure_units(exposure_s);
        if !(exposure_s.is_finite() && units >= desc.minimum && units <= desc.maximum) {
            return Err(CameraError::OutOfRange {
                camera: self.info.id.clone(),
                what: "exposure",
                value: format!("{exposure_s} s"),
                range: format!(
                    "{}..={} s (exposure_absolute {}..={} x 100 µs)",
                    desc.minimum as f64 * EXPOSURE_UNIT_S,
                    desc.maximum as f64 * EXPOSURE_UNIT_S,
                    desc.minimum,
                    desc.maximum
                ),
            });
        }
        let changed = self.exposure_units != Some(units);
        if changed {
            self.set(CID_EXPOSURE_ABSOLUTE, units)?;
            self.exposure_units = Some(units);
        }
        let got = self.get(CID_EXPOSURE_ABSOLUTE)?;
        Ok((changed, got as f64 * EXPOSURE_UNIT_S))
    }
}

impl Camera for V4l2Camera {
    fn info(&self) -> &CameraInfo {
        &self.info
    }

    fn configure(&mut self, settings: &CameraSettings) -> Result<(), CameraError> {
        let _span = tracing::info_span!("v4l2_configure", camera = %self.info.id).entered();
        self.stream = None;
        self.active = None;
        if settings.binning != 1 {
            return Err(CameraError::OutOfRange {
                camera: self.info.id.clone(),
                what: "binning",
                value: settings.binning.to_string(),
                range: "1..=1 (V4L2 has no binning)".into(),
            });
        }
        let layouts = self.usable_layouts()?;
        let wanted: Vec<V4l2Layout> = match settings.pixel_format {
            // YUYV luma is the fallback for cameras without GREY.
            PixelFormat::Mono { bits: 8 } => vec![V4l2Layout::Grey, V4l2Layout::Yuyv],
            other => V4l2Layout::for_pixel_format(other).into_iter().collect(),
        };
        let Some(&(layout, fourcc)) = wanted
            .iter()
            .find_map(|w| layouts.iter().find(|(l, _)| l == w))
        else {
            let offered = self
                .device
                .enum_formats()
                .map(|fs| {
                    fs.iter()
                        .map(|f| match V4l2Layout::from_fourcc(&f.fourcc.repr) {
                            Ok(_) => fourcc_name(&f.fourcc.repr),
                            Err(e) => format!("{} [{e}]", fourcc_name(&f.fourcc.repr)),
                        })
                        .collect::<Vec<_>>()
                        .join(", ")
                })
                .unwrap_or_default();
            return Err(CameraError::UnsupportedFormat {
                camera: self.info.id.clone(),
                format: format!("{:?}", settings.pixel_format),
                why: format!("camera offers {offered}"),
            });
        };
        let (w, h) = self.largest_size(fourcc)?;
        let got = self
            .device
            .set_format(&Format::new(w, h, fourcc))
            .map_err(|e| self.io_error("VIDIOC_S_FMT", e))?;
        if got.fourcc != fourcc {
            return Err(self.device_error(format!(
                "asked for {} {w}x{h}, driver chose {} {}x{}",
                fourcc_name(&fourcc.repr),
                fourcc_name(&got.fourcc.repr),
                got.width,
                got.height
            )));
        }
        let (width, height) = (got.width as usize, got.height as usize);
        if let Some(r) = settings.roi {
            if !r.fits_in(width, height) {
                return Err(CameraError::OutOfRange {
                    camera: self.info.id.clone(),
                    what: "roi",
                    value: format!("{}x{}+{}+{}", r.width, r.height, r.x, r.y),
                    range: format!("inside {width}x{height}"),
                });
            }
        }
        if settings.black_level.is_some() {
            return Err(self.device_error(
                "V4L2 has no standard black-level control; leave black_level unset".into(),
            ));
        }
        let gain = self.configure_gain(settings.gain)?;
        let stride = (got.stride as usize).max(width * layout.bytes_per_pixel());
        let mut stream =
            MmapStream::with_buffers(&self.device, BufType::VideoCapture, self.options.n_buffers)
                .map_err(|e| self.io_error("VIDIOC_REQBUFS (mmap)", e))?;
        stream.set_timeout(POLL_SLICE);
        self.stream = Some(stream);
        self.last_sequence = None;
        self.active = Some(Active {
            layout,
            width,
            height,
            stride,
            roi: settings.roi,
            gain,
        });
        Ok(())
    }

    fn capture(&mut self, exposure_s: f64) -> Result<RawFrame, CameraError> {
        let _span = tracing::debug_span!("frame", camera = %self.info.id, exposure_s).entered();
        if self.active.is_none() {
            return Err(self.device_error("capture() called before configure()".into()));
        }
        let (changed, exposure_read_s) = self.apply_exposure(exposure_s)?;
        let interval_s = self.frame_interval_s();
        let mut guard = FreshnessGuard {
            request_ns: monotonic_ns(),
            exposure_ns: (exposure_read_s * 1e9) as i64,
            frame_interval_ns: (interval_s * 1e9) as i64,
            monotonic: true,
            blind_dequeues: self.options.n_buffers + 1,
            settle_left: if changed {
                self.options.settle_frames
            } else {
                0
            },
            last_sequence: self.last_sequence,
        };
        let frames_to_wait = f64::from(guard.blind_dequeues + guard.settle_left + 1);
        let deadline = Instant::now()
            + Duration::from_secs_f64(frames_to_wait * (interval_s + exposure_read_s))
            + self.options.frame_timeout_margin;
        let id = self.info.id.clone();
        let Some(active) = self.active.as_ref() else {
            return Err(self.device_error("capture() called before configure()".into()));
        };
        let Some(stream) = self.stream.as_mut() else {
            return Err(self.device_error("capture() called before configure()".into()));
        };
        let mut failed = 0u32;
        loop {
            if Instant::now() >= deadline {
                return Err(CameraError::NoFrame {
                    camera: id,
                    attempts: failed + 1,
                    why: "no fresh frame before the deadline".into(),
                });
            }
            let (data, meta) = match stream.next() {
                Ok(x) => x,
                Err(e) if e.kind() == io::ErrorKind::TimedOut => continue,
                Err(e) if e.raw_os_error() == Some(libc::ENODEV) => {
                    return Err(CameraError::Disconnected {
                        camera: id,
                        why: format!("VIDIOC_DQBUF: {e}"),
                    })
                }
                Err(e) => {
                    return Err(CameraError::Device {
                        camera: id,
                        why: format!("VIDIOC_DQBUF: {e}"),
                    })
                }
            };
            let ts_mask = u32::from(BufFlags::TIMESTAMP_MASK);
            guard.monotonic =
                u32::from(meta.flags) & ts_mask == u32::from(BufFlags::TIMESTAMP_MONOTONIC);
            let soe = u32::from(meta.flags) & u32::from(BufFlags::TSTAMP_SRC_MASK)
                == u32::from(BufFlags::TSTAMP_SRC_SOE);
            let ts_ns = timestamp_ns(&meta.timestamp);
            let verdict = guard.judge(meta.sequence, ts_ns, soe);
            if verdict != Verdict::Fresh {
                tracing::debug!(camera = %id, sequence = meta.sequence, ?verdict, "frame discarded");
                continue;
            }
            if meta.flags.contains(BufFlags::ERROR) {
                failed += 1;
                tracing::warn!(camera = %id, sequence = meta.sequence, "buffer flagged ERROR");
                continue;
            }
            let used = (meta.bytesused as usize).min(data.len());
            let full = v4l2_formats::to_samples(
                active.layout,
                &data[..used],
                active.width,
                active.height,
                active.stride,
            )
            .map_err(|e| CameraError::Device {
                camera: id.clone(),
                why: format!("frame {}: {e}", meta.sequence),
            })?;
            let (width, height, pixels) = match active.roi {
                None => (active.width, active.height, full),
                Some(r) => {
                    let mut out = Vec::with_capacity(r.width * r.height);
                    for y in r.y..r.y + r.height {
                        let row = y * active.width;
                        out.extend_from_slice(&full[row + r.x..row + r.x + r.width]);
                    }
                    (r.width, r.height, out)
                }
            };
            let frame = RawFrame {
                width,
                height,
                format: active.layout.pixel_format(),
                pixels,
                meta: FrameMeta {
                    frame_id: u64::from(meta.sequence),
                    exposure_requested_s: exposure_s,
                    exposure_s: exposure_read_s,
                    gain: active.gain,
                    device_timestamp_ns: u64::try_from(ts_ns).unwrap_or(0),
                    host_time: chrono::Utc::now(),
                    status: if failed == 0 {
                        FrameStatus::Ok
                    } else {
                        FrameStatus::Retried {
                            failed_attempts: failed,
                        }
                    },
                },
            };
            self.last_sequence = Some(meta.sequence);
            return Ok(frame);
        }
    }
}

fn db_to_linear(db: f64) -> f64 {
    10f64.powf(db / 20.0)
}

#[cfg(test)]
mod tests {
    use super::*;

    const MS: i64 = 1_000_000;

    fn guard(monotonic: bool, settle: u32) -> FreshnessGuard {
        FreshnessGuard {
            request_ns: 1_000 * MS,
            exposure_ns: 10 * MS,
            frame_interval_ns: 33 * MS,
            monotonic,
            blind_dequeues: 5,
            settle_left: settle,
            last_sequence: Some(41),
        }
    }

    #[test]
    fn end_of_frame_stamps_must_clear_exposure_and_readout() {
        let mut g = guard(true, 0);
        // EOF at request + 40 ms: exposure could have begun at +30 ms minus
        // readout (33 ms) = before the request.
        assert_eq!(g.judge(42, 1_040 * MS, false), Verdict::Stale);
        // EOF at request + 43 ms: began no earlier than the request.
        assert_eq!(g.judge(43, 1_043 * MS, false), Verdict::Fresh);
    }

    #[test]
    fn start_of_exposure_stamps_compare_directly() {
        let mut g = guard(true, 0);
        assert_eq!(g.judge(42, 999 * MS, true), Verdict::Stale);
        assert_eq!(g.judge(43, 1_000 * MS, true), Verdict::Fresh);
    }

    #[test]
    fn old_sequence_numbers_are_stale_even_with_late_stamps() {
        let mut g = guard(true, 0);
        assert_eq!(g.judge(41, 5_000 * MS, true), Verdict::Stale);
        assert_eq!(g.judge(40, 5_000 * MS, true), Verdict::Stale);
    }

    #[test]
    fn settle_frames_follow_an_exposure_change() {
        let mut g = guard(true, 2);
        assert_eq!(g.judge(50, 2_000 * MS, true), Verdict::Settling);
        assert_eq!(g.judge(51, 2_033 * MS, true), Verdict::Settling);
        assert_eq!(g.judge(52, 2_066 * MS, true), Verdict::Fresh);
    }

    #[test]
    fn without_monotonic_stamps_every_possibly_queued_buffer_is_dropped() {
        let mut g = guard(false, 1);
        for seq in 42..47 {
            assert_eq!(g.judge(seq, 0, false), Verdict::Stale, "sequence {seq}");
        }
        assert_eq!(g.judge(47, 0, false), Verdict::Settling);
        assert_eq!(g.judge(48, 0, false), Verdict::Fresh);
    }

    #[test]
    fn exposure_is_counted_in_100_us_units() {
        assert_eq!(exposure_units(0.01), 100);
        assert_eq!(exposure_units(0.000_149), 1);
        assert_eq!(exposure_units(0.000_151), 2);
        assert_eq!(exposure_units(1.0), 10_000);
    }

    #[test]
    fn dev_null_opens_but_is_not_a_camera() {
        let Err(err) = probe_node(Path::new("/dev/null")) else {
            panic!("/dev/null accepted as a camera");
        };
        assert!(err.contains("VIDIOC_QUERYCAP"), "{err}");
    }

    #[test]
    fn opening_a_missing_node_is_not_found() {
        let err = V4l2Backend::new()
            .open_camera("/dev/video-does-not-exist")
            .err()
            .unwrap();
        assert!(matches!(err, CameraError::NotFound(_)), "{err}");
        let err = V4l2Backend::new()
            .open_camera("no-such-bus-id")
            .err()
            .unwrap();
        assert!(matches!(err, CameraError::NotFound(_)), "{err}");
    }
}
