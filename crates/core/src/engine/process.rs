//! From recorded frames to results: HDR merge, separation and estimation,
//! and how their outputs are stored in a session.
//!
//! The live pipeline ([`super::capture`]) and `scatterscan replay` both go
//! through [`Processor`] and [`estimate_into`], so an unchanged session
//! replays to bit-identical images and figures: the HDR merge, separation
//! and estimator are deterministic, raw frames are stored losslessly, and
//! f32 planes round-trip through OpenEXR exactly.

use super::job::{EstimationProgress, FitStage};
use super::plan::Plan;
use super::reference;
use super::request::EstimatorParams;
use crate::camera::RawFrame;
use crate::config::EstimatorInput;
use crate::estimator::sss::{default_ksize, write_sss, SssError};
use crate::estimator::{self, ChannelData, EstimateError, HeldOut, ScatteringModel};
use crate::hdr::{self, Channel, HdrChannel, HdrError, HdrImage, PixelState, SensorModel};
use crate::image::{Plane, Rect};
use crate::patterns::{self, PatternId};
use crate::preview::{self, PreviewError};
use crate::separation::{self, Separated, SeparationError};
use crate::session::{self, ImageWriter, Planes, Session, SessionError, SessionWriter};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use serde_json::{json, Value};
use std::collections::HashMap;

/// Deterministic estimation figures (replay compares these).
pub const SUMMARY_FILE: &str = "results/estimate.json";
/// Per-Gaussian weight maps, channels `w<h>.<C>` (h from 0, widest first).
pub const WEIGHTS_FILE: &str = "results/weights.exr";
/// Wall times of the run that produced the results (differs between runs).
pub const TIMING_FILE: &str = "results/timing.json";
/// The estimate as a LinSSS `.sss` file (the authors' real-time renderer;
/// layout in [`crate::estimator::sss`]).
pub const SSS_FILE: &str = "results/estimate.sss";
/// The estimate's previews (8-bit sRGB PNGs, `crate::preview`).
pub const PREVIEW_DIR: &str = "results/preview";
/// What each preview shows, its unit and the value shown as white.
pub const PREVIEW_SCALES_FILE: &str = "results/preview/scales.json";

