//! Noise-optimal exposures for one pattern (Hasinoff, Durand and Freeman,
//! "Noise-optimal capture for high dynamic range photography", CVPR 2010):
//! from what a pixel's light rate is predicted to be (a metering frame),
//! choose the subset of a ladder of candidate exposures with the least
//! total exposure time whose HDR merge reaches a target signal-to-noise
//! ratio over the region (RMS radiance over RMS noise), leaving no more
//! than a given fraction of its pixels without a usable sample.
//!
//! Pure: radiances in, exposure indices out. The noise model and the
//! saturation rule are the merge's own (`hdr::SensorModel`), so a plan
//! counts on exactly the samples the merge will weigh. Docs:
//! `docs/hdr-and-separation.md`, "Adaptive exposures".

use crate::hdr::SensorModel;
use serde::{Deserialize, Serialize};

/// What a plan must reach.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SnrTarget {
    /// Signal-to-noise ratio of the merged radiance over the region:
    /// `sqrt(Σ R² / Σ Var R)` over its pixels, the inverse of the relative
    /// RMSE the HDR image will have.
    pub snr: f64,
    /// Fraction of the region's pixels that may be left with no usable
    /// sample (saturated at every chosen exposure), in [0, 1); they are
    /// left out of the SNR.
    pub saturated_fraction: f64,
    /// A fixed bracket, seconds, that each plan must also be no noisier
    /// than: where not empty, a pattern's target is the higher of `snr`
    /// and the SNR this bracket's merge would reach on it ([`snr_of`]).
    /// A reference capture's: the plate's noise enters every estimate as
    /// measured irradiance, so its plan keeps the fixed bracket's.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub no_noisier_than_s: Vec<f64>,
}

/// The exposures chosen for one pattern.
#[derive(Clone, Debug, PartialEq)]
pub struct Choice {
    /// Indices into the candidates, shortest first.
    pub exposures: Vec<usize>,
    /// Whether the target is reached; when no subset reaches it this is
    /// `false` and `exposures` is every candidate (the most SNR there is).
    pub reached: bool,
}

/// Radiance quantiles a plan is evaluated at: the region's distribution at
/// 1/64 resolution, so the search costs the same for any region size.
const QUANTILES: usize = 65;

/// Most candidates: the search is over subsets (2^n of them).
pub const MAX_CANDIDATES: usize = 16;

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum ExposurePlanError {
    #[error("an exposure ladder needs 1 to {MAX_CANDIDATES} exposures, got {0}")]
    CandidateCount(usize),
    #[error("the exposure candidates must be finite, positive and increasing: {0:?}")]
    Candidates(Vec<f64>),
    #[error("the SNR target needs snr > 0 and saturated_fraction in [0, 1), got {snr} and {saturated_fraction}")]
    Target { snr: f64, saturated_fraction: f64 },
    #[error("no radiance to plan for: the metered region is empty")]
    NoPixels,
}

/// The geometric ladder of candidate exposures from `shortest_s` to at
/// most `longest_s`, each `ratio` times the one before, kept inside the
/// camera's exposure range `camera_s` (where it reports one).
pub fn ladder(
    shortest_s: f64,
    longest_s: f64,
    ratio: f64,
    camera_s: Option<(f64, f64)>,
) -> Vec<f64> {
    let (lo, hi) = camera_s.unwrap_or((0.0, f64::INFINITY));
    let (first, last) = (shortest_s.max(lo), longest_s.min(hi));
    if !(first.is_finite() && first > 0.0 && ratio > 1.0 && first <= last) {
        return Vec::new();
    }
    let mut out = Vec::new();
    let mut t = first;
    // A hair of tolerance keeps `longest_s` itself when the ratio lands on it.
    while t <= last * (1.0 + 1e-9) && out.len() < MAX_CANDIDATES {
        out.push(t.min(last));
        t *= ratio;
    }
    out
}

/// A ladder of candidate exposures with its subsets in the order the
/// search tries them: least total time first, then fewer frames, then the
/// earlier subset. The order depends on the ladder alone, so a capture
/// sorts it once, not once per pattern (2^16 subsets at 16 candidates).
pub struct Candidates {
    exposures_s: Vec<f64>,
    cheapest_first: Vec<u32>,
}

