//! The memory prediction holds: real estimates at a few shapes, measured
//! by a counting global allocator, allocate at most what
//! `memory::peak_bytes` predicts, and no less than two thirds of it (a
//! prediction too loose would refuse fits that fit).
//!
//! One test function: the allocator counts the whole process, so nothing
//! else may run beside the estimate it measures.

use hw_sim::synthetic::{self, DatasetConfig, Field, Renderer};
use scatterscan_estimator::memory::{peak_bytes, FitShape};
use scatterscan_estimator::{self as estimator, ChannelData, EstimatorConfig, HeldOut};
use scatterscan_types::image::{Plane, Rect};
use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicU64, Ordering};

/// The system allocator, counting the bytes allocated now and the most
/// allocated at once since the last [`reset_peak`].
struct Counting;

static CURRENT: AtomicU64 = AtomicU64::new(0);
static PEAK: AtomicU64 = AtomicU64::new(0);

fn grew(bytes: usize) {
    let now = CURRENT.fetch_add(bytes as u64, Ordering::SeqCst) + bytes as u64;
    PEAK.fetch_max(now, Ordering::SeqCst);
}

fn shrank(bytes: usize) {
    CURRENT.fetch_sub(bytes as u64, Ordering::SeqCst);
}

// SAFETY: every call is forwarded to `System` unchanged; the counters are
// only bookkeeping.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        let p = System.alloc(layout);
        if !p.is_null() {
            grew(layout.size());
        }
        p
    }

    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        let p = System.alloc_zeroed(layout);
        if !p.is_null() {
            grew(layout.size());
        }
        p
    }

    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        System.dealloc(ptr, layout);
        shrank(layout.size());
    }

    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        let p = System.realloc(ptr, layout, new_size);
        if !p.is_null() {
            grew(new_size);
            shrank(layout.size());
        }
        p
    }
}

#[global_allocator]
static ALLOCATOR: Counting = Counting;

/// Starts a measurement: the peak from now on, above what is allocated now.
fn reset_peak() -> u64 {
    let now = CURRENT.load(Ordering::SeqCst);
    PEAK.store(now, Ordering::SeqCst);
    now
}

fn plane(f: &Field) -> Plane<f32> {
    Plane {
        width: f.width,
        height: f.height,
        data: f.data.clone(),
    }
}

/// One measured estimate.
struct Case {
    name: &'static str,
    width: usize,
    height: usize,
    /// Estimation patterns used (of hw-sim's 32), and whether products of
    /// neighbouring pairs of them are added (as the total images' products
    /// add directions).
    patterns: usize,
    products: bool,
    /// Irradiance noise: more directions stand above the floor.
    irradiance_noise: f64,
    gaussians: usize,
    surface: bool,
    heldout: HeldOut,
}

/// Irradiance and observations of `case`: hw-sim's scene and patterns,
/// rendered through its truth.
fn data(case: &Case) -> (Vec<Plane<f32>>, Vec<Plane<f32>>) {
    let sigmas = [5.0, 2.0, 0.8];
    let mut dc = DatasetConfig::square(case.width, sigmas.to_vec(), Renderer::Fft);
    dc.height = case.height;
    dc.region.height = case.height;
    dc.irradiance_noise = case.irradiance_noise;
    let ds = synthetic::generate(&dc).expect("synthetic data");
    let mut lights: Vec<Field> = ds.irradiance[..case.patterns].to_vec();
    if case.products {
        let products: Vec<Field> = lights
            .windows(2)
            .map(|p| {
                Field::from_fn(case.width, case.height, |x, y| {
                    f64::from(p[0].get(x, y)) * f64::from(p[1].get(x, y))
                })
            })
            .collect();
        lights.extend(products);
    }
    let observed = synthetic::render(&ds.truth, &lights, Renderer::Fft).expect("rendering");
    (
        lights.iter().map(plane).collect(),
        observed.iter().map(plane).collect(),
    )
}

fn config(case: &Case) -> EstimatorConfig {
    EstimatorConfig {
        gaussians: case.gaussians,
        surface_reflection: case.surface,
        sigma_min_px: if case.surface { 0.6 } else { 0.3 },
        heldout: case.heldout.clone(),
        max_outer_iterations: 5,
        ..EstimatorConfig::default()
    }
}

const THREADS: usize = 2;

#[test]
fn estimates_allocate_no_more_than_predicted_and_not_much_less() {
    let cases = [
        Case {
            name: "48x40, 32 patterns, 3 Gaussians, 2 held out",
            width: 48,
            height: 40,
            patterns: 32,
            products: false,
            irradiance_noise: 0.0,
            gaussians: 3,
            surface: false,
            heldout: HeldOut::Spread(2),
        },
        Case {
            name: "64x64, 12 patterns, 1 Gaussian + surface, none held out",
            width: 64,
            height: 64,
            patterns: 12,
            products: false,
            irradiance_noise: 0.0,
            gaussians: 1,
            surface: true,
            heldout: HeldOut::None,
        },
        Case {
            name: "96x72, 32 patterns + 31 products, noisy, 3 Gaussians + surface, 4 held out",
            width: 96,
            height: 72,
            patterns: 32,
            products: true,
            irradiance_noise: 0.01,
            gaussians: 3,
            surface: true,
            heldout: HeldOut::Spread(4),
        },
    ];
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(THREADS)
        .build()
        .expect("thread pool");
    let mut failures = Vec::new();
    for case in &cases {
        let (e, i) = data(case);
        let cfg = config(case);
        let roi = Rect::new(0, 0, case.width, case.height);
        let channel = ChannelData {
            irradiance: &e,
            observed: &i,
            valid: None,
        };
        let (measured, est) = pool.install(|| {
            let base = reset_peak();
            let est = estimator::estimate(&channel, roi, &cfg).expect("valid input");
            (PEAK.load(Ordering::SeqCst) - base, est)
        });
        let predicted = pool.install(|| {
            peak_bytes(&FitShape::of(
                &cfg,
                roi,
                est.fit_rect,
                e.len(),
                est.pattern_rank,
            ))
        });
        let line = format!(
            "{}: rank {}, measured {measured} B, predicted {predicted} B ({:.2}x)",
            case.name,
            est.pattern_rank,
            predicted as f64 / measured as f64
        );
        println!("{line}");
        if measured > predicted || 2 * predicted > 3 * measured {
            failures.push(line);
        }
    }
    assert!(failures.is_empty(), "predictions off: {failures:#?}");
}
