//! GenICam cameras (GigE Vision, USB3 Vision) through libaravis.
//!
//! Feature names follow SFNC with the legacy fallbacks older cameras (and
//! Aravis's own fake camera) use: `ExposureTime` / `ExposureTimeAbs`,
//! `Gain` / `GainRaw`, `BlackLevel` / `BlackLevelRaw`. Range checking is on,
//! and every value is also checked here first so the error names the value
//! and the range.
//!
//! Capture is one software trigger per frame (`TriggerSelector=FrameStart`,
//! `TriggerMode=On`, `TriggerSource=Software`, `TriggerSoftware`). The
//! stale-frame guard, in order:
//! 1. the exposure is set and read back before anything is triggered;
//! 2. buffers queued before the trigger are popped and requeued unread;
//! 3. optionally `dummy_frames_after_exposure_change` frames are triggered
//!    and thrown away after an exposure change, for cameras that apply a new
//!    exposure one or more frames late;
//! 4. a frame is accepted only if its host arrival time is not before the
//!    first trigger of this capture and its frame id is newer than the last
//!    frame returned (ids restart after `configure`, which restarts the
//!    stream, so only the time check spans a reconfiguration).
//!
//! A lost camera never hangs a capture: buffers are popped with short
//! timeouts while a flag set by Aravis's `control-lost` signal is watched,
//! and a register access that times out is itself reported as a
//! disconnection. Frames that arrive incomplete are retried (re-triggered) a
//! bounded number of times; the count is recorded in `FrameMeta::status`.
//!
//! All calls into libaravis's device list (`arv_update_device_list`,
//! `arv_open_device`, ...) are serialised through one process-wide lock: the
//! list is global state inside libaravis.

use std::ffi::{CStr, CString};
use std::os::raw::c_char;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use aravis::glib;
use aravis::glib::prelude::*;
use aravis::prelude::*;

use super::{
    frame_id_is_newer, BayerPattern, Camera, CameraBackend, CameraError, CameraInfo, CameraListing,
    CameraSettings, FrameMeta, FrameStatus, PixelFormat, RawFrame,
};

const BACKEND: &str = "aravis";

/// Pop timeout slice: the longest a capture goes without looking at the
/// control-lost flag.
const POP_SLICE: Duration = Duration::from_millis(100);

static SYSTEM_LOCK: Mutex<()> = Mutex::new(());

fn system_lock() -> MutexGuard<'static, ()> {
    // The guarded data is libaravis's; a panic elsewhere cannot corrupt it.
    SYSTEM_LOCK
        .lock()
        .unwrap_or_else(|poisoned| poisoned.into_inner())
}

/// How an integer `GainRaw` (or integer `Gain`) maps to a linear gain.
///
/// GenICam does not define GainRaw's unit; it is vendor specific (e.g.
/// 0.0359 dB per step on some Basler models). Without a scale the backend
/// only accepts gain 1.0, which it defines as the feature's minimum raw
/// value: the scan needs gain ratios between frames, and every frame of a
/// scan then has the same, lowest, gain.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum GainRawScale {
    Unknown,
    /// `gain_dB = (raw - raw_at_unity) * db_per_step`.
    DbPerStep {
        db_per_step: f64,
        raw_at_unity: i64,
    },
}

/// Tunables for capture; the defaults suit GigE and USB3 cameras and the
/// fake camera on a loaded machine.
#[derive(Clone, Debug, PartialEq)]
pub struct AravisOptions {
    /// Time allowed for a frame beyond its exposure (readout, transfer).
    pub frame_timeout_margin: Duration,
    /// Triggers tried for one frame before giving up with `NoFrame`.
    pub max_attempts: u32,
    /// Frames triggered and discarded after each exposure change.
    pub dummy_frames_after_exposure_change: u32,
    /// Stream buffers kept queued.
    pub n_buffers: usize,
    pub gain_raw_scale: GainRawScale,
}

impl Default for AravisOptions {
    fn default() -> Self {
        AravisOptions {
            frame_timeout_margin: Duration::from_secs(2),
            max_attempts: 3,
            dummy_frames_after_exposure_change: 0,
            n_buffers: 4,
            gain_raw_scale: GainRawScale::Unknown,
        }
    }
}

/// The Aravis camera family: every GigE Vision and USB3 Vision camera
/// libaravis finds, plus its in-process Fake interface when enabled.
#[derive(Clone, Debug, Default)]
pub struct AravisBackend {
    options: AravisOptions,
}

impl AravisBackend {
    pub fn new() -> Self {
        AravisBackend::default()
    }

    /// Also list Aravis's in-process fake camera (id `Fake_1`), which needs
    /// no network. The Fake interface stays enabled for the whole process.
    pub fn with_fake_interface() -> Self {
        let name = CString::new("Fake").expect("literal without NUL");
        let _guard = system_lock();
        // SAFETY: a valid NUL-terminated string; libaravis copies nothing
        // and only compares it against its interface names.
        unsafe { aravis_sys::arv_enable_interface(name.as_ptr()) };
        AravisBackend::default()
    }

    pub fn with_options(mut self, options: AravisOptions) -> Self {
        self.options = options;
        self
    }

    pub fn options(&self) -> &AravisOptions {
        &self.options
    }

    /// Open by device id, serial number, physical id (MAC) or address.
    pub fn open_camera(&self, id_or_serial: &str) -> Result<AravisCamera, CameraError> {
        let devices = list_devices();
        // Most specific first: an id never collides with another camera's
        // serial, but a serial may repeat across vendors.
        let keys: [fn(&DeviceEntry) -> &str; 4] = [
            |d| &d.listing.id,
            |d| &d.listing.serial,
            |d| &d.physical_id,
            |d| &d.address,
        ];
        let found: Vec<&DeviceEntry> = keys
            .iter()
            .map(|key| {
                devices
                    .iter()
                    .filter(|d| !id_or_serial.is_empty() && key(d) == id_or_serial)
                    .collect::<Vec<_>>()
            })
            .find(|m| !m.is_empty())
            .unwrap_or_default();
        let entry = match found.as_slice() {
            [] => return Err(CameraError::NotFound(id_or_serial.to_string())),
            [one] => *one,
            many => {
                return Err(CameraError::Device {
                    camera: id_or_serial.to_string(),
                    why: format!(
                        "{} cameras match; open one by id: {}",
                        many.len(),
                        many.iter()
                            .map(|d| d.listing.id.as_str())
                            .collect::<Vec<_>>()
                            .join(", ")
                    ),
                })
            }
        };
        AravisCamera::open(&entry.listing, self.options.clone())
    }
}

