//! The estimator's settings as a scan records them: which images it fits
//! and the resolved values it runs with. They live here, below the session
//! format, because a session's manifest records what its scan was started
//! with (`docs/session-format.md`), and a resume or a replay reads it back.

use serde::{Deserialize, Serialize};

/// Which material images the estimator fits.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(rename_all = "snake_case")]
pub enum EstimatorInput {
    /// The 128 product images as captured (surface plus subsurface light),
    /// with a surface reflectance fitted beside the Gaussians and the
    /// products' irradiance measured on the reference plate: no
    /// separation step, so none of its bias (`docs/estimator.md`).
    #[default]
    Total,
    /// The paper's path: the 32 global images of the fast direct/global
    /// separation. Kept for comparison and for sessions without the
    /// reference plate's product images.
    Separated,
}

impl std::fmt::Display for EstimatorInput {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            EstimatorInput::Total => "total",
            EstimatorInput::Separated => "separated",
        })
    }
}

impl EstimatorInput {
    /// What sessions estimated before the choice existed used.
    pub fn recorded_default() -> Self {
        EstimatorInput::Separated
    }
}

/// Fully resolved estimator settings.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EstimatorParams {
    /// Absent from settings recorded before the choice existed: those
    /// estimates fitted the separated images.
    #[serde(default = "EstimatorInput::recorded_default")]
    pub input: EstimatorInput,
    pub gaussians: usize,
    pub heldout: usize,
    pub max_outer_iterations: usize,
    pub target_rel_residual: f64,
    pub min_progress: f64,
    /// Whether the estimate is refitted on every pattern after the held-out
    /// check (`[estimator] refit_with_held_out`); `None` (`null`): as the
    /// input's default has it. Absent from settings recorded before the
    /// choice existed: those estimates were refitted.
    #[serde(default = "refitted_before_the_choice")]
    pub refit_with_held_out: Option<bool>,
}

fn refitted_before_the_choice() -> Option<bool> {
    Some(true)
}