impl Candidates {
    pub fn new(exposures_s: &[f64]) -> Result<Candidates, ExposurePlanError> {
        check_exposures(exposures_s)?;
        let n = exposures_s.len();
        let mut subsets: Vec<(f64, u32, u32)> = (1u32..1 << n)
            .map(|s| {
                let time: f64 = bits(s).map(|j| exposures_s[j]).sum();
                (time, s.count_ones(), s)
            })
            .collect();
        // Every key is distinct (the subset is in it): unstable is exact.
        subsets
            .sort_unstable_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)).then(a.2.cmp(&b.2)));
        Ok(Candidates {
            exposures_s: exposures_s.to_vec(),
            cheapest_first: subsets.into_iter().map(|(_, _, s)| s).collect(),
        })
    }

    /// The exposures (indices into the candidates, increasing) with the
    /// least total time whose merge of pixels of light rates `radiance`
    /// (DN/s at unit gain, the HDR images' unit) reaches `target.snr` over
    /// the region, with at most `target.saturated_fraction` of the pixels
    /// left without a usable sample; frames at gain `gain`, a dark frame
    /// subtracted from each. A sample predicted near saturation counts for
    /// nothing, as in the merge. Ties in time go to fewer frames, then to
    /// the earlier subset.
    pub fn choose(
        &self,
        sensor: &SensorModel,
        gain: f64,
        radiance: &[f32],
        target: &SnrTarget,
    ) -> Result<Choice, ExposurePlanError> {
        check(radiance, target)?;
        let rates = quantiles(radiance);
        let snr = if target.no_noisier_than_s.is_empty() {
            target.snr
        } else {
            check_exposures(&target.no_noisier_than_s)?;
            target
                .snr
                .max(snr_at(sensor, gain, &target.no_noisier_than_s, &rates))
        };
        let info = information(sensor, gain, &self.exposures_s, &rates);
        let q = rates.len();
        let allowed = ((target.saturated_fraction * q as f64).floor() as usize).min(q);
        // A subset's inverse variances are summed only when the search
        // reaches it, cheapest first, so a plan found early costs a few
        // subsets, not the 2^16 x 65 table of every one.
        let mut weight = vec![0.0f64; q];
        let mut reaches = |subset: u32| {
            weight.fill(0.0);
            // Highest exposure first: the order each sum has always been taken in.
            let mut rest = subset;
            while rest != 0 {
                let j = (u32::BITS - 1 - rest.leading_zeros()) as usize;
                rest &= !(1 << j);
                for (w, e) in weight.iter_mut().zip(&info[j]) {
                    *w += e;
                }
            }
            let dead = weight.iter().filter(|&&w| w <= 0.0).count();
            let (signal, noise) = signal_and_noise(&rates, &weight);
            dead <= allowed && signal >= snr * snr * noise
        };
        Ok(match self.cheapest_first.iter().find(|&&s| reaches(s)) {
            Some(&s) => Choice {
                exposures: bits(s).collect(),
                reached: true,
            },
            None => Choice {
                exposures: (0..self.exposures_s.len()).collect(),
                reached: false,
            },
        })
    }
}

/// The SNR over the region (`sqrt(Σ R² / Σ Var R)`, pixels with no usable
/// sample left out) that the merge of the exposures `exposures_s` would
/// reach on pixels of light rates `radiance`, by the model [`choose`]
/// plans with.
pub fn snr_of(
    sensor: &SensorModel,
    gain: f64,
    exposures_s: &[f64],
    radiance: &[f32],
) -> Result<f64, ExposurePlanError> {
    check_exposures(exposures_s)?;
    if radiance.is_empty() {
        return Err(ExposurePlanError::NoPixels);
    }
    Ok(snr_at(sensor, gain, exposures_s, &quantiles(radiance)))
}

fn snr_at(sensor: &SensorModel, gain: f64, exposures_s: &[f64], rates: &[f64]) -> f64 {
    let info = information(sensor, gain, exposures_s, rates);
    let weight: Vec<f64> = (0..rates.len())
        .map(|i| info.iter().map(|e| e[i]).sum())
        .collect();
    let (signal, noise) = signal_and_noise(rates, &weight);
    if noise > 0.0 {
        (signal / noise).sqrt()
    } else {
        0.0
    }
}

/// Inverse variance of each exposure's estimate of each rate; zero where
/// the sample would be near saturation.
fn information(
    sensor: &SensorModel,
    gain: f64,
    exposures_s: &[f64],
    rates: &[f64],
) -> Vec<Vec<f64>> {
    exposures_s
        .iter()
        .map(|&t| {
            rates
                .iter()
                .map(|&r| {
                    if sensor.near_saturation(r, t, gain) {
                        return 0.0;
                    }
                    let var_dn =
                        sensor.sample_variance(r, t, gain) + sensor.sample_variance(0.0, t, gain);
                    (t * gain) * (t * gain) / var_dn
                })
                .collect()
        })
        .collect()
}