impl CameraBackend for AravisBackend {
    fn name(&self) -> &'static str {
        BACKEND
    }

    fn enumerate(&self) -> Result<Vec<CameraListing>, CameraError> {
        Ok(list_devices().into_iter().map(|d| d.listing).collect())
    }

    fn open(&self, id_or_serial: &str) -> Result<Box<dyn Camera>, CameraError> {
        Ok(Box::new(self.open_camera(id_or_serial)?))
    }
}

struct DeviceEntry {
    listing: CameraListing,
    physical_id: String,
    address: String,
}

/// # Safety
/// `p` is null or a NUL-terminated string valid for this call.
unsafe fn owned(p: *const c_char) -> String {
    if p.is_null() {
        String::new()
    } else {
        CStr::from_ptr(p).to_string_lossy().into_owned()
    }
}

fn list_devices() -> Vec<DeviceEntry> {
    let _span = tracing::debug_span!("aravis_discovery").entered();
    let _guard = system_lock();
    // SAFETY: libaravis's global device list is only touched under
    // SYSTEM_LOCK; each string is copied before the next call.
    unsafe {
        aravis_sys::arv_update_device_list();
        let n = aravis_sys::arv_get_n_devices();
        (0..n)
            .map(|i| DeviceEntry {
                listing: CameraListing {
                    id: owned(aravis_sys::arv_get_device_id(i)),
                    vendor: owned(aravis_sys::arv_get_device_vendor(i)),
                    model: owned(aravis_sys::arv_get_device_model(i)),
                    serial: owned(aravis_sys::arv_get_device_serial_nbr(i)),
                    backend: BACKEND.to_string(),
                },
                physical_id: owned(aravis_sys::arv_get_device_physical_id(i)),
                address: owned(aravis_sys::arv_get_device_address(i)),
            })
            .filter(|d| !d.listing.id.is_empty())
            .collect()
    }
}

/// A numeric GenICam feature as the camera implements it.
#[derive(Clone, Copy, Debug)]
struct NumFeature {
    name: &'static str,
    integer: bool,
}

#[derive(Clone, Copy, Debug)]
enum GainFeature {
    /// Float `Gain` in dB (SFNC).
    Db(NumFeature),
    /// Float `Gain` whose unit says it is already a factor.
    Linear(NumFeature),
    /// Integer `GainRaw` / `Gain`, mapped through [`GainRawScale`].
    Raw(NumFeature),
}

/// What `configure` set up, used by every capture.
struct Active {
    format: pfnc::DeviceFormat,
    /// `aravis::PixelFormat` code the buffers must carry.
    format_code: u32,
    gain: f64,
}

/// An opened GenICam camera. Owned by one thread (see the module docs).
pub struct AravisCamera {
    camera: aravis::Camera,
    device: aravis::Device,
    lost: Arc<AtomicBool>,
    lost_handler: Option<glib::SignalHandlerId>,
    stream: Option<aravis::Stream>,
    info: CameraInfo,
    options: AravisOptions,
    exposure: NumFeature,
    gain: Option<GainFeature>,
    active: Option<Active>,
    /// Last exposure requested (µs, rounded for integer features).
    exposure_us: Option<f64>,
    /// What the camera read back for it, µs.
    exposure_readback_us: f64,
    last_frame_id: Option<u64>,
}

impl AravisCamera {
    fn open(listing: &CameraListing, options: AravisOptions) -> Result<Self, CameraError> {
        let id = listing.id.clone();
        let _span = tracing::info_span!("aravis_open", camera = %id).entered();
        let camera = {
            let _guard = system_lock();
            aravis::Camera::new(Some(&id)).map_err(|e| {
                if e.matches(aravis::DeviceError::NotFound) {
                    CameraError::NotFound(id.clone())
                } else {
                    CameraError::Device {
                        camera: id.clone(),
                        why: format!("cannot open: {e}"),
                    }
                }
            })?
        };
        let device = camera.device().ok_or_else(|| CameraError::Device {
            camera: id.clone(),
            why: "libaravis returned a camera without a device".into(),
        })?;
        let lost = Arc::new(AtomicBool::new(false));
        let flag = lost.clone();
        let camera_id = id.clone();
        // Emitted on an Aravis thread (heartbeat or stream); only set a flag.
        let lost_handler = device.connect_control_lost(move |_| {
            tracing::warn!(camera = %camera_id, "aravis: control lost");
            flag.store(true, Ordering::SeqCst);
        });
        camera.set_range_check_policy(aravis::RangeCheckPolicy::Enable);
        if camera.is_gv_device() {
            // Without this Aravis uses a packet socket that never sees
            // loopback traffic (zero frames, no error); it costs nothing on
            // real NICs except the kernel-bypass fast path.
            camera.gv_set_stream_options(aravis::GvStreamOption::PACKET_SOCKET_DISABLED);
        }

        let mut cam = AravisCamera {
            camera,
            device,
            lost,
            lost_handler: Some(lost_handler),
            stream: None,
            info: CameraInfo {
                id: id.clone(),
                vendor: listing.vendor.clone(),
                model: listing.model.clone(),
                serial: listing.serial.clone(),
                backend: BACKEND.to_string(),
                sensor_width: 0,
                sensor_height: 0,
                pixel_formats: Vec::new(),
                exposure_range: (0.0, 0.0),
                gain_range: (1.0, 1.0),
            },
            options,
            exposure: NumFeature {
                name: "ExposureTime",
                integer: false,
            },
            gain: None,
            active: None,
            exposure_us: None,
            exposure_readback_us: 0.0,
            last_frame_id: None,
        };
        cam.prepare()?;
        Ok(cam)
    }

