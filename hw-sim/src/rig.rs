//! The simulated rig: scene, projector optics, sensor, clock and faults,
//! behind one capture call.
//!
//! Scene radiance is computed once per distinct projector image (a small
//! cache keyed by content hash, confirmed byte for byte) and only sensor
//! noise is drawn per frame.
//!
//! Noise is deterministic: the stream of a frame is keyed by the rig's seed,
//! the target, the projector image's content, exposure, gain, read-out
//! settings and how many complete frames of that same key this rig has
//! delivered before. A resumed scan on a fresh rig with the same seed
//! therefore gets the same noise for the frames it still needs, and a
//! frame retried after a fault gets the noise the fault-free frame would
//! have had.

use std::collections::HashMap;
use std::sync::{Arc, Mutex, MutexGuard, OnceLock};

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::clock::SimClock;
use crate::faults::FaultPlan;
use crate::geometry::{Homography, Rect};
use crate::optics::{IrradianceMap, ProjectorOptics, Region};
use crate::raster::{content_hash, splitmix, GreyRaster, ProjectorView};
use crate::scene::{MaterialTransport, Plate, Scene, Target, Translucent};
use crate::sensor::{digitise, Cfa, SensorConfig, SensorSettings};

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RigConfig {
    /// Seeds sensor noise (and nothing else: the scene is explicit).
    pub seed: u64,
    pub model: String,
    pub serial: String,
    pub sensor: SensorConfig,
    pub projector: ProjectorOptics,
    pub scene: Scene,
    /// Faults active from the start (see `Rig::set_faults`).
    pub faults: FaultPlan,
}

impl Default for RigConfig {
    /// A 640x480 monochrome camera looking at the middle of a 1280x800
    /// projector: the projector rectangle (480, 240, 320, 320) lands on the
    /// camera rectangle (192, 112, 256, 256), turned by 0.4°.
    fn default() -> Self {
        let mut cfg = RigConfig {
            seed: 1,
            model: "hw-sim rig".into(),
            serial: "SIM0001".into(),
            sensor: SensorConfig {
                width: 640,
                height: 480,
                cfa: None,
                cfa_response: [0.7, 1.0, 0.55],
                bit_depths: vec![8, 12, 16],
                full_well_e: 10_000.0,
                read_noise_e: 3.0,
                dark_current_e_per_s: 2.0,
                electrons_per_s_per_radiance: 45_000.0,
                vignetting: 0.04,
                exposure_range_s: (1e-5, 10.0),
                exposure_step_s: 1e-5,
                gain_range: (1.0, 16.0),
                readout_s: 0.02,
            },
            projector: ProjectorOptics {
                width: 1280,
                height: 800,
                gamma: 2.2,
                black_leakage: 0.01,
                peak_irradiance: 1.0,
                falloff: 0.08,
                defocus_sigma_px: 0.6,
                supersampling: 4,
                camera_to_projector: Homography::identity(),
            },
            scene: Scene {
                plate: Plate {
                    albedo: 0.95,
                    nonuniformity: 0.003,
                    period_px: 400.0,
                },
                material: Translucent::demo(1, (128.0, 48.0, 384.0, 384.0), 7),
            },
            faults: FaultPlan::none(),
        };
        cfg.map_pattern_region(
            Rect::new(192, 112, 256, 256),
            Rect::new(480, 240, 320, 320),
            0.4,
        );
        cfg
    }
}

impl RigConfig {
    /// Aim the rig: camera rectangle `camera` (sensor pixels) sees projector
    /// rectangle `projector`, turned by `rotation_deg` about its centre.
    pub fn map_pattern_region(&mut self, camera: Rect, projector: Rect, rotation_deg: f64) {
        let f = |r: Rect| (r.x as f64, r.y as f64, r.width as f64, r.height as f64);
        let scale = Homography::rect_to_rect(f(camera), f(projector));
        let cx = camera.x as f64 + camera.width as f64 / 2.0;
        let cy = camera.y as f64 + camera.height as f64 / 2.0;
        self.projector.camera_to_projector =
            scale.after(&Homography::rotation_about(rotation_deg, cx, cy));
    }

    pub fn validate(&self) -> Result<(), RigError> {
        self.sensor
            .validate()
            .and_then(|_| self.projector.validate())
            .and_then(|_| self.scene.material.validate())
            .and_then(|_| self.faults.validate())
            .and_then(|_| {
                let p = &self.scene.plate;
                if p.albedo.is_finite()
                    && p.albedo > 0.0
                    && (0.0..1.0).contains(&p.nonuniformity)
                    && p.period_px > 0.0
                {
                    Ok(())
                } else {
                    Err(format!(
                        "scene.plate {p:?}: albedo > 0, nonuniformity in [0, 1), period_px > 0"
                    ))
                }
            })
            .map_err(RigError::Config)
    }
}