/// `(Σ R², Σ Var R)` over the rates with a usable sample (inverse
/// variance `weight` above zero).
fn signal_and_noise(rates: &[f64], weight: &[f64]) -> (f64, f64) {
    rates
        .iter()
        .zip(weight)
        .filter(|(_, &w)| w > 0.0)
        .fold((0.0, 0.0), |(s, v), (&r, &w)| (s + r * r, v + 1.0 / w))
}

fn check(radiance: &[f32], target: &SnrTarget) -> Result<(), ExposurePlanError> {
    if !(target.snr > 0.0
        && target.snr.is_finite()
        && (0.0..1.0).contains(&target.saturated_fraction))
    {
        return Err(ExposurePlanError::Target {
            snr: target.snr,
            saturated_fraction: target.saturated_fraction,
        });
    }
    if radiance.is_empty() {
        return Err(ExposurePlanError::NoPixels);
    }
    Ok(())
}

fn check_exposures(exposures_s: &[f64]) -> Result<(), ExposurePlanError> {
    if exposures_s.is_empty() || exposures_s.len() > MAX_CANDIDATES {
        return Err(ExposurePlanError::CandidateCount(exposures_s.len()));
    }
    let increasing = exposures_s.windows(2).all(|w| w[0] < w[1]);
    if !increasing || !exposures_s.iter().all(|t| t.is_finite() && *t > 0.0) {
        return Err(ExposurePlanError::Candidates(exposures_s.to_vec()));
    }
    Ok(())
}

/// The indices of the set bits of `subset`, lowest first.
fn bits(subset: u32) -> impl Iterator<Item = usize> {
    let mut rest = subset;
    std::iter::from_fn(move || {
        (rest != 0).then(|| {
            let j = rest.trailing_zeros() as usize;
            rest &= rest - 1;
            j
        })
    })
}

/// [`QUANTILES`] evenly spaced order statistics of `radiance` (its values
/// themselves when there are fewer); a non-finite value counts as the
/// brightest, so it stays unreachable rather than vanishing.
fn quantiles(radiance: &[f32]) -> Vec<f64> {
    let mut sorted: Vec<f64> = radiance
        .iter()
        .map(|&r| {
            if r.is_nan() {
                f64::INFINITY
            } else {
                f64::from(r)
            }
        })
        .collect();
    // Values equal in the total order are the same bits: unstable is exact.
    sorted.sort_unstable_by(f64::total_cmp);
    if sorted.len() <= QUANTILES {
        return sorted;
    }
    let last = sorted.len() - 1;
    (0..QUANTILES)
        .map(|q| sorted[q * last / (QUANTILES - 1)])
        .collect()
}

/// A pixel's light rate (DN/s at unit gain) from one metering frame's
/// sample `raw`, exposed `t` s at gain `g`, its black level subtracted;
/// a sample at saturation counts as brighter than any candidate can hold.
pub fn metered_rate(sensor: &SensorModel, raw: u16, t: f64, g: f64) -> f32 {
    if f64::from(raw) >= sensor.saturation_dn {
        return f32::INFINITY;
    }
    ((f64::from(raw) - sensor.black_level_dn).max(0.0) / (t * g)) as f32
}

#[cfg(test)]
mod tests {
    use super::*;

    /// One pattern's plan over a ladder of its own.
    fn choose(
        sensor: &SensorModel,
        gain: f64,
        candidates_s: &[f64],
        radiance: &[f32],
        target: &SnrTarget,
    ) -> Result<Choice, ExposurePlanError> {
        Candidates::new(candidates_s)?.choose(sensor, gain, radiance, target)
    }

    /// Shot noise only (no read noise, no quantisation to speak of): the
    /// SNR² of a pixel is the electrons it collected in its usable frames,
    /// which makes the right answers easy to derive by hand.
    fn shot_only() -> SensorModel {
        SensorModel {
            black_level_dn: 0.0,
            saturation_dn: 1e12,
            conversion_gain_e_per_dn: 1.0,
            read_noise_e: 0.0,
        }
    }

    fn target(snr: f64) -> SnrTarget {
        SnrTarget {
            snr,
            saturated_fraction: 0.0,
            no_noisier_than_s: Vec::new(),
        }
    }