    /// Put the camera in a known state: registers persist in the device
    /// between connections, so nothing a previous client left is trusted.
    fn prepare(&mut self) -> Result<(), CameraError> {
        // Best effort: a camera that runs (another client's acquisition)
        // refuses format changes.
        let _ = self.camera.stop_acquisition();

        // Automatic controls would change the radiometry between frames.
        for (feature, off) in [
            ("ExposureAuto", "Off"),
            ("GainAuto", "Off"),
            ("BlackLevelAuto", "Off"),
            ("BalanceWhiteAuto", "Off"),
        ] {
            self.set_enum_if_present(feature, off)?;
        }
        if self.available("GammaEnable") {
            self.camera
                .set_boolean("GammaEnable", false)
                .map_err(|e| self.err("GammaEnable=false", e))?;
        } else if self.available("Gamma") && self.node_is_float("Gamma") {
            self.camera
                .set_float("Gamma", 1.0)
                .map_err(|e| self.err("Gamma=1", e))?;
        }
        if self.available("LUTEnable") {
            self.camera
                .set_boolean("LUTEnable", false)
                .map_err(|e| self.err("LUTEnable=false", e))?;
        }
        self.set_enum_if_present("ExposureMode", "Timed")?;
        self.set_enum_if_present("GainSelector", "All")?;
        self.set_enum_if_present("AcquisitionMode", "Continuous")?;
        self.setup_trigger()?;

        self.exposure = self
            .num_feature(&["ExposureTime", "ExposureTimeAbs"])
            .ok_or_else(|| self.device_error("no ExposureTime or ExposureTimeAbs feature"))?;
        self.gain = self.gain_feature();

        let (w, h) = self
            .camera
            .sensor_size()
            .map_err(|e| self.err("SensorWidth/SensorHeight", e))?;
        self.info.sensor_width = w.max(0) as usize;
        self.info.sensor_height = h.max(0) as usize;
        let names = self
            .camera
            .dup_available_pixel_formats_as_strings()
            .map_err(|e| self.err("PixelFormat entries", e))?;
        let mut formats: Vec<PixelFormat> = Vec::new();
        for name in &names {
            if let Some(f) = pfnc::DeviceFormat::from_name(name) {
                if !formats.contains(&f.pixel) {
                    formats.push(f.pixel);
                }
            }
        }
        self.info.pixel_formats = formats;
        let (lo, hi) = self.bounds(self.exposure)?;
        self.info.exposure_range = (lo * 1e-6, hi * 1e-6);
        self.info.gain_range = self.gain_range()?;
        if self.info.serial.is_empty() {
            self.info.serial = self
                .camera
                .device_serial_number()
                .map(|s| s.to_string())
                .unwrap_or_default();
        }
        tracing::info!(camera = %self.info.id, exposure = self.exposure.name,
            gain = ?self.gain, formats = ?names, "aravis camera ready");
        Ok(())
    }

    fn setup_trigger(&mut self) -> Result<(), CameraError> {
        for needed in ["TriggerMode", "TriggerSource", "TriggerSoftware"] {
            if !self.available(needed) {
                return Err(self.device_error(&format!(
                    "no {needed} feature: software-triggered capture is impossible"
                )));
            }
        }
        if self.available("TriggerSelector") {
            // Only FrameStart may wait for a trigger; an AcquisitionStart
            // trigger left on by a previous client would stall the stream.
            let selectors = self
                .camera
                .dup_available_enumerations_as_strings("TriggerSelector")
                .map_err(|e| self.err("TriggerSelector entries", e))?;
            for selector in selectors.iter().filter(|s| s.as_str() != "FrameStart") {
                self.set_string("TriggerSelector", selector)?;
                self.set_string("TriggerMode", "Off")?;
            }
            if !selectors.iter().any(|s| s.as_str() == "FrameStart") {
                return Err(self.device_error("TriggerSelector has no FrameStart entry"));
            }
            self.set_string("TriggerSelector", "FrameStart")?;
        }
        self.set_string("TriggerMode", "On")?;
        self.set_string("TriggerSource", "Software")
    }

    /// Read any feature as a string (for diagnostics and vendor features).
    pub fn feature_value(&self, name: &str) -> Result<String, CameraError> {
        let node = self.feature_node(name)?;
        node.value_as_string()
            .map(|s| s.to_string())
            .map_err(|e| self.err(name, e))
    }

    /// Set any feature from a string, e.g. a vendor-specific one. The
    /// capture invariants assume trigger features are left as `prepare`
    /// set them.
    pub fn set_feature_value(&mut self, name: &str, value: &str) -> Result<(), CameraError> {
        let node = self.feature_node(name)?;
        node.set_value_from_string(value)
            .map_err(|e| self.err(&format!("{name}={value}"), e))
    }

    fn feature_node(&self, name: &str) -> Result<aravis::GcFeatureNode, CameraError> {
        self.device
            .feature(name)
            .and_then(|n| n.downcast::<aravis::GcFeatureNode>().ok())
            .ok_or_else(|| self.device_error(&format!("no feature {name:?}")))
    }

    fn available(&self, name: &str) -> bool {
        self.camera.is_feature_available(name).unwrap_or(false)
    }

    fn node_is_float(&self, name: &str) -> bool {
        self.device
            .feature(name)
            .is_some_and(|n| n.is::<aravis::GcFloat>())
    }

    fn node_is_integer(&self, name: &str) -> bool {
        self.device
            .feature(name)
            .is_some_and(|n| n.is::<aravis::GcInteger>())
    }