#[derive(Debug, thiserror::Error)]
pub enum ProcessError {
    #[error("HDR merge of {pattern:?}: {source}")]
    Hdr { pattern: String, source: HdrError },
    #[error("separation of {pattern:?}: {source}")]
    Separation {
        pattern: String,
        source: SeparationError,
    },
    #[error("estimation: {0}")]
    Estimate(#[from] EstimateError),
    #[error("LinSSS export: {0}")]
    Sss(#[from] SssError),
    #[error(transparent)]
    Session(#[from] SessionError),
    #[error("estimate previews: {0}")]
    Preview(#[from] PreviewError),
    #[error("session {session}: {why}")]
    Input { session: String, why: String },
    #[error("relighting channel {channel}: {source}")]
    Relight {
        channel: String,
        source: estimator::relight::RelightError,
    },
    #[error("the light has {lights} colour planes; an estimate of channels {channels} takes one plane (every channel) or one per channel")]
    LightChannels { lights: usize, channels: String },
}

/// The colour channels of a pixel format, as HDR and separated images name them.
fn channel_by_name(name: &str) -> Option<Channel> {
    match name {
        "Y" => Some(Channel::Y),
        "R" => Some(Channel::R),
        "G" => Some(Channel::G),
        "B" => Some(Channel::B),
        _ => None,
    }
}

/// An HDR image as session planes: radiance (`Y` or `R,G,B`), `valid`,
/// `count` and `variance.<C>` (infinite where invalid).
pub fn hdr_planes(img: &HdrImage) -> Vec<(String, Plane<f32>)> {
    let mut out = Vec::new();
    let first = img.channels.first();
    for c in &img.channels {
        out.push((c.channel.name().to_string(), c.radiance.clone()));
    }
    if let Some(first) = first {
        // A pixel is valid when every channel is.
        let valid = Plane::from_fn(img.width, img.height, |x, y| {
            if img.channels.iter().all(|c| c.is_valid(x, y)) {
                1.0
            } else {
                0.0
            }
        });
        out.push((session::channels::VALID.to_string(), valid));
        out.push((
            session::channels::COUNT.to_string(),
            first.usable.map(f32::from),
        ));
    }
    for c in &img.channels {
        out.push((format!("variance.{}", c.channel.name()), c.variance.clone()));
    }
    out
}

/// An HDR image read from a session (captured or built by hand): radiance
/// channels, `valid` (absent: all valid), `count` and `variance.*` where
/// present.
pub fn hdr_from_planes(planes: &Planes, bracket_len: usize) -> HdrImage {
    let names: Vec<String> = planes.names().map(str::to_string).collect();
    let colour: Vec<Channel> = if names.iter().any(|n| n == "R") {
        vec![Channel::R, Channel::G, Channel::B]
    } else {
        vec![Channel::Y]
    };
    let mut width = 0;
    let mut height = 0;
    let channels = colour
        .into_iter()
        .filter_map(|ch| {
            let radiance = planes.get(ch.name())?.clone();
            width = radiance.width;
            height = radiance.height;
            let valid = planes.get(session::channels::VALID);
            let state = Plane::from_fn(radiance.width, radiance.height, |x, y| match valid {
                Some(v) if v.get(x, y) != 1.0 => PixelState::Saturated,
                _ => PixelState::Ok,
            });
            let usable = match planes.get(session::channels::COUNT) {
                Some(c) => c.map(|v| v as u8),
                None => Plane::filled(radiance.width, radiance.height, bracket_len.min(255) as u8),
            };
            let variance = planes
                .get(&format!("variance.{}", ch.name()))
                .cloned()
                .unwrap_or_else(|| Plane::filled(radiance.width, radiance.height, 1.0));
            Some(HdrChannel {
                channel: ch,
                radiance,
                variance,
                usable,
                state,
            })
        })
        .collect();
    HdrImage {
        width,
        height,
        channels,
    }
}

/// A separation as session planes: `global.<C>`, `direct.<C>`, `valid`.
pub fn separated_planes(sep: &Separated) -> Vec<(String, Plane<f32>)> {
    let mut out = Vec::new();
    for c in &sep.channels {
        out.push((format!("global.{}", c.channel.name()), c.global.clone()));
        out.push((format!("direct.{}", c.channel.name()), c.direct.clone()));
    }
    let valid = Plane::from_fn(sep.width, sep.height, |x, y| {
        if sep.channels.iter().all(|c| c.valid.get(x, y)) {
            1.0
        } else {
            0.0
        }
    });
    out.push((session::channels::VALID.to_string(), valid));
    out
}

fn as_refs(planes: &[(String, Plane<f32>)]) -> Vec<(&str, &Plane<f32>)> {
    planes.iter().map(|(n, p)| (n.as_str(), p)).collect()
}

/// The sensor model a session's frames are merged with.
pub fn sensor_model(session: &Session) -> Result<SensorModel, ProcessError> {
    Ok(session
        .rig()
        .sensor_model_as::<SensorModel>(&session.dir().join(session::MANIFEST_FILE))?)
}

/// What [`Processor`] reports it stored: a pattern's HDR image.
pub const STORED_HDR: &str = "hdr";
/// What [`Processor`] reports it stored: an estimation pattern's separated
/// image.
pub const STORED_SEPARATED: &str = "separation";

/// Turns brackets into HDR images and, group by group, separated images,
/// storing each as it is made. Holds the dark bracket and the HDR images of
/// separation groups that are not complete yet.
pub struct Processor {
    plan: Plan,
    images: ImageWriter,
    /// The session as processing found it, opened once: what earlier runs
    /// left (the dark bracket, HDR images of partly captured groups). What
    /// this processor adds it keeps itself (`dark`, `pending`).
    session: Session,
    /// What raw brackets are merged with; `None` where only HDR images come
    /// in (a session built from HDR or separated images needs none).
    sensor: Option<SensorModel>,
    dark: Option<Vec<RawFrame>>,
    pending: HashMap<PatternId, HdrImage>,
}

impl Processor {
    /// `session` is the session being written, as it stands before this
    /// run's first frame.
    pub fn new(
        plan: Plan,
        images: ImageWriter,
        session: &Session,
    ) -> Result<Processor, ProcessError> {
        let sensor = sensor_model(session)?;
        Ok(Processor::with_sensor(plan, images, session, Some(sensor)))
    }

    /// As [`Processor::new`], with the sensor model given (read from another
    /// session, or `None` where no raw bracket will be added: then
    /// [`Processor::add`] is an error and [`Processor::add_hdr`] works).
    pub fn with_sensor(
        plan: Plan,
        images: ImageWriter,
        session: &Session,
        sensor: Option<SensorModel>,
    ) -> Processor {
        Processor {
            sensor,
            plan,
            images,
            session: session.clone(),
            dark: None,
            pending: HashMap::new(),
        }
    }

    /// The dark bracket: taken in this run (given to [`Processor::add`]
    /// first, as the plan starts with it), else recorded by an earlier one.
    /// Its frames come in the order of the dark pattern's exposures.
    fn dark(&mut self) -> Result<&[RawFrame], ProcessError> {
        if self.dark.is_none() {
            let frames = self
                .plan
                .bracket_of(&self.plan.dark)
                .iter()
                .map(|&k| self.session.read_raw(&self.plan.dark.to_string(), k))
                .collect::<Result<Vec<_>, _>>()?;
            self.dark = Some(frames);
        }
        Ok(self.dark.as_deref().unwrap_or(&[]))
    }

    /// The dark frames of the exposures `pattern` takes, in its order.
    fn dark_for(&mut self, pattern: &PatternId) -> Result<Vec<RawFrame>, ProcessError> {
        let plan = self.plan.clone();
        let dark_exposures = plan.bracket_of(&plan.dark);
        let dark = self.dark()?;
        Ok(plan
            .bracket_of(pattern)
            .iter()
            .filter_map(|k| dark_exposures.iter().position(|d| d == k))
            .filter_map(|i| dark.get(i).cloned())
            .collect())
    }

    /// Merge the full bracket of `pattern` (and separate its group when it
    /// completes one). Returns what was stored: `(pattern, STORED_HDR)`,
    /// `(estimation pattern, STORED_SEPARATED)`.
    pub fn add(
        &mut self,
        pattern: &PatternId,
        frames: Vec<RawFrame>,
    ) -> Result<Vec<(String, &'static str)>, ProcessError> {
        if *pattern == self.plan.dark {
            self.dark = Some(frames);
            return Ok(Vec::new());
        }
        let Some(sensor) = self.sensor.clone() else {
            return Err(ProcessError::Input {
                session: self.session.dir().display().to_string(),
                why: format!(
                    "raw bracket of {pattern}: no sensor model to merge it with (rig.sensor_model)"
                ),
            });
        };
        let dark = self.dark_for(pattern)?;
        let img =
            hdr::merge(&frames, Some(&dark), &sensor).map_err(|source| ProcessError::Hdr {
                pattern: pattern.to_string(),
                source,
            })?;
        self.add_hdr(pattern, img, true)
    }

    /// Take an HDR image (merged here, or read from a hand-built session),
    /// store it when `store`, and separate its group when complete.
    pub fn add_hdr(
        &mut self,
        pattern: &PatternId,
        img: HdrImage,
        store: bool,
    ) -> Result<Vec<(String, &'static str)>, ProcessError> {
        let mut done = Vec::new();
        if store {
            let planes = hdr_planes(&img);
            self.images
                .write_hdr(&pattern.to_string(), &as_refs(&planes))?;
            done.push((pattern.to_string(), STORED_HDR));
        }
        let Some(group) = self.plan.group_of(pattern).cloned() else {
            return Ok(done);
        };
        self.pending.insert(*pattern, img);
        let have = group
            .shifts
            .iter()
            .filter(|s| self.pending.contains_key(*s))
            .count();
        // A shift not merged in this run was merged by an earlier one.
        let complete = have == 4
            || group
                .shifts
                .iter()
                .all(|s| self.pending.contains_key(s) || self.session.has_hdr(&s.to_string()));
        if !complete {
            return Ok(done);
        }
        let mut four = Vec::with_capacity(4);
        for s in &group.shifts {
            match self.pending.remove(s) {
                Some(img) => four.push(img),
                None => four.push(hdr_from_planes(
                    &self.session.read_hdr(&s.to_string())?,
                    self.plan.bracket_of(s).len(),
                )),
            }
        }
        // Every HDR image is dark-subtracted (projector black), which already
        // removes the projector's leakage: separating with β > 0 on top would
        // correct it twice (docs/hdr-and-separation.md, "Which β to pass").
        let sep = separation::separate(&four, 0.0).map_err(|source| ProcessError::Separation {
            pattern: group.estimation.to_string(),
            source,
        })?;
        let planes = separated_planes(&sep);
        let estimation = group.estimation.to_string();
        self.images
            .write_separated(&estimation, &as_refs(&planes))?;
        done.push((estimation, STORED_SEPARATED));
        Ok(done)
    }

    /// Process what the session already holds but an earlier run did not
    /// get to (a resume after a crash, a failure or a cancel): brackets
    /// recorded in full without their HDR image, and separation groups whose
    /// four HDR images exist without the separated one. Returns what was
    /// stored, like [`Processor::add`].
    pub fn catch_up(&mut self) -> Result<Vec<(String, &'static str)>, ProcessError> {
        let plan = self.plan.clone();
        let session = self.session.clone();
        let recorded = |p: &PatternId| {
            let name = p.to_string();
            plan.bracket_of(p)
                .iter()
                .all(|&k| session.frame(&name, k).is_some())
        };
        if !recorded(&plan.dark) {
            return Ok(Vec::new());
        }
        let mut done = Vec::new();
        for id in plan.patterns.clone() {
            let p = id.to_string();
            if session.has_hdr(&p) || !recorded(&id) {
                continue;
            }
            let frames = plan
                .bracket_of(&id)
                .iter()
                .map(|&k| session.read_raw(&p, k))
                .collect::<Result<Vec<_>, _>>()?;
            done.extend(self.add(&id, frames)?);
        }
        // `has_hdr` and `has_separated` look at the files, so they see what
        // the loop before just stored.
        for group in self.plan.separation.clone() {
            let Some(last) = group.shifts.last() else {
                continue;
            };
            if session.has_separated(&group.estimation.to_string())
                || !group.shifts.iter().all(|s| session.has_hdr(&s.to_string()))
            {
                continue;
            }
            let img = hdr_from_planes(
                &session.read_hdr(&last.to_string())?,
                plan.bracket_of(last).len(),
            );
            done.extend(self.add_hdr(last, img, false)?);
        }
        Ok(done)
    }
}

/// Why a reference and a material session cannot be estimated together:
/// the rules a scan applies ([`reference::check`]) against the material's
/// rig.
pub fn check_pair(
    reference: &Session,
    material: &Session,
    input: EstimatorInput,
) -> Result<(), String> {
    let has_hdr = |p: &str| reference.has_hdr(p);
    reference::check(
        &reference::Candidate {
            manifest: reference.manifest(),
            has_hdr: &has_hdr,
        },
        &reference::Use {
            rig: material.rig(),
            bracket: None,
            input: Some(input),
        },
    )
}

/// Estimation figures as stored in [`SUMMARY_FILE`] (deterministic).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ChannelSummary {
    pub channel: String,
    pub sigmas_px: Vec<f64>,
    pub sigmas_mm: Vec<f64>,
    pub rel_residual: f64,
    pub per_pattern_rel_residual: Vec<f64>,
    pub heldout_rel_rmse: Option<f64>,
    pub heldout_patterns: Vec<String>,
    pub iterations: usize,
    pub weight_steps: usize,
    pub stop: String,
    pub pattern_rank: usize,
    /// Objective after each outer iteration (stage, iteration, objective,
    /// relative residual); times are in [`TIMING_FILE`].
    pub trace: Vec<Value>,
}

impl ChannelSummary {
    /// The figures of `e`, the estimate of colour channel `channel`, whose
    /// fit used `patterns` (for the held-out patterns' names).
    fn of(
        e: &estimator::Estimate,
        channel: &str,
        pitch_mm: f64,
        patterns: &[String],
    ) -> ChannelSummary {
        let heldout_patterns = e.heldout.as_ref().map(|h| {
            h.indices
                .iter()
                .filter_map(|&i| patterns.get(i).cloned())
                .collect()
        });
        ChannelSummary {
            channel: channel.to_string(),
            sigmas_px: e.sigmas_px.clone(),
            sigmas_mm: e.sigmas_px.iter().map(|s| s * pitch_mm).collect(),
            rel_residual: e.rel_residual,
            per_pattern_rel_residual: e.per_pattern_rel_residual.clone(),
            heldout_rel_rmse: e.heldout.as_ref().map(|h| h.rel_rmse),
            heldout_patterns: heldout_patterns.unwrap_or_default(),
            iterations: e.iterations,
            weight_steps: e.weight_steps,
            stop: format!("{:?}", e.stop),
            pattern_rank: e.pattern_rank,
            trace: e
                .trace
                .iter()
                .map(|t| {
                    json!({
                        "stage": t.stage, "iteration": t.iteration, "objective": t.objective,
                        "rel_residual": t.rel_residual, "sigmas_px": t.sigmas_px,
                    })
                })
                .collect(),
        }
    }
}

/// The narrowest Gaussian a fit of total images may use, in separation
/// periods: at `P/8` its response at the square waves' fundamental `1/P`
/// is `exp(-2π²/64) = 0.73`, a 27 % contrast with the surface reflection's
/// flat response, so the two stay distinguishable (`docs/estimator.md`,
/// "Total images").
pub const SIGMA_MIN_PER_SEPARATION_PERIOD: f64 = 1.0 / 8.0;

/// The estimator's settings for `params` on an ROI-sized frame whose
/// separation stripes are `period_px` camera pixels apart.
pub fn estimator_config(params: &EstimatorParams, period_px: f64) -> estimator::EstimatorConfig {
    let lib = estimator::EstimatorConfig::default();
    let total = params.input == EstimatorInput::Total;
    estimator::EstimatorConfig {
        gaussians: params.gaussians,
        heldout: held_out_rule(params),
        target_rel_residual: params.target_rel_residual,
        min_progress: params.min_progress,
        max_outer_iterations: params.max_outer_iterations,
        refit_with_held_out: params
            .refit_with_held_out
            .unwrap_or_else(|| crate::config::refit_by_default(params.input)),
        surface_reflection: total,
        foresee_stall: total,
        sigma_min_px: if total {
            lib.sigma_min_px
                .max(SIGMA_MIN_PER_SEPARATION_PERIOD * period_px)
        } else {
            lib.sigma_min_px
        },
        ..lib
    }
}

/// Which of the [`fitted_patterns`] the held-out check of `params` leaves
/// out of its first fit.
fn held_out_rule(params: &EstimatorParams) -> HeldOut {
    match (params.heldout, params.input) {
        (0, _) => HeldOut::None,
        (n, EstimatorInput::Separated) => HeldOut::Spread(n),
        // Whole separation groups: a held-out estimation pattern is then
        // unseen under every shift.
        (n, EstimatorInput::Total) => HeldOut::Indices(
            HeldOut::Spread(n)
                .indices(patterns::estimation_patterns().len())
                .into_iter()
                .flat_map(|e| 4 * e..4 * e + 4)
                .collect(),
        ),
    }
}

/// The estimator's input from a reference and a material session:
/// `Ê_l` = reference HDR / plate albedo and, per fitted pattern, `I_l` =
/// the material's HDR image of the product (total input, 128 patterns) or
/// its separated global light (separated input, the 32 estimation
/// patterns), per colour channel; a pixel counts where every input is
/// valid.
pub struct EstimationInput {
    pub patterns: Vec<String>,
    pub channels: Vec<String>,
    /// Per channel, per pattern.
    pub irradiance: Vec<Vec<Plane<f32>>>,
    pub observed: Vec<Vec<Plane<f32>>>,
    pub valid: Plane<bool>,
}

/// One pattern's irradiance and observed images, one per colour channel.
type PatternPlanes = (Vec<Plane<f32>>, Vec<Plane<f32>>);

impl EstimationInput {
    /// One view per colour channel, as the estimator takes it.
    fn channel_data(&self) -> Vec<ChannelData<'_>> {
        (0..self.channels.len())
            .map(|c| ChannelData {
                irradiance: &self.irradiance[c],
                observed: &self.observed[c],
                valid: Some(&self.valid),
            })
            .collect()
    }

    /// The images of `a` and `b` together in the order of `order` (every
    /// pattern of either, each once), valid where both are.
    fn merged(
        a: EstimationInput,
        b: EstimationInput,
        order: &[String],
    ) -> Result<EstimationInput, String> {
        if a.channels != b.channels {
            return Err(format!(
                "the held-out images have channels {:?}, the others {:?}",
                b.channels, a.channels
            ));
        }
        if (a.valid.width, a.valid.height) != (b.valid.width, b.valid.height) {
            return Err(format!(
                "the held-out images are {}x{}, the others {}x{}",
                b.valid.width, b.valid.height, a.valid.width, a.valid.height
            ));
        }
        let mut by_name: HashMap<String, PatternPlanes> = HashMap::new();
        let mut valid = a.valid;
        for (i, &f) in valid.data.iter_mut().zip(&b.valid.data) {
            *i &= f;
        }
        for input in [
            (a.patterns, a.irradiance, a.observed),
            (b.patterns, b.irradiance, b.observed),
        ] {
            let (names, irradiance, observed) = input;
            let mut irradiance: Vec<_> = irradiance.into_iter().map(Vec::into_iter).collect();
            let mut observed: Vec<_> = observed.into_iter().map(Vec::into_iter).collect();
            for name in names {
                let e = irradiance.iter_mut().filter_map(Iterator::next).collect();
                let i = observed.iter_mut().filter_map(Iterator::next).collect();
                by_name.insert(name, (e, i));
            }
        }
        let channels = a.channels;
        let mut irradiance = vec![Vec::with_capacity(order.len()); channels.len()];
        let mut observed = vec![Vec::with_capacity(order.len()); channels.len()];
        for name in order {
            let (e, i) = by_name
                .remove(name)
                .ok_or_else(|| format!("no image of pattern {name} was read"))?;
            for (c, (e, i)) in e.into_iter().zip(i).enumerate() {
                irradiance[c].push(e);
                observed[c].push(i);
            }
        }
        Ok(EstimationInput {
            patterns: order.to_vec(),
            channels,
            irradiance,
            observed,
            valid,
        })
    }
}

pub fn load_input(
    reference: &Session,
    material: &Session,
    input: EstimatorInput,
) -> Result<EstimationInput, ProcessError> {
    load_patterns(reference, material, input, fitted_patterns(input))
}

/// The patterns an estimate of `input` fits, in the estimator's order.
pub fn fitted_patterns(input: EstimatorInput) -> Vec<String> {
    fitted_ids(input).iter().map(|p| p.to_string()).collect()
}

fn fitted_ids(input: EstimatorInput) -> Vec<PatternId> {
    match input {
        EstimatorInput::Total => patterns::material_sequence(),
        EstimatorInput::Separated => patterns::estimation_sequence(),
    }
}

/// [`load_input`] for the fitted patterns `patterns` only, validity over
/// them alone.
fn load_patterns(
    reference: &Session,
    material: &Session,
    input: EstimatorInput,
    patterns: Vec<String>,
) -> Result<EstimationInput, ProcessError> {
    let albedo = reference.rig().plate_albedo as f32;
    let mut loaded = EstimationInput {
        patterns: Vec::with_capacity(patterns.len()),
        channels: Vec::new(),
        irradiance: Vec::new(),
        observed: Vec::new(),
        valid: Plane::filled(0, 0, false),
    };
    // Files are decoded in parallel, a few per thread at a time, so the
    // planes read but not yet gathered stay a small multiple of the
    // threads' (decoding is most of a load, and one image at a time kept a
    // second core idle). The first failure in pattern order is reported.
    let per_chunk = 2 * rayon::current_num_threads();
    for chunk in patterns.chunks(per_chunk) {
        let read: Vec<Result<(Planes, Observed), ProcessError>> = chunk
            .par_iter()
            .map(|p| Ok((reference.read_hdr(p)?, Observed::read(material, p, input)?)))
            .collect();
        for (p, files) in chunk.iter().zip(read) {
            let (hdr, seen) = files?;
            loaded.push_pattern((reference, material), p, (&hdr, &seen), albedo)?;
        }
    }
    Ok(loaded)
}

impl EstimationInput {
    /// Appends pattern `p`: its light from the reference's image `hdr`, and
    /// the material's image `seen`; the channels must be the earlier
    /// patterns'.
    fn push_pattern(
        &mut self,
        (reference, material): (&Session, &Session),
        p: &str,
        (hdr, seen): (&Planes, &Observed),
        albedo: f32,
    ) -> Result<(), ProcessError> {
        let names: Vec<String> = if hdr.get("R").is_some() {
            vec!["R".into(), "G".into(), "B".into()]
        } else {
            vec!["Y".into()]
        };
        if self.patterns.is_empty() {
            self.irradiance = vec![Vec::new(); names.len()];
            self.observed = vec![Vec::new(); names.len()];
            self.channels = names.clone();
            self.valid = Plane::filled(hdr_width(hdr), hdr_height(hdr), true);
        } else if self.channels != names {
            return Err(input_error(
                reference,
                format!(
                    "hdr/{p}.exr has channels {names:?}, earlier images {:?}",
                    self.channels
                ),
            ));
        }
        for (ci, c) in names.iter().enumerate() {
            let e = hdr
                .get(c)
                .ok_or_else(|| input_error(reference, format!("hdr/{p}.exr lacks channel {c}")))?;
            let g = seen.channel(material, c, (e.width, e.height), p)?;
            self.irradiance[ci].push(e.map(|v| v / albedo));
            self.observed[ci].push(g.clone());
        }
        for planes in [hdr, &seen.planes] {
            and_valid(&mut self.valid, planes);
        }
        self.patterns.push(p.to_string());
        Ok(())
    }
}

fn input_error(s: &Session, why: String) -> ProcessError {
    ProcessError::Input {
        session: s.id().to_string(),
        why,
    }
}

/// The material's image of one fitted pattern: its HDR image (total
/// input) or its separated global light.
struct Observed {
    planes: Planes,
    /// Channel-name prefix of the fitted light (`global.` when separated).
    prefix: &'static str,
    file: String,
}

impl Observed {
    fn read(material: &Session, p: &str, input: EstimatorInput) -> Result<Observed, ProcessError> {
        Ok(match input {
            EstimatorInput::Total => Observed {
                planes: material.read_hdr(p)?,
                prefix: "",
                file: format!("hdr/{p}.exr"),
            },
            EstimatorInput::Separated => Observed {
                planes: material.read_separated(p)?,
                prefix: "global.",
                file: format!("separated/{p}.exr"),
            },
        })
    }

    /// Colour channel `c`, which must be `size` like the reference's
    /// `hdr/<p>.exr`.
    fn channel(
        &self,
        material: &Session,
        c: &str,
        size: (usize, usize),
        p: &str,
    ) -> Result<&Plane<f32>, ProcessError> {
        let (prefix, file) = (self.prefix, &self.file);
        let g = self
            .planes
            .get(&format!("{prefix}{c}"))
            .ok_or_else(|| input_error(material, format!("{file} lacks channel {prefix}{c}")))?;
        if (g.width, g.height) != size {
            return Err(input_error(
                material,
                format!(
                    "{file} is {}x{}, the reference's hdr/{p}.exr {}x{}",
                    g.width, g.height, size.0, size.1
                ),
            ));
        }
        Ok(g)
    }
}

/// Clears in `valid` the pixels `planes` marks invalid.
fn and_valid(valid: &mut Plane<bool>, planes: &Planes) {
    if let Some(m) = planes.get(session::channels::VALID) {
        if (m.width, m.height) == (valid.width, valid.height) {
            for (o, &f) in valid.data.iter_mut().zip(&m.data) {
                *o &= f == 1.0;
            }
        }
    }
}

fn hdr_width(p: &Planes) -> usize {
    p.get("Y").or_else(|| p.get("R")).map_or(0, |x| x.width)
}

fn hdr_height(p: &Planes) -> usize {
    p.get("Y").or_else(|| p.get("R")).map_or(0, |x| x.height)
}

/// Where the reported ROI (`rig.reported_roi`, else all of `rig.roi`) lies
/// in a processed image of `w x h` pixels covering the captured region
/// (`rig.roi`), and the widest margin around it there: the estimator fits
/// the whole image with that margin and reports the ROI. A Bayer sensor's
/// half-resolution images hold the cells the ROI touches.
pub fn reported_in_image(rig: &session::Rig, w: usize, h: usize) -> Result<(Rect, usize), String> {
    let inner = rig.reported_in_frame().ok_or_else(|| {
        format!(
            "rig.reported_roi {:?} does not lie inside rig.roi {:?} (the captured region)",
            rig.reported(),
            rig.roi
        )
    })?;
    let (cw, ch) = (rig.roi.width, rig.roi.height);
    let roi = if (w, h) == (cw, ch) {
        inner
    } else if (w, h) == (cw / 2, ch / 2) && w > 0 && h > 0 {
        let x0 = inner.x / 2;
        let y0 = inner.y / 2;
        let x1 = (inner.x + inner.width).div_ceil(2).min(w);
        let y1 = (inner.y + inner.height).div_ceil(2).min(h);
        Rect::new(x0, y0, x1.saturating_sub(x0), y1.saturating_sub(y0))
    } else {
        return Err(format!(
            "its images are {w}x{h}; rig.roi (the captured region) is {cw}x{ch}"
        ));
    };
    if !roi.fits_in(w, h) {
        return Err(format!(
            "rig.reported_roi {:?} leaves nothing of its {w}x{h} images",
            rig.reported()
        ));
    }
    let margin = roi
        .x
        .max(roi.y)
        .max(w - (roi.x + roi.width))
        .max(h - (roi.y + roi.height));
    Ok((roi, margin))
}

/// The separation stripes' period in camera pixels: the pattern region
/// holds 64 periods and is imaged onto the captured region (`rig.roi`: the
/// reported ROI and its margin), whatever part of it is reported.
pub fn separation_period_px(rig: &session::Rig) -> f64 {
    rig.roi.width.min(rig.roi.height) as f64 / f64::from(patterns::SEPARATION_CYCLES)
}

/// Channel-name prefix of the surface reflectance in [`WEIGHTS_FILE`].
pub const SURFACE_PREFIX: &str = "rho.";
/// Channel-name prefix of the fit's residual map in [`WEIGHTS_FILE`]
/// ([`estimator::Estimate::residual`]).
pub const RESIDUAL_PREFIX: &str = "residual.";

/// The result of one estimation, before it is stored.
pub struct EstimationOutput {
    /// Colour channel of each estimate: `Y`, or `R`, `G`, `B`.
    pub channels: Vec<String>,
    pub summary: Value,
    pub estimates: Vec<estimator::Estimate>,
    pub seconds: f64,
}

/// Estimate from `reference` and `material` with `params` (pure apart from
/// reading the two sessions), telling `observe` each outer iteration:
/// [`fit_held_out`], then [`estimate_from`] what it began, so an estimate
/// begun during a scan ([`super::overlap`]) and one made afterwards are the
/// same, bit for bit.
pub fn estimate(
    reference: &Session,
    material: &Session,
    params: &EstimatorParams,
    memory_limit: Option<u64>,
    observe: &mut dyn FnMut(EstimationProgress),
) -> Result<EstimationOutput, ProcessError> {
    let first = fit_held_out(reference, material, params, memory_limit, observe)?;
    estimate_from(first, reference, material, params, memory_limit, observe)
}

/// The first half of an estimate with a held-out check: the fit without
/// the held-out patterns, from their images alone (validity over them
/// alone), with the images it was made from.
pub struct HeldOutStage {
    input: EstimationInput,
    fits: Vec<estimator::HeldOutFit>,
    seconds: f64,
}

impl HeldOutStage {
    /// The fit's wall time (its images' reading not counted).
    pub fn seconds(&self) -> f64 {
        self.seconds
    }
}

/// The held-out patterns of an estimate with `params`: positions in
/// [`fitted_patterns`].
fn held_out_positions(params: &EstimatorParams) -> Vec<usize> {
    held_out_rule(params).indices(fitted_patterns(params.input).len())
}

/// The captured patterns the held-out check leaves out of the first fit:
/// the held-out products (total input), or the separation groups of the
/// held-out estimation patterns (separated input).
pub fn held_out_captures(params: &EstimatorParams) -> Vec<PatternId> {
    let fitted = fitted_ids(params.input);
    held_out_positions(params)
        .into_iter()
        .flat_map(|i| match fitted[i] {
            PatternId::Estimation(e) => patterns::separation_group(e).to_vec(),
            product => vec![product],
        })
        .collect()
}

/// What [`fit_held_out`] reads of the material: the names and processing
/// stage ([`STORED_HDR`], [`STORED_SEPARATED`]) of every fitted image but
/// the held-out ones'. Empty without a held-out check.
pub fn held_out_fit_needs(params: &EstimatorParams) -> Vec<(String, &'static str)> {
    let held = held_out_positions(params);
    if held.is_empty() {
        return Vec::new();
    }
    let stage = match params.input {
        EstimatorInput::Total => STORED_HDR,
        EstimatorInput::Separated => STORED_SEPARATED,
    };
    fitted_patterns(params.input)
        .into_iter()
        .enumerate()
        .filter(|(i, _)| !held.contains(i))
        .map(|(_, name)| (name, stage))
        .collect()
}

/// The fit without the held-out patterns, from the material's images of
/// every other fitted pattern (the held-out ones need not exist yet);
/// `None` where `params` ask for no held-out check. `memory_limit`: the
/// estimator's [`memory_limit_bytes`](estimator::EstimatorConfig::memory_limit_bytes).
pub fn fit_held_out(
    reference: &Session,
    material: &Session,
    params: &EstimatorParams,
    memory_limit: Option<u64>,
    observe: &mut dyn FnMut(EstimationProgress),
) -> Result<Option<HeldOutStage>, ProcessError> {
    check_pair(reference, material, params.input).map_err(|why| input_error(material, why))?;
    let needs = held_out_fit_needs(params);
    if needs.is_empty() {
        return Ok(None);
    }
    let all = fitted_patterns(params.input).len();
    let used = needs.into_iter().map(|(name, _)| name).collect();
    let input = load_patterns(reference, material, params.input, used)?;
    let (roi, cfg) = fit_settings(material, params, &input, memory_limit)?;
    let started = std::time::Instant::now();
    let fits = estimator::fit_held_out_channels(
        &input.channel_data(),
        all,
        roi,
        &cfg,
        &mut progress(&input.channels, &cfg, observe),
    )?;
    Ok(Some(HeldOutStage {
        input,
        fits,
        seconds: started.elapsed().as_secs_f64(),
    }))
}

/// The estimate `first` began (or, without a held-out check, the whole
/// of it): the held-out images read, the check on them, and the evaluation
/// (after a refit, where configured) on every fitted pattern.
pub fn estimate_from(
    first: Option<HeldOutStage>,
    reference: &Session,
    material: &Session,
    params: &EstimatorParams,
    memory_limit: Option<u64>,
    observe: &mut dyn FnMut(EstimationProgress),
) -> Result<EstimationOutput, ProcessError> {
    check_pair(reference, material, params.input).map_err(|why| input_error(material, why))?;
    let started = std::time::Instant::now();
    let (input, first) = match first {
        Some(first) => {
            let held = held_out_positions(params);
            let names = fitted_patterns(params.input);
            let rest = held.iter().map(|&i| names[i].clone()).collect();
            let rest = load_patterns(reference, material, params.input, rest)?;
            let input = EstimationInput::merged(first.input, rest, &names)
                .map_err(|why| input_error(material, why))?;
            (input, Some((first.fits, first.seconds)))
        }
        None => (load_input(reference, material, params.input)?, None),
    };
    let (roi, cfg) = fit_settings(material, params, &input, memory_limit)?;
    let data = input.channel_data();
    let mut observe = progress(&input.channels, &cfg, observe);
    let (estimates, earlier_s) = match first {
        Some((fits, seconds)) => (
            estimator::finish_channels(fits, &data, roi, &cfg, &mut observe)?,
            seconds,
        ),
        None => (
            estimator::estimate_channels(&data, roi, &cfg, &mut observe)?,
            0.0,
        ),
    };
    let seconds = earlier_s + started.elapsed().as_secs_f64();
    let rig = material.rig();
    let pitch = rig.pixel_pitch_mm;
    let channels: Vec<ChannelSummary> = estimates
        .iter()
        .zip(&input.channels)
        .map(|(e, c)| ChannelSummary::of(e, c, pitch, &input.patterns))
        .collect();
    let summary = json!({
        "reference": reference.id(),
        "material": material.id(),
        "roi": rig.reported(),
        "captured_region": rig.roi,
        "margin_px": cfg.margin_px,
        "pixel_pitch_mm": pitch,
        "gaussians": params.gaussians,
        "settings": params,
        "patterns": input.patterns,
        "weights_file": WEIGHTS_FILE,
        "input": params.input,
        "weights_channels": "w<h>.<C>: weight of Gaussian h (0 = widest) for colour channel C; rho.<C>: surface reflectance (total input); residual.<C>: the fit's RMS residual per pixel over the RMS observation",
        "channels": channels,
    });
    Ok(EstimationOutput {
        channels: input.channels.clone(),
        summary,
        estimates,
        seconds,
    })
}

/// The ROI in the material's images and the estimator's settings for
/// them: weights are fitted over the whole captured region (the reported
/// ROI and its margin) and reported over the ROI only.
fn fit_settings(
    material: &Session,
    params: &EstimatorParams,
    input: &EstimationInput,
    memory_limit_bytes: Option<u64>,
) -> Result<(Rect, estimator::EstimatorConfig), ProcessError> {
    let rig = material.rig();
    let (w, h) = (input.valid.width, input.valid.height);
    let (roi, margin_px) =
        reported_in_image(rig, w, h).map_err(|why| input_error(material, why))?;
    let cfg = estimator::EstimatorConfig {
        margin_px,
        memory_limit_bytes,
        ..estimator_config(params, separation_period_px(rig))
    };
    Ok((roi, cfg))
}

/// The estimator's observer for `channels`: each trace point as the
/// progress a job reports.
fn progress<'a>(
    channels: &'a [String],
    cfg: &'a estimator::EstimatorConfig,
    observe: &'a mut dyn FnMut(EstimationProgress),
) -> impl FnMut(usize, &estimator::TracePoint) + 'a {
    move |c, point| {
        observe(EstimationProgress {
            channel: channels[c].clone(),
            channel_index: c + 1,
            channels: channels.len(),
            stage: match point.stage {
                estimator::Stage::HeldOut => FitStage::HeldOut,
                estimator::Stage::Final => FitStage::Final,
            },
            iteration: point.iteration,
            max_iterations: cfg.max_outer_iterations,
            objective: point.objective,
            rel_residual: point.rel_residual,
            seconds: point.seconds,
        })
    }
}