    /// With every pixel alike the region's SNR is a pixel's: SNR² = R·Σt
    /// (electrons, K = 1) less a hair for the quantisation (1/12 DN² per
    /// sample and per dark), so the targets sit just below the round
    /// figures (29.9 for 30) and the hair does not decide.
    #[test]
    fn the_least_total_time_that_reaches_the_target_is_chosen() {
        let candidates = [1.0, 2.0, 4.0, 8.0];
        // 100 DN/s: SNR 30 needs Σt >= 9 s: {1, 8} (9 s) beats {2, 8}
        // (10 s) and {1, 2, 8} (11 s); no subset of less time reaches 9 s
        // ({4, 2, 1} is 7 s, {8} 8 s).
        let c = choose(&shot_only(), 1.0, &candidates, &[100.0; 4], &target(29.9)).unwrap();
        assert_eq!(c.exposures, vec![0, 3]);
        assert!(c.reached);
        // SNR 20 needs Σt >= 4 s: the single 4 s frame; {1, 2} has 3 s.
        let c = choose(&shot_only(), 1.0, &candidates, &[100.0; 4], &target(19.9)).unwrap();
        assert_eq!(c.exposures, vec![2]);
    }

    #[test]
    fn darker_patterns_get_longer_exposures() {
        let candidates = [0.25, 0.5, 1.0, 2.0, 4.0];
        let time = |rate: f32| -> f64 {
            let c = choose(&shot_only(), 1.0, &candidates, &[rate; 16], &target(19.9)).unwrap();
            assert!(c.reached);
            c.exposures.iter().map(|&j| candidates[j]).sum()
        };
        // SNR 20 needs 400 electrons: 400 DN/s in 1 s, 100 DN/s in 4 s.
        assert_eq!(time(400.0), 1.0);
        assert_eq!(time(200.0), 2.0);
        assert_eq!(time(100.0), 4.0);
    }

    #[test]
    fn gain_scales_the_light_rate_at_the_sensor() {
        // At gain 2, 100 DN/s at unit gain is 200 DN/s read out, but
        // still 100 electrons per second: the same plan in time.
        let candidates = [1.0, 2.0, 4.0];
        let c1 = choose(&shot_only(), 1.0, &candidates, &[100.0], &target(19.9)).unwrap();
        let c2 = choose(&shot_only(), 2.0, &candidates, &[100.0], &target(19.9)).unwrap();
        assert_eq!(c1.exposures, vec![2]);
        assert_eq!(c1.exposures, c2.exposures);
    }

    #[test]
    fn exposures_near_saturation_are_not_counted() {
        // Saturation at 950 DN, K = 1, 100 DN/s; SNR 30 needs 9 s of
        // usable exposure (894 electrons at 29.9). A 9 s frame holds 900 DN
        // and its 3σ (90) reach past 950: it would be the cheapest (9 s)
        // but counts for nothing, so 4.5 + 4.6 s (460 + 64 DN, 9.1 s) it
        // is.
        let sensor = SensorModel {
            saturation_dn: 950.0,
            ..shot_only()
        };
        let c = choose(&sensor, 1.0, &[4.5, 4.6, 9.0], &[100.0], &target(29.9)).unwrap();
        assert_eq!((c.exposures, c.reached), (vec![0, 1], true));
        // Without saturation the 9 s frame alone.
        let c = choose(&shot_only(), 1.0, &[4.5, 4.6, 9.0], &[100.0], &target(29.9)).unwrap();
        assert_eq!(c.exposures, vec![2]);
    }

    #[test]
    fn the_region_snr_weighs_pixels_by_their_signal() {
        // A bright pixel (300 DN/s) and a dark one (10 DN/s), target 24:
        // SNR² = (300² + 10²) / (300/T_b + 10/T_d) must reach 576, so the
        // noise may add up to 156.4 (DN/s)². {1 s}: 310, short; {2 s}: 155,
        // enough, where the dark pixel alone would need 58 s.
        let c = choose(
            &shot_only(),
            1.0,
            &[1.0, 2.0, 4.0],
            &[300.0, 10.0],
            &target(24.0),
        )
        .unwrap();
        assert_eq!(c.exposures, vec![1]);
    }