/// How the buffer arrived.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum BufferStatus {
    Complete,
    /// Packets were lost: some rows are zero.
    MissingPackets,
}

#[derive(Clone, Debug, PartialEq)]
pub struct Frame {
    /// Device frame counter: one per trigger, strictly increasing.
    pub frame_id: u64,
    pub width: usize,
    pub height: usize,
    pub bits: u8,
    pub cfa: Option<Cfa>,
    pub pixels: Vec<u16>,
    pub exposure_requested_s: f64,
    /// Exposure the sensor applied.
    pub exposure_s: f64,
    pub gain: f64,
    pub black_level_dn: f64,
    /// Rig clock at the start of the exposure, nanoseconds.
    pub timestamp_ns: u64,
    pub status: BufferStatus,
}

#[derive(Debug, thiserror::Error)]
pub enum RigError {
    #[error("simulated camera {serial} is disconnected (dropped off after trigger {after})")]
    Disconnected { serial: String, after: u64 },
    #[error(
        "simulated camera {serial}: no buffer within the {timeout_s} s timeout (frame {frame_id})"
    )]
    Timeout {
        serial: String,
        frame_id: u64,
        timeout_s: f64,
    },
    #[error("simulated camera {serial}: exposure {requested_s} s is outside {min_s}..={max_s} s")]
    Exposure {
        serial: String,
        requested_s: f64,
        min_s: f64,
        max_s: f64,
    },
    #[error("cannot read what the projector shows: {0}")]
    Projector(String),
    #[error("projector image is {got_w}x{got_h} but the rig's projector is {want_w}x{want_h}")]
    ProjectorSize {
        got_w: usize,
        got_h: usize,
        want_w: usize,
        want_h: usize,
    },
    #[error("rig configuration: {0}")]
    Config(String),
}

/// Ground truth over the configured ROI, unbinned, per spectral band.
#[derive(Clone, Debug, PartialEq)]
pub struct Truth {
    pub roi: Rect,
    /// Row-major `roi.width * roi.height` values per band.
    pub bands: Vec<Vec<f32>>,
}

/// The scene's radiance components under one projector image, over the
/// configured ROI. For the plate, `direct` is its reflection and
/// `subsurface` is zero.
#[derive(Clone, Debug, PartialEq)]
pub struct SceneTruth {
    pub roi: Rect,
    pub irradiance: Vec<f32>,
    pub direct: Vec<Vec<f32>>,
    pub subsurface: Vec<Vec<f32>>,
}

/// Per-ROI precomputation.
struct Geometry {
    settings: SensorSettings,
    roi: Region,
    /// Projector sampling over the ROI (plate) and over the ROI grown by the
    /// kernel radius (material), built on first use.
    roi_map: OnceLock<IrradianceMap>,
    input_map: OnceLock<IrradianceMap>,
    transport: OnceLock<MaterialTransport>,
    plate: Vec<f32>,
    /// `κ V(x) c_b(x)` per band over the ROI: how much of band b's radiance
    /// the pixel turns into electrons per second.
    band_weights: Vec<Vec<f32>>,
}

impl Geometry {
    fn new(cfg: &RigConfig, settings: SensorSettings) -> Self {
        let r = settings.roi;
        let roi = Region {
            x0: r.x as i64,
            y0: r.y as i64,
            width: r.width,
            height: r.height,
        };
        let plate = (0..roi.len())
            .map(|i| {
                let (x, y) = roi.centre(i);
                cfg.scene.plate.albedo_at(x, y) as f32
            })
            .collect();
        let bands = cfg.scene.material.bands();
        let s = &cfg.sensor;
        let band_weights = (0..bands)
            .map(|b| {
                (0..roi.len())
                    .map(|i| {
                        let x = r.x + i % r.width;
                        let y = r.y + i / r.width;
                        let c = match (s.cfa, bands) {
                            (None, n) => 1.0 / n as f64,
                            (Some(cfa), 1) => s.cfa_response[cfa.colour_at(x, y)],
                            (Some(cfa), _) => {
                                let col = cfa.colour_at(x, y);
                                if col == b {
                                    s.cfa_response[col]
                                } else {
                                    0.0
                                }
                            }
                        };
                        (s.electrons_per_s_per_radiance * s.vignette(x, y) * c) as f32
                    })
                    .collect()
            })
            .collect();
        Geometry {
            roi_map: OnceLock::new(),
            input_map: OnceLock::new(),
            settings,
            roi,
            transport: OnceLock::new(),
            plate,
            band_weights,
        }
    }