    fn num_feature(&self, names: &[&'static str]) -> Option<NumFeature> {
        names
            .iter()
            .filter(|n| self.available(n))
            .find_map(|&name| {
                if self.node_is_float(name) {
                    Some(NumFeature {
                        name,
                        integer: false,
                    })
                } else if self.node_is_integer(name) {
                    Some(NumFeature {
                        name,
                        integer: true,
                    })
                } else {
                    None
                }
            })
    }

    fn gain_feature(&self) -> Option<GainFeature> {
        let f = self.num_feature(&["Gain", "GainRaw"])?;
        if f.integer {
            return Some(GainFeature::Raw(f));
        }
        let unit = self
            .device
            .feature(f.name)
            .and_then(|n| n.dynamic_cast::<aravis::GcFloat>().ok())
            .and_then(|g| g.unit())
            .map(|u| u.to_lowercase())
            .unwrap_or_default();
        Some(if matches!(unit.as_str(), "x" | "times" | "factor") {
            GainFeature::Linear(f)
        } else {
            GainFeature::Db(f)
        })
    }

    fn gain_range(&self) -> Result<(f64, f64), CameraError> {
        Ok(match self.gain {
            None => (1.0, 1.0),
            Some(GainFeature::Db(f)) => {
                let (lo, hi) = self.bounds(f)?;
                (db_to_linear(lo), db_to_linear(hi))
            }
            Some(GainFeature::Linear(f)) => self.bounds(f)?,
            Some(GainFeature::Raw(f)) => match self.options.gain_raw_scale {
                GainRawScale::Unknown => (1.0, 1.0),
                GainRawScale::DbPerStep {
                    db_per_step,
                    raw_at_unity,
                } => {
                    let (lo, hi) = self.bounds(f)?;
                    let a = db_to_linear((lo - raw_at_unity as f64) * db_per_step);
                    let b = db_to_linear((hi - raw_at_unity as f64) * db_per_step);
                    (a.min(b), a.max(b))
                }
            },
        })
    }

    fn bounds(&self, f: NumFeature) -> Result<(f64, f64), CameraError> {
        if f.integer {
            self.camera
                .integer_bounds(f.name)
                .map(|(lo, hi)| (lo as f64, hi as f64))
        } else {
            self.camera.float_bounds(f.name)
        }
        .map_err(|e| self.err(&format!("{} bounds", f.name), e))
    }

    /// Check `value` against the feature's range, set it, and return what
    /// the camera reads back.
    fn set_number(
        &self,
        f: NumFeature,
        what: &'static str,
        value: f64,
        shown: &dyn Fn(f64) -> String,
    ) -> Result<f64, CameraError> {
        let (lo, hi) = self.bounds(f)?;
        let value = if f.integer { value.round() } else { value };
        if !(value >= lo && value <= hi) {
            return Err(CameraError::OutOfRange {
                camera: self.info.id.clone(),
                what,
                value: shown(value),
                range: format!("{}..={} ({})", shown(lo), shown(hi), f.name),
            });
        }
        if f.integer {
            self.camera
                .set_integer(f.name, value as i64)
                .and_then(|_| self.camera.integer(f.name))
                .map(|v| v as f64)
        } else {
            self.camera
                .set_float(f.name, value)
                .and_then(|_| self.camera.float(f.name))
        }
        .map_err(|e| self.err(&format!("{}={value}", f.name), e))
    }

    fn set_string(&self, feature: &str, value: &str) -> Result<(), CameraError> {
        self.camera
            .set_string(feature, value)
            .map_err(|e| self.err(&format!("{feature}={value}"), e))
    }

    fn set_enum_if_present(&self, feature: &str, entry: &str) -> Result<(), CameraError> {
        if !self.available(feature) {
            return Ok(());
        }
        let entries = self
            .camera
            .dup_available_enumerations_as_strings(feature)
            .map_err(|e| self.err(&format!("{feature} entries"), e))?;
        if entries.iter().any(|e| e.as_str() == entry) {
            self.set_string(feature, entry)?;
        }
        Ok(())
    }

    fn device_error(&self, why: &str) -> CameraError {
        CameraError::Device {
            camera: self.info.id.clone(),
            why: why.to_string(),
        }
    }

    fn disconnected(&self, why: String) -> CameraError {
        self.lost.store(true, Ordering::SeqCst);
        CameraError::Disconnected {
            camera: self.info.id.clone(),
            why,
        }
    }

    fn check_lost(&self) -> Result<(), CameraError> {
        if self.lost.load(Ordering::SeqCst) {
            Err(CameraError::Disconnected {
                camera: self.info.id.clone(),
                why: "control-lost (no heartbeat reply)".into(),
            })
        } else {
            Ok(())
        }
    }

    /// Map a libaravis error; a control channel that stops answering is a
    /// disconnection, not a device fault.
    fn err(&self, context: &str, e: glib::Error) -> CameraError {
        let no_reply = e.matches(aravis::DeviceError::Timeout)
            || e.matches(aravis::DeviceError::NotConnected)
            || e.matches(aravis::DeviceError::TransferError)
            || e.message().to_lowercase().contains("timeout");
        if self.lost.load(Ordering::SeqCst) || no_reply {
            self.disconnected(format!("{context}: {e}"))
        } else {
            CameraError::Device {
                camera: self.info.id.clone(),
                why: format!("{context}: {e}"),
            }
        }
    }

    fn stop_stream(&mut self) {
        if let Some(stream) = self.stream.take() {
            if !self.lost.load(Ordering::SeqCst) {
                if let Err(e) = self.camera.stop_acquisition() {
                    tracing::warn!(camera = %self.info.id, "AcquisitionStop failed: {e}");
                }
            }
            drop(stream);
        }
    }

    fn start_stream(&mut self) -> Result<(), CameraError> {
        let payload = self
            .camera
            .payload()
            .map_err(|e| self.err("PayloadSize", e))?;
        let stream = self
            .camera
            .create_stream()
            .map_err(|e| self.err("create stream", e))?;
        if let Some(gv) = stream.downcast_ref::<aravis::GvStream>() {
            // The kernel's default receive buffer (~200 KiB) is smaller than
            // a large frame: about half of them then arrive with missing
            // packets. `Auto` sizes it to the payload, which for a small ROI
            // is far *smaller* than the default and times out every other
            // frame on loopback. So: at least one payload, at least 1 MiB
            // (the kernel caps it at net.core.rmem_max).
            gv.set_socket_buffer(aravis::GvStreamSocketBuffer::Fixed);
            gv.set_socket_buffer_size(i32::try_from(payload).unwrap_or(i32::MAX).max(1 << 20));
        }
        for _ in 0..self.options.n_buffers.max(2) {
            stream.push_buffer(aravis::Buffer::new_allocate(payload as usize));
        }
        self.camera
            .start_acquisition()
            .map_err(|e| self.err("AcquisitionStart", e))?;
        self.stream = Some(stream);
        self.last_frame_id = None;
        Ok(())
    }

    fn configure_format(&mut self, wanted: PixelFormat) -> Result<pfnc::DeviceFormat, CameraError> {
        let names = self
            .camera
            .dup_available_pixel_formats_as_strings()
            .map_err(|e| self.err("PixelFormat entries", e))?;
        let chosen = pfnc::DeviceFormat::candidates(wanted)
            .into_iter()
            .find(|c| names.iter().any(|n| n.as_str() == c.name));
        let Some(format) = chosen else {
            return Err(CameraError::UnsupportedFormat {
                camera: self.info.id.clone(),
                format: format!("{wanted:?}"),
                why: format!(
                    "camera offers {}",
                    names
                        .iter()
                        .map(|n| n.as_str())
                        .collect::<Vec<_>>()
                        .join(", ")
                ),
            });
        };
        self.camera
            .set_pixel_format_from_string(format.name)
            .map_err(|e| self.err(&format!("PixelFormat={}", format.name), e))?;
        Ok(format)
    }

    fn configure_binning(&mut self, binning: u32) -> Result<(), CameraError> {
        let has = self.camera.is_binning_available().unwrap_or(false);
        if !has {
            if binning != 1 {
                return Err(CameraError::OutOfRange {
                    camera: self.info.id.clone(),
                    what: "binning",
                    value: binning.to_string(),
                    range: "1..=1 (no BinningHorizontal/BinningVertical)".into(),
                });
            }
            return Ok(());
        }
        let (xlo, xhi) = self
            .camera
            .x_binning_bounds()
            .map_err(|e| self.err("BinningHorizontal bounds", e))?;
        let (ylo, yhi) = self
            .camera
            .y_binning_bounds()
            .map_err(|e| self.err("BinningVertical bounds", e))?;
        let lo = xlo.max(ylo).max(1);
        let hi = xhi.min(yhi);
        let b = i32::try_from(binning).unwrap_or(i32::MAX);
        if b < lo || b > hi {
            return Err(CameraError::OutOfRange {
                camera: self.info.id.clone(),
                what: "binning",
                value: binning.to_string(),
                range: format!("{lo}..={hi}"),
            });
        }
        self.camera
            .set_binning(b, b)
            .map_err(|e| self.err(&format!("binning {b}x{b}"), e))
    }

    /// ROI in pixels after binning (GenICam's Width/Height/Offset units).
    fn configure_roi(&mut self, roi: Option<crate::image::Rect>) -> Result<(), CameraError> {
        // Offsets first, or the width/height maxima shrink by the old offset.
        for offset in ["OffsetX", "OffsetY"] {
            if self.available(offset) {
                self.camera
                    .set_integer(offset, 0)
                    .map_err(|e| self.err(&format!("{offset}=0"), e))?;
            }
        }
        let (_, wmax) = self
            .camera
            .width_bounds()
            .map_err(|e| self.err("Width bounds", e))?;
        let (_, hmax) = self
            .camera
            .height_bounds()
            .map_err(|e| self.err("Height bounds", e))?;
        let (wmax, hmax) = (wmax.max(0) as usize, hmax.max(0) as usize);
        let rect = roi.unwrap_or(crate::image::Rect::new(0, 0, wmax, hmax));
        let shown = format!("{}x{}+{}+{}", rect.width, rect.height, rect.x, rect.y);
        if !rect.fits_in(wmax, hmax) {
            return Err(CameraError::OutOfRange {
                camera: self.info.id.clone(),
                what: "roi",
                value: shown,
                range: format!("inside {wmax}x{hmax} (after binning)"),
            });
        }
        let step = |r: Result<i32, glib::Error>| r.unwrap_or(1).max(1) as usize;
        let steps = [
            ("width", rect.width, step(self.camera.width_increment())),
            ("height", rect.height, step(self.camera.height_increment())),
            ("x offset", rect.x, step(self.camera.x_offset_increment())),
            ("y offset", rect.y, step(self.camera.y_offset_increment())),
        ];
        for (name, v, inc) in steps {
            if v % inc != 0 {
                return Err(CameraError::OutOfRange {
                    camera: self.info.id.clone(),
                    what: "roi",
                    value: shown,
                    range: format!("{name} a multiple of {inc}"),
                });
            }
        }
        let int = |v: usize| i32::try_from(v).unwrap_or(i32::MAX);
        self.camera
            .set_region(int(rect.x), int(rect.y), int(rect.width), int(rect.height))
            .map_err(|e| self.err(&format!("region {shown}"), e))
    }

    fn configure_gain(&mut self, gain: f64) -> Result<f64, CameraError> {
        let out_of_range = |range: String| CameraError::OutOfRange {
            camera: self.info.id.clone(),
            what: "gain",
            value: gain.to_string(),
            range,
        };
        if !(gain.is_finite() && gain > 0.0) {
            return Err(out_of_range("a positive linear factor".into()));
        }
        let db_shown = |v: f64| format!("{v} dB");
        let plain = |v: f64| v.to_string();
        match self.gain {
            None if (gain - 1.0).abs() < 1e-9 => Ok(1.0),
            None => Err(out_of_range(
                "1 (camera has no Gain or GainRaw feature)".into(),
            )),
            Some(GainFeature::Db(f)) => {
                let db = self.set_number(f, "gain", linear_to_db(gain), &db_shown)?;
                Ok(db_to_linear(db))
            }
            Some(GainFeature::Linear(f)) => self.set_number(f, "gain", gain, &plain),
            Some(GainFeature::Raw(f)) => match self.options.gain_raw_scale {
                GainRawScale::Unknown => {
                    if (gain - 1.0).abs() > 1e-9 {
                        return Err(out_of_range(format!(
                            "1 ({} has no known dB scale; set AravisOptions::gain_raw_scale)",
                            f.name
                        )));
                    }
                    let (lo, _) = self.bounds(f)?;
                    self.set_number(f, "gain", lo, &plain)?;
                    Ok(1.0)
                }
                GainRawScale::DbPerStep {
                    db_per_step,
                    raw_at_unity,
                } => {
                    let raw = raw_at_unity as f64 + linear_to_db(gain) / db_per_step;
                    let (lo, hi) = self.bounds(f)?;
                    if !(raw.round() >= lo && raw.round() <= hi) {
                        let (a, b) = self.gain_range()?;
                        return Err(out_of_range(format!(
                            "{a}..={b} ({} {lo}..={hi} at {db_per_step} dB/step)",
                            f.name
                        )));
                    }
                    let got = self.set_number(f, "gain", raw, &plain)?;
                    Ok(db_to_linear((got - raw_at_unity as f64) * db_per_step))
                }
            },
        }
    }

    fn configure_black_level(&mut self, level: f64) -> Result<(), CameraError> {
        let f = self
            .num_feature(&["BlackLevel", "BlackLevelRaw"])
            .ok_or_else(|| {
                self.device_error(&format!(
                    "black level {level} requested but the camera has no BlackLevel or \
                     BlackLevelRaw feature"
                ))
            })?;
        self.set_enum_if_present("BlackLevelSelector", "All")?;
        self.set_number(f, "black level", level, &|v| v.to_string())
            .map(|_| ())
    }

    /// Set the exposure if it changed; returns whether it did.
    fn apply_exposure(&mut self, exposure_s: f64) -> Result<bool, CameraError> {
        let us = exposure_s * 1e6;
        if !(us.is_finite() && us > 0.0) {
            return Err(CameraError::OutOfRange {
                camera: self.info.id.clone(),
                what: "exposure",
                value: format!("{exposure_s} s"),
                range: "a positive duration".into(),
            });
        }
        let wanted = if self.exposure.integer {
            us.round()
        } else {
            us
        };
        if self.exposure_us == Some(wanted) {
            return Ok(false);
        }
        let f = self.exposure;
        let got = self.set_number(f, "exposure", wanted, &|v| format!("{} s", v * 1e-6))?;
        // Cache the request, not the quantised read-back, so the next
        // identical request is recognised as unchanged.
        self.exposure_us = Some(wanted);
        self.exposure_readback_us = got;
        Ok(true)
    }

    fn flush(&self, stream: &aravis::Stream) -> usize {
        let mut n = 0;
        // Bounded: a free-running camera refills buffers while we drain.
        while n < 4 * self.options.n_buffers.max(2) {
            match stream.try_pop_buffer() {
                Some(b) => {
                    stream.push_buffer(b);
                    n += 1;
                }
                None => break,
            }
        }
        n
    }

    /// Trigger until one complete, fresh frame arrives.
    fn trigger_frame(
        &mut self,
        exposure_s: f64,
        not_before_ns: &mut Option<u64>,
    ) -> Result<(aravis::Buffer, u32), CameraError> {
        let stream = self.stream.clone().ok_or_else(|| {
            self.device_error(
                "not configured: call configure() (and let it succeed) before capture()",
            )
        })?;
        let attempts = self.options.max_attempts.max(1);
        let wait = Duration::from_secs_f64(exposure_s) + self.options.frame_timeout_margin;
        let mut failed = 0;
        let mut last_failure = String::new();
        while failed < attempts {
            self.check_lost()?;
            let trigger_ns = now_ns();
            self.camera
                .execute_command("TriggerSoftware")
                .map_err(|e| self.err("TriggerSoftware", e))?;
            // A retry's frame may be the late frame of an earlier trigger of
            // this same capture: still exposed after the call began.
            let fresh_after = *not_before_ns.get_or_insert(trigger_ns);
            let deadline = Instant::now() + wait;
            loop {
                self.check_lost()?;
                let left = deadline.saturating_duration_since(Instant::now());
                if left.is_zero() {
                    failed += 1;
                    last_failure =
                        format!("no buffer within {} ms of the trigger", wait.as_millis());
                    break;
                }
                let slice = left.min(POP_SLICE);
                let Some(buffer) = stream.timeout_pop_buffer(slice.as_micros() as u64) else {
                    continue;
                };
                let arrived = buffer.system_timestamp();
                let id = buffer.frame_id();
                let stale = (arrived != 0 && arrived < fresh_after)
                    || self
                        .last_frame_id
                        .is_some_and(|last| !frame_id_is_newer(id, last));
                if stale {
                    tracing::debug!(camera = %self.info.id, frame_id = id, "stale frame discarded");
                    stream.push_buffer(buffer);
                    continue;
                }
                let status = buffer.status();
                if status != aravis::BufferStatus::Success {
                    tracing::warn!(camera = %self.info.id, frame_id = id, ?status, "bad buffer, retrying");
                    last_failure = format!("buffer status {status:?} (frame id {id})");
                    stream.push_buffer(buffer);
                    failed += 1;
                    break;
                }
                self.last_frame_id = Some(id);
                return Ok((buffer, failed));
            }
        }
        Err(CameraError::NoFrame {
            camera: self.info.id.clone(),
            attempts: failed,
            why: last_failure,
        })
    }

    fn to_frame(
        &self,
        buffer: &aravis::Buffer,
        exposure_s: f64,
        failed: u32,
    ) -> Result<RawFrame, CameraError> {
        let active = self.active.as_ref().ok_or_else(|| {
            self.device_error(
                "not configured: call configure() (and let it succeed) before capture()",
            )
        })?;
        if buffer.payload_type() != aravis::BufferPayloadType::Image {
            return Err(self.device_error(&format!(
                "frame {} carries {:?}, not an image",
                buffer.frame_id(),
                buffer.payload_type()
            )));
        }
        let code = buffer.image_pixel_format().raw();
        if code != active.format_code {
            return Err(self.device_error(&format!(
                "frame {} has pixel format 0x{code:08x}, configured {} (0x{:08x})",
                buffer.frame_id(),
                active.format.name,
                active.format_code
            )));
        }
        let width = buffer.image_width().max(0) as usize;
        let height = buffer.image_height().max(0) as usize;
        let (x_padding, _) = buffer.image_padding();
        let data = buffer.image_data();
        let pixels = active
            .format
            .unpack(&data, width, height, x_padding.max(0) as usize)
            .map_err(|why| self.device_error(&format!("frame {}: {why}", buffer.frame_id())))?;
        let arrived = buffer.system_timestamp();
        let host_time = if arrived == 0 {
            chrono::Utc::now()
        } else {
            chrono::DateTime::from_timestamp_nanos(i64::try_from(arrived).unwrap_or(i64::MAX))
        };
        Ok(RawFrame {
            width,
            height,
            format: active.format.pixel,
            pixels,
            meta: FrameMeta {
                frame_id: buffer.frame_id(),
                exposure_requested_s: exposure_s,
                exposure_s: self.exposure_readback_us * 1e-6,
                gain: active.gain,
                device_timestamp_ns: buffer.timestamp(),
                host_time,
                status: if failed == 0 {
                    FrameStatus::Ok
                } else {
                    FrameStatus::Retried {
                        failed_attempts: failed,
                    }
                },
            },
        })
    }
}

impl Camera for AravisCamera {
    fn info(&self) -> &CameraInfo {
        &self.info
    }

