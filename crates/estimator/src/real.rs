//! The floating-point type the estimator computes in: `f32` for speed and
//! memory, `f64` where a test needs to see past `f32` rounding (gradient
//! checks). Storage is `T`; every reduction (dot products, objective
//! values) accumulates in `f64`.

use rustfft::num_traits::Float;
use rustfft::FftNum;
use std::ops::{AddAssign, MulAssign, SubAssign};

pub trait Real:
    FftNum + Float + AddAssign + SubAssign + MulAssign + Default + Send + Sync + 'static
{
    fn of(v: f64) -> Self;
    fn f64(self) -> f64;
}

impl Real for f32 {
    fn of(v: f64) -> Self {
        v as f32
    }
    fn f64(self) -> f64 {
        f64::from(self)
    }
}

impl Real for f64 {
    fn of(v: f64) -> Self {
        v
    }
    fn f64(self) -> f64 {
        self
    }
}