/// `models` (one: mono, or three: R, G, B) as the bytes of a LinSSS `.sss`
/// file, with LinSSS's own kernel-size hint ([`default_ksize`]).
pub fn sss_bytes(models: &[ScatteringModel]) -> Result<Vec<u8>, SssError> {
    let mut bytes = Vec::new();
    write_sss(&mut bytes, models, default_ksize(models))?;
    Ok(bytes)
}

/// Store an estimation in `images` (the material session's, or a replay's):
/// [`WEIGHTS_FILE`], [`SSS_FILE`], [`SUMMARY_FILE`], [`TIMING_FILE`].
pub fn store_estimate(images: &ImageWriter, out: &EstimationOutput) -> Result<(), ProcessError> {
    let mut planes: Vec<(String, Plane<f32>)> = Vec::new();
    for (e, c) in out.estimates.iter().zip(&out.channels) {
        for (h, w) in e.weights.iter().enumerate() {
            planes.push((format!("w{h}.{c}"), w.clone()));
        }
        if let Some(rho) = &e.surface {
            planes.push((format!("{SURFACE_PREFIX}{c}"), rho.clone()));
        }
        planes.push((format!("{RESIDUAL_PREFIX}{c}"), e.residual.clone()));
    }
    let models: Vec<ScatteringModel> = out.estimates.iter().map(|e| e.model()).collect();
    let residuals: Vec<Plane<f32>> = out.estimates.iter().map(|e| e.residual.clone()).collect();
    let sss = sss_bytes(&models)?;
    images.write_planes(WEIGHTS_FILE, &as_refs(&planes))?;
    images.write_file(SSS_FILE, &sss)?;
    images.write_json(SUMMARY_FILE, &out.summary)?;
    let timing = json!({
        "estimator_seconds": out.seconds,
        "trace_seconds": out.estimates.iter().map(|e| e.trace.iter().map(|t| t.seconds).collect::<Vec<_>>()).collect::<Vec<_>>(),
    });
    images.write_json(TIMING_FILE, &timing)?;
    store_previews(images, &models, &residuals)
}