    fn configure(&mut self, settings: &CameraSettings) -> Result<(), CameraError> {
        let _span = tracing::info_span!("aravis_configure", camera = %self.info.id).entered();
        self.check_lost()?;
        self.stop_stream();
        self.active = None;
        let format = self.configure_format(settings.pixel_format)?;
        self.configure_binning(settings.binning)?;
        self.configure_roi(settings.roi)?;
        let gain = self.configure_gain(settings.gain)?;
        if let Some(level) = settings.black_level {
            self.configure_black_level(level)?;
        }
        let format_code = self
            .camera
            .pixel_format()
            .map_err(|e| self.err("PixelFormat", e))?
            .raw();
        self.start_stream()?;
        self.active = Some(Active {
            format,
            format_code,
            gain,
        });
        Ok(())
    }

    fn capture(&mut self, exposure_s: f64) -> Result<RawFrame, CameraError> {
        let _span = tracing::debug_span!("frame", camera = %self.info.id, exposure_s).entered();
        self.check_lost()?;
        if self.active.is_none() {
            return Err(self.device_error(
                "not configured: call configure() (and let it succeed) before capture()",
            ));
        }
        let changed = self.apply_exposure(exposure_s)?;
        if let Some(stream) = &self.stream {
            let flushed = self.flush(stream);
            if flushed > 0 {
                tracing::debug!(camera = %self.info.id, flushed, "queued buffers flushed");
            }
        }
        if changed {
            for _ in 0..self.options.dummy_frames_after_exposure_change {
                let (buffer, _) = self.trigger_frame(exposure_s, &mut None)?;
                if let Some(stream) = &self.stream {
                    stream.push_buffer(buffer);
                }
            }
        }
        let (buffer, failed) = self.trigger_frame(exposure_s, &mut None)?;
        let frame = self.to_frame(&buffer, exposure_s, failed);
        if let Some(stream) = &self.stream {
            stream.push_buffer(buffer);
        }
        frame
    }
}

impl Drop for AravisCamera {
    fn drop(&mut self) {
        if let Some(handler) = self.lost_handler.take() {
            self.device.disconnect(handler);
        }
        if self.lost.load(Ordering::SeqCst) {
            // Finalising a lost GigE device waits out its heartbeat and
            // control-channel timeouts (~7 s). Hand the last references to a
            // thread so the owner can report the loss (and reconnect) now.
            let (stream, camera, device) =
                (self.stream.take(), self.camera.clone(), self.device.clone());
            let spawned = std::thread::Builder::new()
                .name("aravis-teardown".into())
                .spawn(move || {
                    drop(stream);
                    drop(camera);
                    drop(device);
                });
            if let Err(e) = spawned {
                tracing::warn!(camera = %self.info.id, "teardown thread: {e}");
            }
        } else {
            self.stop_stream();
        }
    }
}

fn now_ns() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map(|d| d.as_nanos() as u64)
        .unwrap_or(0)
}