    fn transport(&self, t: &Translucent) -> &MaterialTransport {
        self.transport
            .get_or_init(|| MaterialTransport::new(t, self.roi))
    }

    fn truth(&self, cfg: &RigConfig, target: Target, raster: &GreyRaster) -> SceneTruth {
        let bands = cfg.scene.material.bands();
        let (e_roi, direct, subsurface) = match target {
            Target::Plate => {
                let e_roi = self
                    .roi_map
                    .get_or_init(|| IrradianceMap::new(&cfg.projector, self.roi))
                    .irradiance(raster);
                let direct = self.plate.iter().zip(&e_roi).map(|(a, e)| a * e).collect();
                (
                    e_roi,
                    vec![direct; bands],
                    vec![vec![0.0; self.roi.len()]; bands],
                )
            }
            Target::Material => {
                let t = self.transport(&cfg.scene.material);
                let input = t.input_region();
                let e_input = self
                    .input_map
                    .get_or_init(|| IrradianceMap::new(&cfg.projector, input))
                    .irradiance(raster);
                (
                    input.crop(&e_input, &self.roi),
                    t.direct(&e_input),
                    t.subsurface(&e_input),
                )
            }
        };
        SceneTruth {
            roi: self.settings.roi,
            irradiance: e_roi,
            direct,
            subsurface,
        }
    }

    /// Electrons per second per unbinned pixel, binned to the output grid.
    fn rate(&self, truth: &SceneTruth) -> Vec<f32> {
        let n = self.roi.len();
        let mut q = vec![0f32; n];
        for (b, w) in self.band_weights.iter().enumerate() {
            for i in 0..n {
                q[i] += w[i] * (truth.direct[b][i] + truth.subsurface[b][i]);
            }
        }
        let bin = self.settings.binning;
        if bin == 1 {
            return q;
        }
        let (w, h) = (self.roi.width / bin, self.roi.height / bin);
        let inv = 1.0 / (bin * bin) as f32;
        let mut out = vec![0f32; w * h];
        for y in 0..h * bin {
            for x in 0..w * bin {
                out[(y / bin) * w + x / bin] += q[y * self.roi.width + x] * inv;
            }
        }
        out
    }
}

struct CacheEntry {
    target: Target,
    hash: u128,
    raster: GreyRaster,
    rate: Arc<Vec<f32>>,
}

const CACHE_ENTRIES: usize = 6;

struct State {
    settings: SensorSettings,
    geometry: Option<Arc<Geometry>>,
    target: Target,
    faults: FaultPlan,
    triggers: u64,
    next_frame_id: u64,
    connected: bool,
    dropped_at: u64,
    delivered: HashMap<u64, u32>,
    cache: Vec<CacheEntry>,
}

struct Shared {
    config: RigConfig,
    clock: SimClock,
    state: Mutex<State>,
}

/// A handle on one simulated rig; clones share it (the camera side, the
/// test or demo that swaps plate and material, and fault injection).
#[derive(Clone)]
pub struct Rig {
    shared: Arc<Shared>,
}

impl std::fmt::Debug for Rig {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Rig")
            .field("serial", &self.shared.config.serial)
            .finish()
    }
}

fn mix(parts: &[u64]) -> u64 {
    parts
        .iter()
        .fold(0x5EED_0F5C_477E_7500_u64, |h, &p| splitmix(h ^ p))
}

impl Rig {
    pub fn new(config: RigConfig, clock: SimClock) -> Result<Rig, RigError> {
        config.validate()?;
        let state = State {
            settings: config.sensor.default_settings(),
            geometry: None,
            target: Target::Material,
            faults: config.faults.clone(),
            triggers: 0,
            next_frame_id: 1,
            connected: true,
            dropped_at: 0,
            delivered: HashMap::new(),
            cache: Vec::new(),
        };
        Ok(Rig {
            shared: Arc::new(Shared {
                config,
                clock,
                state: Mutex::new(state),
            }),
        })
    }

    pub fn config(&self) -> &RigConfig {
        &self.shared.config
    }

    pub fn clock(&self) -> &SimClock {
        &self.shared.clock
    }

    fn state(&self) -> MutexGuard<'_, State> {
        // A panic while holding the lock leaves plain data behind; carry on.
        self.shared.state.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// Put the plate or the material in front of the camera.
    pub fn set_target(&self, target: Target) {
        self.state().target = target;
    }

    pub fn target(&self) -> Target {
        self.state().target
    }

    pub fn settings(&self) -> SensorSettings {
        self.state().settings.clone()
    }