/// The estimate's previews as PNGs in [`PREVIEW_DIR`], with their scales
/// in [`PREVIEW_SCALES_FILE`], so a file browser shows the result too.
fn store_previews(
    images: &ImageWriter,
    models: &[ScatteringModel],
    residuals: &[Plane<f32>],
) -> Result<(), ProcessError> {
    let previews = preview::estimate_previews(models, residuals)?;
    let mut scales = serde_json::Map::new();
    for p in &previews {
        images.write_file(&format!("{PREVIEW_DIR}/{}", p.name), &p.png)?;
        scales.insert(p.name.clone(), json!(p.scale));
    }
    images.write_json(PREVIEW_SCALES_FILE, &scales)?;
    Ok(())
}

/// The fields of [`SUMMARY_FILE`] a stored estimate is read back with.
#[derive(Deserialize)]
struct StoredSummary {
    channels: Vec<StoredChannel>,
}

#[derive(Deserialize)]
struct StoredChannel {
    channel: String,
    sigmas_px: Vec<f64>,
}

/// An estimate as a session stores it ([`store_estimate`]).
#[derive(Clone, Debug, PartialEq)]
pub struct StoredEstimate {
    /// Colour channels: `Y`, or `R`, `G`, `B`.
    pub channels: Vec<String>,
    /// One model per channel, all the same size (the ROI).
    pub models: Vec<ScatteringModel>,
}