fn db_to_linear(db: f64) -> f64 {
    10f64.powf(db / 20.0)
}

fn linear_to_db(gain: f64) -> f64 {
    20.0 * gain.log10()
}

/// GenICam Pixel Format Naming Convention: the device formats the scan can
/// unpack into right-aligned `u16` samples.
mod pfnc {
    use super::{BayerPattern, PixelFormat};

    /// How samples sit in the buffer.
    #[derive(Clone, Copy, Debug, PartialEq, Eq)]
    pub enum Packing {
        /// One byte per sample.
        U8,
        /// One little-endian 16-bit word per sample, right-aligned.
        U16,
        /// GigE Vision `Mono12Packed`: two samples in three bytes, the
        /// high 8 bits of each in bytes 0 and 2, both low nibbles in byte 1
        /// (first sample low nibble in bits 0..4).
        Gev12Packed,
        /// PFNC `Mono12p`: a little-endian bit stream, 12 bits per sample.
        Pfnc12p,
    }

    #[derive(Clone, Copy, Debug, PartialEq, Eq)]
    pub struct DeviceFormat {
        pub name: &'static str,
        pub pixel: PixelFormat,
        pub packing: Packing,
    }

    use BayerPattern::{Bggr, Gbrg, Grbg, Rggb};
    use Packing::{Gev12Packed, Pfnc12p, U16, U8};

