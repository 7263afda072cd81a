//! The rig's hardware backends and the host around them, one binary: the
//! simulated camera, the Aravis backend against Aravis's fake GigE Vision
//! camera, the projector on private X servers (Xvfb, Xorg's dummy driver)
//! and offscreen, a live V4L2 camera where there is one, and the shipped
//! systemd units checked by systemd's own tools.
//!
//! The tests share this process and run in parallel threads. What is
//! process-wide stays safe: every window runs in a child process (winit
//! allows one event loop per process), which starts this binary again on
//! one `projector_x11::child_*` entry by its full name; each X server picks
//! a free display itself; the fake GigE camera's fixed UDP port is taken
//! under a file lock (`aravis_fake`); the in-process Aravis Fake interface
//! is only ever added to Aravis's device list, which the other tests search
//! by their own camera's id.

#[path = "../service_support/mod.rs"]
mod service_support;
#[path = "../skip_support/mod.rs"]
mod skip_support;
#[path = "../x11_harness/mod.rs"]
mod x11_harness;

// Built only with the `aravis` feature (needs libaravis).
#[cfg(feature = "aravis")]
mod aravis_fake;
/// Without the feature none of the Aravis tests exist: under CI that is a
/// failure (`.ci/run` builds with it), not a suite that passes without them.
#[cfg(not(feature = "aravis"))]
#[test]
fn aravis_fake_camera() {
    skip_support::skip(
        "the Aravis backend against the fake GigE camera",
        "built without `--features aravis` (needs libaravis-dev and libusb-1.0-0-dev)",
    );
}
mod camera_sim;
mod projector_x11;
mod systemd_unit;
mod v4l2_live;