impl StoredEstimate {
    /// What this estimate predicts under `lights` (one plane: every colour
    /// channel; three: R, G, B of an RGB estimate), one image per colour
    /// channel: `render`'s and the console's relit images.
    pub fn relight(
        &self,
        lights: &[Plane<f32>],
        appearance: estimator::Appearance,
    ) -> Result<Vec<Plane<f32>>, ProcessError> {
        if !(lights.len() == 1 || lights.len() == self.channels.len()) {
            return Err(ProcessError::LightChannels {
                lights: lights.len(),
                channels: self.channels.join(", "),
            });
        }
        self.models
            .iter()
            .zip(&self.channels)
            .enumerate()
            .map(|(i, (model, c))| {
                let light = std::slice::from_ref(&lights[i % lights.len()]);
                let mut image = estimator::relight_as(model, light, appearance).map_err(|e| {
                    ProcessError::Relight {
                        channel: c.clone(),
                        source: e,
                    }
                })?;
                Ok(image.remove(0))
            })
            .collect()
    }
}

/// Reads the estimate stored in `session` (a material session or a
/// replay's): the widths of each colour channel from [`SUMMARY_FILE`], the
/// weight maps `w<h>.<C>` from [`WEIGHTS_FILE`]; checked (channels `Y` or
/// `R, G, B`, every map present, finite, widths finite and > 0).
pub fn read_estimate(session: &Session) -> Result<StoredEstimate, ProcessError> {
    let bad = |why: String| ProcessError::Input {
        session: session.dir().display().to_string(),
        why,
    };
    let summary: StoredSummary = session.read_json(SUMMARY_FILE)?;
    let channels: Vec<String> = summary.channels.iter().map(|c| c.channel.clone()).collect();
    if channels != ["Y"] && channels != ["R", "G", "B"] {
        return Err(bad(format!(
            "{SUMMARY_FILE}: channels {channels:?}; an estimate has [\"Y\"] or [\"R\", \"G\", \"B\"]"
        )));
    }
    let mut planes = session.read_planes(WEIGHTS_FILE)?;
    let models = summary
        .channels
        .into_iter()
        .map(|c| {
            let weights = (0..c.sigmas_px.len())
                .map(|h| {
                    let name = format!("w{h}.{}", c.channel);
                    planes.take(&name).ok_or_else(|| {
                        bad(format!(
                            "{WEIGHTS_FILE} lacks channel {name} ({SUMMARY_FILE} lists {} widths for channel {})",
                            c.sigmas_px.len(),
                            c.channel
                        ))
                    })
                })
                .collect::<Result<Vec<_>, _>>()?;
            let model = ScatteringModel {
                sigmas_px: c.sigmas_px,
                weights,
                surface: planes.take(&format!("{SURFACE_PREFIX}{}", c.channel)),
            };
            model
                .check()
                .map_err(|e| bad(format!("the estimate of channel {}: {e}", c.channel)))?;
            Ok(model)
        })
        .collect::<Result<Vec<_>, ProcessError>>()?;
    Ok(StoredEstimate { channels, models })
}