    /// (name, Bayer pattern or `None` for mono, bits, packing). Within one
    /// pixel format, unpacked comes before packed (no bit shuffling) and PFNC
    /// names before legacy GigE Vision ones.
    #[rustfmt::skip]
    const FORMATS: &[(&str, Option<BayerPattern>, u8, Packing)] = &[
        ("Mono8", None, 8, U8),
        ("Mono10", None, 10, U16),
        ("Mono12", None, 12, U16),
        ("Mono12p", None, 12, Pfnc12p),
        ("Mono12Packed", None, 12, Gev12Packed),
        ("Mono14", None, 14, U16),
        ("Mono16", None, 16, U16),
        ("BayerRG8", Some(Rggb), 8, U8),
        ("BayerRG10", Some(Rggb), 10, U16),
        ("BayerRG12", Some(Rggb), 12, U16),
        ("BayerRG12p", Some(Rggb), 12, Pfnc12p),
        ("BayerRG12Packed", Some(Rggb), 12, Gev12Packed),
        ("BayerRG16", Some(Rggb), 16, U16),
        ("BayerGR8", Some(Grbg), 8, U8),
        ("BayerGR10", Some(Grbg), 10, U16),
        ("BayerGR12", Some(Grbg), 12, U16),
        ("BayerGR12p", Some(Grbg), 12, Pfnc12p),
        ("BayerGR12Packed", Some(Grbg), 12, Gev12Packed),
        ("BayerGR16", Some(Grbg), 16, U16),
        ("BayerGB8", Some(Gbrg), 8, U8),
        ("BayerGB10", Some(Gbrg), 10, U16),
        ("BayerGB12", Some(Gbrg), 12, U16),
        ("BayerGB12p", Some(Gbrg), 12, Pfnc12p),
        ("BayerGB12Packed", Some(Gbrg), 12, Gev12Packed),
        ("BayerGB16", Some(Gbrg), 16, U16),
        ("BayerBG8", Some(Bggr), 8, U8),
        ("BayerBG10", Some(Bggr), 10, U16),
        ("BayerBG12", Some(Bggr), 12, U16),
        ("BayerBG12p", Some(Bggr), 12, Pfnc12p),
        ("BayerBG12Packed", Some(Bggr), 12, Gev12Packed),
        ("BayerBG16", Some(Bggr), 16, U16),
    ];

    fn all() -> impl Iterator<Item = DeviceFormat> {
        FORMATS
            .iter()
            .map(|&(name, bayer, bits, packing)| DeviceFormat {
                name,
                pixel: match bayer {
                    None => PixelFormat::Mono { bits },
                    Some(pattern) => PixelFormat::Bayer { pattern, bits },
                },
                packing,
            })
    }

    impl DeviceFormat {
        pub fn from_name(name: &str) -> Option<DeviceFormat> {
            all().find(|f| f.name == name)
        }

        /// Device formats that deliver `pixel`, best first.
        pub fn candidates(pixel: PixelFormat) -> Vec<DeviceFormat> {
            all().filter(|f| f.pixel == pixel).collect()
        }

        fn bits_per_sample(&self) -> usize {
            match self.packing {
                Packing::U8 => 8,
                Packing::U16 => 16,
                Packing::Gev12Packed | Packing::Pfnc12p => 12,
            }
        }