    /// Apply read-out settings (ROI, binning, bit depth, gain, black level).
    pub fn configure(&self, settings: SensorSettings) -> Result<(), RigError> {
        self.shared
            .config
            .sensor
            .validate_settings(&settings)
            .map_err(RigError::Config)?;
        let mut st = self.state();
        if st.settings.roi != settings.roi || st.settings.binning != settings.binning {
            st.geometry = None;
            st.cache.clear();
        }
        st.settings = settings;
        Ok(())
    }

    /// Install a fault plan; trigger numbering restarts at 0.
    pub fn set_faults(&self, plan: FaultPlan) -> Result<(), RigError> {
        plan.validate().map_err(RigError::Config)?;
        let mut st = self.state();
        st.faults = plan;
        st.triggers = 0;
        Ok(())
    }

    /// Plug the camera back in; a pending `disconnect_after` is removed.
    pub fn reconnect(&self) {
        let mut st = self.state();
        st.connected = true;
        st.faults.disconnect_after = None;
    }

    pub fn is_connected(&self) -> bool {
        self.state().connected
    }

    fn geometry(&self, st: &mut State) -> Arc<Geometry> {
        if let Some(g) = &st.geometry {
            return g.clone();
        }
        let g = Arc::new(Geometry::new(&self.shared.config, st.settings.clone()));
        st.geometry = Some(g.clone());
        g
    }

    fn current_geometry(&self) -> Arc<Geometry> {
        let mut st = self.state();
        self.geometry(&mut st)
    }

    fn check_raster(&self, raster: &GreyRaster) -> Result<(), RigError> {
        let p = &self.shared.config.projector;
        if raster.width != p.width || raster.height != p.height || !raster.is_consistent() {
            return Err(RigError::ProjectorSize {
                got_w: raster.width,
                got_h: raster.height,
                want_w: p.width,
                want_h: p.height,
            });
        }
        Ok(())
    }

    /// Electron rate map for a raster, from the cache or computed, and the
    /// raster's content hash. A raster found in the cache takes its entry's
    /// hash: the same content has the same hash, and a bracket shows each
    /// image for several frames, so most frames compare instead of hashing.
    fn rate(
        &self,
        geometry: &Arc<Geometry>,
        target: Target,
        raster: &GreyRaster,
    ) -> (Arc<Vec<f32>>, u128) {
        {
            let mut st = self.state();
            let still_current = st
                .geometry
                .as_ref()
                .is_some_and(|g| Arc::ptr_eq(g, geometry));
            if still_current {
                if let Some(pos) = st
                    .cache
                    .iter()
                    .position(|e| e.target == target && e.raster == *raster)
                {
                    let e = st.cache.remove(pos);
                    let found = (e.rate.clone(), e.hash);
                    st.cache.insert(0, e);
                    return found;
                }
            }
        }
        let hash = content_hash(raster.width, raster.height, &raster.data);
        let truth = geometry.truth(&self.shared.config, target, raster);
        let rate = Arc::new(geometry.rate(&truth));
        let mut st = self.state();
        if st
            .geometry
            .as_ref()
            .is_some_and(|g| Arc::ptr_eq(g, geometry))
        {
            st.cache.insert(
                0,
                CacheEntry {
                    target,
                    hash,
                    raster: raster.clone(),
                    rate: rate.clone(),
                },
            );
            st.cache.truncate(CACHE_ENTRIES);
        }
        (rate, hash)
    }