/// Estimate and store the results in the material session, telling
/// `observe` each outer iteration; returns the summary with the wall time
/// added (what a job reports).
pub fn estimate_into(
    reference: &Session,
    material: &SessionWriter,
    params: &EstimatorParams,
    memory_limit: Option<u64>,
    observe: &mut dyn FnMut(EstimationProgress),
) -> Result<Value, ProcessError> {
    let out = estimate(reference, material.session(), params, memory_limit, observe)?;
    store_output(material, &out)
}

/// Store `out` in the material session; returns the summary with the fit's
/// time added (what a job reports).
pub fn store_output(
    material: &SessionWriter,
    out: &EstimationOutput,
) -> Result<Value, ProcessError> {
    store_estimate(&material.images(), out)?;
    let mut summary = out.summary.clone();
    summary["estimator_seconds"] = json!(out.seconds);
    Ok(summary)
}

/// The radiance channel names an HDR image of this session has.
pub fn colour_names(img: &HdrImage) -> Vec<String> {
    img.channels
        .iter()
        .map(|c| c.channel.name().to_string())
        .collect()
}

/// The channel, if `name` is one of `Y`, `R`, `G`, `B`.
pub fn parse_channel(name: &str) -> Option<Channel> {
    channel_by_name(name)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rig(roi: Rect, reported: Option<Rect>) -> session::Rig {
        let mut v = json!({
            "camera": { "sensor_width": 640, "sensor_height": 480 },
            "projector": { "width": 1280, "height": 800 },
            "pattern_region": { "x": 0, "y": 0, "width": 512, "height": 512 },
            "roi": roi,
            "exposure_bracket_s": [1.0], "plate_albedo": 1.0, "pixel_pitch_mm": 0.05,
            "software_version": "test"
        });
        if let Some(r) = reported {
            v["reported_roi"] = json!(r);
        }
        serde_json::from_value(v).unwrap()
    }

    /// The joint fit of the 128 products ends its unconstrained phase at a
    /// foreseen stall; a fit of the 32 separated images runs the outer
    /// iteration that confirms it (`docs/estimator.md`, "Optimiser").
    #[test]
    fn only_the_joint_fit_foresees_the_stall() {
        let joint = EstimatorParams {
            input: EstimatorInput::Total,
            ..crate::engine::request::EstimatorSettings::default()
                .resolve(&crate::config::Config::default())
                .unwrap()
        };
        let separated = EstimatorParams {
            input: EstimatorInput::Separated,
            ..joint.clone()
        };
        assert!(estimator_config(&joint, 4.0).foresee_stall);
        assert!(!estimator_config(&separated, 4.0).foresee_stall);
    }

    #[test]
    fn the_reported_roi_in_processed_images() {
        // No reported ROI (sessions before margins): all of it, no margin.
        let r = rig(Rect::new(10, 20, 64, 48), None);
        assert_eq!(
            reported_in_image(&r, 64, 48),
            Ok((Rect::new(0, 0, 64, 48), 0))
        );
        assert_eq!(separation_period_px(&r), 0.75);
        // 20 px a side around a 24x8 ROI.
        let r = rig(Rect::new(10, 20, 64, 48), Some(Rect::new(30, 40, 24, 8)));
        assert_eq!(
            reported_in_image(&r, 64, 48),
            Ok((Rect::new(20, 20, 24, 8), 20))
        );
        // Clipped on the left: margins 4, 20, 36 and 20; the widest counts.
        let r = rig(Rect::new(10, 20, 64, 48), Some(Rect::new(14, 40, 24, 8)));
        assert_eq!(
            reported_in_image(&r, 64, 48),
            Ok((Rect::new(4, 20, 24, 8), 36))
        );
        // A Bayer sensor's half-resolution images: the cells it touches.
        let r = rig(Rect::new(10, 20, 64, 48), Some(Rect::new(31, 40, 24, 8)));
        assert_eq!(
            reported_in_image(&r, 32, 24),
            Ok((Rect::new(10, 10, 13, 4), 10))
        );
        // Images of another size, and a reported ROI outside the captured
        // region, are errors naming the fields.
        let e = reported_in_image(&r, 60, 48).unwrap_err();
        assert!(e.contains("60x48") && e.contains("rig.roi"), "{e}");
        let r = rig(Rect::new(10, 20, 64, 48), Some(Rect::new(0, 40, 24, 8)));
        let e = reported_in_image(&r, 64, 48).unwrap_err();
        assert!(e.contains("rig.reported_roi"), "{e}");
    }
}