        /// Unpack `width * height` samples; `x_padding` bytes end each row
        /// (unpacked formats only: packed formats run across rows).
        pub fn unpack(
            &self,
            data: &[u8],
            width: usize,
            height: usize,
            x_padding: usize,
        ) -> Result<Vec<u16>, String> {
            let n = width * height;
            let packed = matches!(self.packing, Packing::Gev12Packed | Packing::Pfnc12p);
            if packed && x_padding != 0 {
                return Err(format!(
                    "{} with {x_padding} bytes of row padding is not supported",
                    self.name
                ));
            }
            let row = (width * self.bits_per_sample()).div_ceil(8);
            let stride = row + x_padding;
            let needed = if packed {
                (n * 12).div_ceil(8)
            } else if height == 0 {
                0
            } else {
                stride * (height - 1) + row
            };
            if data.len() < needed {
                return Err(format!(
                    "{} {width}x{height} needs {needed} bytes, buffer has {}",
                    self.name,
                    data.len()
                ));
            }
            let mask = self.pixel.max_value();
            let mut out = Vec::with_capacity(n);
            match self.packing {
                Packing::U8 => {
                    for y in 0..height {
                        let line = &data[y * stride..y * stride + row];
                        out.extend(line.iter().map(|&b| u16::from(b)));
                    }
                }
                Packing::U16 => {
                    for y in 0..height {
                        let line = &data[y * stride..y * stride + row];
                        out.extend(
                            line.chunks_exact(2)
                                .map(|w| u16::from_le_bytes([w[0], w[1]]) & mask),
                        );
                    }
                }
                Packing::Gev12Packed => {
                    for i in 0..n {
                        let g = &data[(i / 2) * 3..];
                        let v = if i % 2 == 0 {
                            (u16::from(g[0]) << 4) | (u16::from(g[1]) & 0x0F)
                        } else {
                            (u16::from(g[2]) << 4) | (u16::from(g[1]) >> 4)
                        };
                        out.push(v);
                    }
                }
                Packing::Pfnc12p => {
                    for i in 0..n {
                        let g = &data[(i / 2) * 3..];
                        let v = if i % 2 == 0 {
                            u16::from(g[0]) | ((u16::from(g[1]) & 0x0F) << 8)
                        } else {
                            (u16::from(g[1]) >> 4) | (u16::from(g[2]) << 4)
                        };
                        out.push(v);
                    }
                }
            }
            Ok(out)
        }
    }

    #[cfg(test)]
    mod tests {
        use super::*;

        fn fmt(name: &str) -> DeviceFormat {
            DeviceFormat::from_name(name).unwrap()
        }

        #[test]
        fn mono8_with_row_padding() {
            let data = [1, 2, 3, 0xEE, 4, 5, 6, 0xEE];
            assert_eq!(
                fmt("Mono8").unpack(&data, 3, 2, 1).unwrap(),
                vec![1, 2, 3, 4, 5, 6]
            );
        }

        #[test]
        fn mono16_is_little_endian() {
            let data = [0x34, 0x12, 0xFF, 0xFF];
            assert_eq!(
                fmt("Mono16").unpack(&data, 2, 1, 0).unwrap(),
                vec![0x1234, 0xFFFF]
            );
        }

        #[test]
        fn mono12_unpacked_masks_to_twelve_bits() {
            let data = [0xFF, 0x0F, 0x23, 0xF1];
            assert_eq!(
                fmt("Mono12").unpack(&data, 2, 1, 0).unwrap(),
                vec![4095, 0x123]
            );
        }

        #[test]
        fn gev_mono12_packed() {
            // Samples 0xABC and 0x123: byte0 = 0xAB, byte1 = 0x3C (p1 low
            // nibble 3 in the high half, p0 low nibble C in the low half),
            // byte2 = 0x12. Third sample 0xFFF alone in a trailing group.
            let data = [0xAB, 0x3C, 0x12, 0xFF, 0x0F];
            assert_eq!(
                fmt("Mono12Packed").unpack(&data, 3, 1, 0).unwrap(),
                vec![0xABC, 0x123, 0xFFF]
            );
        }

        #[test]
        fn pfnc_mono12p() {
            // 0xABC then 0x123 as a little-endian 24-bit stream: 0x123ABC.
            let data = [0xBC, 0x3A, 0x12];
            assert_eq!(
                fmt("Mono12p").unpack(&data, 2, 1, 0).unwrap(),
                vec![0xABC, 0x123]
            );
        }

        #[test]
        fn packed_formats_run_across_rows() {
            // 3x2 Mono12p: six samples in nine bytes, no row break.
            let s = [1u16, 2, 3, 4000, 5, 4095];
            let mut data = Vec::new();
            for p in s.chunks(2) {
                let bits = u32::from(p[0]) | (u32::from(p[1]) << 12);
                data.extend_from_slice(&bits.to_le_bytes()[..3]);
            }
            assert_eq!(fmt("Mono12p").unpack(&data, 3, 2, 0).unwrap(), s.to_vec());
        }

        #[test]
        fn short_buffer_names_sizes() {
            let err = fmt("Mono16").unpack(&[0; 7], 2, 2, 0).unwrap_err();
            assert!(err.contains("needs 8 bytes, buffer has 7"), "{err}");
        }

        #[test]
        fn bayer_names_map_to_patterns() {
            assert_eq!(
                fmt("BayerGB8").pixel,
                PixelFormat::Bayer {
                    pattern: BayerPattern::Gbrg,
                    bits: 8
                }
            );
            assert_eq!(
                fmt("BayerBG12p").pixel,
                PixelFormat::Bayer {
                    pattern: BayerPattern::Bggr,
                    bits: 12
                }
            );
            assert!(DeviceFormat::from_name("RGB8").is_none());
        }

        #[test]
        fn unpacked_candidates_come_first() {
            let c = DeviceFormat::candidates(PixelFormat::Mono { bits: 12 });
            let names: Vec<_> = c.iter().map(|f| f.name).collect();
            assert_eq!(names, vec!["Mono12", "Mono12p", "Mono12Packed"]);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn frame_ids_wrap_like_gev_block_ids() {
        assert!(frame_id_is_newer(5, 4));
        assert!(!frame_id_is_newer(4, 4));
        assert!(!frame_id_is_newer(3, 4));
        assert!(frame_id_is_newer(1, 65535));
        assert!(!frame_id_is_newer(1, 1_000_000));
    }

    #[test]
    fn gain_db_conversion() {
        assert!((db_to_linear(20.0) - 10.0).abs() < 1e-12);
        assert!((db_to_linear(6.0) - 1.995_262_314_968_879_5).abs() < 1e-12);
        assert!((linear_to_db(2.0) - 6.020_599_913_279_624).abs() < 1e-12);
        assert_eq!(db_to_linear(0.0), 1.0);
    }
}