    #[test]
    fn pixels_saturated_at_every_candidate_count_against_their_allowance() {
        // Nine pixels of 100 DN/s and one far beyond saturation (1000 DN
        // at 0.01 s): allowed one such pixel in ten, the others decide
        // (SNR 20: the 4 s frame).
        let sensor = SensorModel {
            saturation_dn: 1000.0,
            ..shot_only()
        };
        let mut radiance = vec![100.0f32; 9];
        radiance.push(1e5);
        let candidates = [1.0, 2.0, 4.0];
        let tenth = SnrTarget {
            saturated_fraction: 0.1,
            ..target(19.9)
        };
        let c = choose(&sensor, 1.0, &candidates, &radiance, &tenth).unwrap();
        assert_eq!((c.exposures.clone(), c.reached), (vec![2], true));
        // Allowed none: out of reach, so every candidate, marked as such.
        let c = choose(&sensor, 1.0, &candidates, &radiance, &target(19.9)).unwrap();
        assert_eq!((c.exposures, c.reached), (vec![0, 1, 2], false));
    }

    #[test]
    fn a_plan_no_noisier_than_a_fixed_bracket_reaches_its_snr() {
        // 100 DN/s, K = 1: a bracket's SNR² is the electrons of its usable
        // frames, R·Σt, so {1 s, 2 s, 4.5 s} reaches sqrt(750) = 27.39,
        // less the quantisation's hair (27.38).
        let fixed = [1.0, 2.0, 4.5];
        let snr = snr_of(&shot_only(), 1.0, &fixed, &[100.0; 4]).unwrap();
        assert!((snr - 750f64.sqrt()).abs() < 0.02, "{snr}");
        // Asked for SNR 9.9 (1 s would do) but no noisier than that
        // bracket: at least 7.5 s from the ladder, where {1, 2, 4} has 7 s:
        // {8 s}.
        let candidates = [1.0, 2.0, 4.0, 8.0];
        let floor = SnrTarget {
            no_noisier_than_s: fixed.to_vec(),
            ..target(9.9)
        };
        let c = choose(&shot_only(), 1.0, &candidates, &[100.0; 4], &floor).unwrap();
        assert_eq!((c.exposures, c.reached), (vec![3], true));
        let c = choose(&shot_only(), 1.0, &candidates, &[100.0; 4], &target(9.9)).unwrap();
        assert_eq!(c.exposures, vec![0]);
        // A bracket whose frames all saturate reaches nothing: the floor
        // is then the target's own.
        let sensor = SensorModel {
            saturation_dn: 50.0,
            ..shot_only()
        };
        assert_eq!(snr_of(&sensor, 1.0, &fixed, &[100.0]).unwrap(), 0.0);
    }

    #[test]
    fn the_ladder_stays_inside_the_camera_range() {
        let l = ladder(0.01, 1.0, 2.0, None);
        assert_eq!(l, vec![0.01, 0.02, 0.04, 0.08, 0.16, 0.32, 0.64]);
        let l = ladder(0.01, 1.0, 2.0, Some((0.03, 0.5)));
        assert_eq!(l, vec![0.03, 0.06, 0.12, 0.24, 0.48]);
        // The longest is kept when the ratio lands on it.
        assert_eq!(ladder(0.5, 2.0, 2.0, None), vec![0.5, 1.0, 2.0]);
        assert!(ladder(2.0, 1.0, 2.0, None).is_empty());
        assert!(ladder(0.1, 1.0, 2.0, Some((2.0, 3.0))).is_empty());
    }

    #[test]
    fn metering_reads_the_rate_and_flags_saturation() {
        let sensor = SensorModel {
            black_level_dn: 64.0,
            saturation_dn: 4095.0,
            ..shot_only()
        };
        assert_eq!(metered_rate(&sensor, 164, 0.5, 2.0), 100.0);
        assert_eq!(metered_rate(&sensor, 10, 0.5, 1.0), 0.0);
        assert_eq!(metered_rate(&sensor, 4095, 0.5, 1.0), f32::INFINITY);
    }

    #[test]
    fn bad_inputs_are_errors() {
        let s = shot_only();
        let t = target(10.0);
        assert_eq!(
            choose(&s, 1.0, &[], &[1.0], &t),
            Err(ExposurePlanError::CandidateCount(0))
        );
        assert!(matches!(
            choose(&s, 1.0, &[2.0, 1.0], &[1.0], &t),
            Err(ExposurePlanError::Candidates(_))
        ));
        let all_saturated = SnrTarget {
            saturated_fraction: 1.0,
            ..target(10.0)
        };
        assert!(matches!(
            choose(&s, 1.0, &[1.0], &[1.0], &all_saturated),
            Err(ExposurePlanError::Target { .. })
        ));
        assert_eq!(
            choose(&s, 1.0, &[1.0], &[], &t),
            Err(ExposurePlanError::NoPixels)
        );
    }
}