    /// Trigger one exposure of `exposure_s` and wait for its buffer, at most
    /// `timeout_s` after the trigger. The projector is sampled through `view`
    /// when the exposure starts (after this call began).
    pub fn capture(
        &self,
        view: &dyn ProjectorView,
        exposure_s: f64,
        timeout_s: f64,
    ) -> Result<Frame, RigError> {
        let cfg = &self.shared.config;
        let clock = &self.shared.clock;
        let exposure = cfg
            .sensor
            .quantise_exposure(exposure_s)
            .ok_or(RigError::Exposure {
                serial: cfg.serial.clone(),
                requested_s: exposure_s,
                min_s: cfg.sensor.exposure_range_s.0,
                max_s: cfg.sensor.exposure_range_s.1,
            })?;
        let (fate, frame_id, geometry, settings, target) = {
            let mut st = self.state();
            let n = st.triggers;
            st.triggers += 1;
            let fate = st.faults.fate(n);
            if fate.disconnect && st.connected {
                st.connected = false;
                st.dropped_at = n;
            }
            if !st.connected {
                let (detect, after) = (st.faults.disconnect_detect_s, st.dropped_at);
                drop(st);
                clock.sleep_s(detect);
                return Err(RigError::Disconnected {
                    serial: cfg.serial.clone(),
                    after,
                });
            }
            let id = st.next_frame_id;
            st.next_frame_id += 1;
            let g = self.geometry(&mut st);
            (fate, id, g, st.settings.clone(), st.target)
        };
        let timestamp_ns = u64::try_from(clock.now().as_nanos()).unwrap_or(u64::MAX);
        let raster = view.projector_image().map_err(RigError::Projector)?;
        self.check_raster(&raster)?;
        let (rate, hash) = self.rate(&geometry, target, &raster);
        let arrival = exposure + cfg.sensor.readout_s + fate.extra_delay_s;
        if fate.missing || arrival > timeout_s {
            clock.sleep_s(timeout_s);
            return Err(RigError::Timeout {
                serial: cfg.serial.clone(),
                frame_id,
                timeout_s,
            });
        }
        clock.sleep_s(arrival);
        let key = mix(&[
            cfg.seed,
            target as u64,
            hash as u64,
            (hash >> 64) as u64,
            exposure.to_bits(),
            settings.gain.to_bits(),
            settings.black_level_dn.to_bits(),
            settings.bits as u64,
            settings.binning as u64,
            settings.roi.x as u64,
            settings.roi.y as u64,
            settings.roi.width as u64,
            settings.roi.height as u64,
        ]);
        let occurrence = if fate.corrupt {
            // Garbage gets its own stream and does not use up the key.
            u64::MAX - frame_id
        } else {
            let mut st = self.state();
            let c = st.delivered.entry(key).or_insert(0);
            let o = *c;
            *c += 1;
            o as u64
        };
        let mut rng = ChaCha8Rng::seed_from_u64(mix(&[key, occurrence]));
        let mut pixels = digitise(&cfg.sensor, &settings, &rate, exposure, &mut rng);
        let width = settings.roi.width / settings.binning;
        let height = settings.roi.height / settings.binning;
        let status = if fate.corrupt {
            let band = (height / 8).max(1);
            let start = rng.random_range(0..height.saturating_sub(band).max(1));
            pixels[start * width..(start + band).min(height) * width].fill(0);
            BufferStatus::MissingPackets
        } else {
            BufferStatus::Complete
        };
        Ok(Frame {
            frame_id,
            width,
            height,
            bits: settings.bits,
            cfa: cfg.sensor.cfa,
            pixels,
            exposure_requested_s: exposure_s,
            exposure_s: exposure,
            gain: settings.gain,
            black_level_dn: settings.black_level_dn,
            timestamp_ns,
            status,
        })
    }

    /// Subsurface radiance of the material under unit irradiance everywhere
    /// (everything within the kernel radius of the ROI is lit), over the
    /// configured ROI. Relighting an estimate with `Ê ≡ 1` predicts this.
    pub fn truth_uniform(&self) -> Truth {
        self.truth_under(&|_, _| 1.0)
    }

    /// Subsurface radiance of the material under irradiance `e(x, y)`
    /// (sensor coordinates, evaluated at pixel centres), over the ROI.
    pub fn truth_under(&self, e: &dyn Fn(f64, f64) -> f64) -> Truth {
        let g = self.current_geometry();
        let t = g.transport(&self.shared.config.scene.material);
        let input = t.input_region();
        let irr: Vec<f32> = (0..input.len())
            .map(|i| {
                let (x, y) = input.centre(i);
                e(x, y) as f32
            })
            .collect();
        Truth {
            roi: g.settings.roi,
            bands: t.subsurface(&irr),
        }
    }

    /// Irradiance, direct and subsurface radiance of the current target
    /// under a projector image, over the ROI (before the sensor).
    pub fn truth_for_raster(&self, raster: &GreyRaster) -> Result<SceneTruth, RigError> {
        self.check_raster(raster)?;
        let (g, target) = {
            let mut st = self.state();
            (self.geometry(&mut st), st.target)
        };
        Ok(g.truth(&self.shared.config, target, raster))
    }

    /// Material fractions `α_m` over the ROI, one plane per material.
    pub fn material_fractions(&self) -> Vec<Vec<f32>> {
        let g = self.current_geometry();
        let t = &self.shared.config.scene.material;
        let mut out = vec![Vec::with_capacity(g.roi.len()); t.materials.len()];
        for i in 0..g.roi.len() {
            let (x, y) = g.roi.centre(i);
            for (m, f) in t
                .layout
                .fractions(x, y, t.materials.len())
                .into_iter()
                .enumerate()
            {
                out[m].push(f as f32);
            }
        }
        out
    }
}
