//! The projector on real X servers (Xvfb, Xorg with the dummy driver) and
//! offscreen, drawn by Mesa's lavapipe or any other wgpu adapter.
//!
//! winit allows one event loop per process, bound to one display, so every
//! window test runs its window in a child process: this test binary started
//! again on a single `child_*` entry (ignored when run directly), talking
//! over stdin/stdout. Each test starts its own X server, so tests run in
//! parallel. Screens are read with this file's own `GetImage` decoding,
//! independent of the library's `X11Screen`.

use std::sync::Arc;
use std::time::{Duration, Instant};

use crate::x11_harness::{prerequisite, ChildIo, ChildSession, XServer};
use scatterscan::clock::SystemClock;
use scatterscan::patterns::{self, default_region, PatternId};
use scatterscan::projector::offscreen::OffscreenProjector;
use scatterscan::projector::window::{Confirm, WindowConfig, WindowProjector};
use scatterscan::projector::{Projector, ProjectorError, ProjectorImage};

use x11rb::connection::Connection;
use x11rb::protocol::xproto::{ConnectionExt as _, ImageFormat, ImageOrder};
use x11rb::wrapper::ConnectionExt as _;

const CHILD_TIMEOUT: Duration = Duration::from_secs(120);

/// The full name of the child entry test `name` in this test binary, as
/// `ChildSession::start` runs it: this module's path without the binary's
/// own name (`projector_x11::child_show_sequence`).
fn entry(name: &str) -> String {
    let module = module_path!()
        .split_once("::")
        .map_or(module_path!(), |(_binary, module)| module);
    format!("{module}::{name}")
}

/// Patterns of every kind, rendered by the pattern module, plus a raster
/// whose neighbouring pixels all differ (any filtering, scaling or
/// half-pixel shift changes it).
fn test_patterns(width: usize, height: usize) -> Vec<(String, ProjectorImage)> {
    let region = default_region(width, height);
    let mut out: Vec<(String, ProjectorImage)> = [
        "white",
        "est-x-c04-p045",
        "sep-y-s090",
        "est-y-c32-p135+sep-x-s270",
        "black",
    ]
    .iter()
    .map(|id| {
        let pattern: PatternId = id.parse().expect("a documented pattern id");
        (
            id.to_string(),
            patterns::render(&pattern, width, height, region).expect("region fits"),
        )
    })
    .collect();
    let texels = ProjectorImage {
        width,
        height,
        data: (0..width * height)
            .map(|i| {
                let (x, y) = (i % width, i / width);
                ((x * 7 + y * 13 + (x ^ y) % 2 * 128) % 256) as u8
            })
            .collect(),
    };
    out.insert(2, ("texel-ramp".into(), texels));
    out
}

/// The screen (or a part of it) as `GetImage` on the root window returns
/// it, decoded here for the 24-bit TrueColor LSB-first layout Xvfb and Xorg
/// use on x86; anything else fails the test rather than being guessed.
fn screenshot(display: &str, x: i16, y: i16, width: u16, height: u16) -> Vec<[u8; 3]> {
    let (conn, screen) = x11rb::connect(Some(display)).expect("connect to the test X server");
    let setup = conn.setup();
    assert_eq!(setup.image_byte_order, ImageOrder::LSB_FIRST);
    let root = setup.roots[screen].root;
    assert_eq!(setup.roots[screen].root_depth, 24);
    let reply = conn
        .get_image(ImageFormat::Z_PIXMAP, root, x, y, width, height, !0)
        .expect("send GetImage")
        .reply()
        .expect("GetImage reply");
    assert_eq!(
        reply.data.len(),
        usize::from(width) * usize::from(height) * 4,
        "32-bit pixels, no row padding"
    );
    reply
        .data
        .chunks_exact(4)
        .map(|p| [p[2], p[1], p[0]])
        .collect()
}

/// `None` if `shot` is `image` exactly (R = G = B = value), else a
/// description of the first difference.
fn compare(shot: &[[u8; 3]], image: &ProjectorImage) -> Option<String> {
    let bad: Vec<usize> = (0..image.data.len())
        .filter(|&i| {
            let v = image.data[i];
            shot[i] != [v, v, v]
        })
        .collect();
    bad.first().map(|&i| {
        format!(
            "{} pixels differ; first at ({}, {}): screen {:?}, pattern {}",
            bad.len(),
            i % image.width,
            i / image.width,
            shot[i],
            image.data[i]
        )
    })
}

// ---------------------------------------------------------------- offscreen

#[test]
fn offscreen_read_back_equals_each_pattern_exactly() {
    let Some(mut projector) = prerequisite(
        "a wgpu adapter (e.g. Mesa lavapipe)",
        OffscreenProjector::new(1280, 800).map_err(|e| e.to_string()),
    ) else {
        return;
    };
    let screen = projector.screen();
    assert_eq!(
        screen.capture_screen().unwrap(),
        ProjectorImage::filled(1280, 800, 0),
        "starts black"
    );
    for (id, image) in test_patterns(1280, 800) {
        projector.show(&image).unwrap();
        let shown = screen.capture_screen().unwrap();
        assert!(
            shown == image,
            "{id}: offscreen read-back differs from the pattern ({})",
            projector.adapter_description()
        );
    }
    let wrong = ProjectorImage::filled(800, 1280, 1);
    assert!(matches!(
        projector.show(&wrong),
        Err(ProjectorError::SizeMismatch { .. })
    ));
}

#[test]
fn offscreen_odd_sizes_read_back_exactly() {
    // 333 * 4 bytes is not a multiple of the 256-byte copy row alignment.
    let Some(mut projector) = prerequisite(
        "a wgpu adapter",
        OffscreenProjector::new(333, 7).map_err(|e| e.to_string()),
    ) else {
        return;
    };
    let image = ProjectorImage {
        width: 333,
        height: 7,
        data: (0..333 * 7).map(|i| (i * 31 % 251) as u8).collect(),
    };
    projector.show(&image).unwrap();
    assert_eq!(projector.screen().capture_screen().unwrap(), image);
}

/// The simulated camera on the offscreen projector (`projector.backend =
/// "offscreen"`) sees what the GPU drew: the projector's black is dark, its
/// white bright, and a stripe pattern's phase shift shows in the frame.
#[test]
fn simulated_camera_watches_the_offscreen_projector() {
    use scatterscan::rig::Rig;

    let config = scatterscan::config::Config::from_toml(
        "[capture]\ndefault_roi_size = 64\n[projector]\nbackend = \"offscreen\"\n",
        std::path::Path::new("offscreen-rig.toml"),
    )
    .unwrap();
    let Some(mut rig) = prerequisite(
        "a wgpu adapter",
        Rig::open(&config).map_err(|e| e.to_string()),
    ) else {
        return;
    };
    assert_eq!(rig.template().projector.output, "offscreen");
    let runtime = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap();
    // The captured region: the 64 px ROI and its margin.
    let captured = rig.template().roi;
    let frames: Vec<Vec<f32>> = runtime.block_on(async {
        // The white plate, as for a reference capture.
        rig.prepare(scatterscan::session::SessionKind::Reference)
            .await
            .unwrap();
        let mut out = Vec::new();
        for id in ["black", "white", "est-x-c04-p000", "est-x-c04-p090"] {
            rig.show(id.parse().unwrap(), 0.0).await.unwrap();
            let frame = rig.capture(0.1).await.unwrap();
            assert_eq!(
                (frame.width, frame.height),
                (captured.width, captured.height)
            );
            out.push(frame.pixels.iter().map(|&v| f32::from(v)).collect());
        }
        out
    });
    let black = rig.template().camera.black_level.unwrap_or(0.0);
    let signal = |f: &[f32]| f.iter().map(|&v| f64::from(v)).sum::<f64>() / f.len() as f64 - black;
    assert!(
        signal(&frames[1]) > 10.0 * signal(&frames[0]).max(1.0),
        "white {:.1} DN vs black {:.1} DN",
        signal(&frames[1]),
        signal(&frames[0])
    );
    let (p000, _) = phase_and_depth(&profile(&frames[2], captured.width, 'x'), 4);
    let (p090, depth) = phase_and_depth(&profile(&frames[3], captured.width, 'x'), 4);
    assert!(depth > 0.5, "stripes at {depth:.2} modulation");
    // On the projector raster this DFT measures p090 at +90 deg from p000
    // (the HDR checks below compare with the rendered raster itself).
    assert!(
        (angle_diff(p090, p000) - 90.0).abs() < 3.0,
        "stripes shifted {:.1} deg, the projector shifted them 90",
        angle_diff(p090, p000)
    );
}

// ------------------------------------------------------------------ windows

fn window_config(args: &str) -> WindowConfig {
    let mut config = WindowConfig {
        monitor: "primary".parse().unwrap(),
        settle: Duration::ZERO,
        ..WindowConfig::default()
    };
    for kv in args.split_whitespace() {
        match kv.split_once('=') {
            Some(("monitor", m)) => config.monitor = m.parse().unwrap(),
            Some(("confirm", "presented")) => config.confirm = Confirm::Presented,
            Some(("confirm", "readback")) => config.confirm = Confirm::default(),
            _ => {}
        }
    }
    config
}

/// Child: open a window, show each test pattern; after each show() the
/// child's own screenshot must equal the pattern: at once when show()
/// confirms by read-back, within 5 s when it only waits for present.
#[test]
#[ignore = "child process entry: run by window_shows_patterns_exactly_* through ChildSession"]
fn child_show_sequence() {
    let Some(io) = ChildIo::get() else { return };
    let config = window_config(&io.args);
    let display = std::env::var("DISPLAY").unwrap();
    let readback = config.confirm != Confirm::Presented;
    let mut projector = WindowProjector::open(config, Arc::new(SystemClock::new()))
        .expect("open the projector window");
    let (w, h) = (projector.info().width, projector.info().height);
    io.say(
        "OPEN",
        format!(
            "{}x{} on {} by {}",
            w,
            h,
            projector.monitor(),
            projector.adapter_description()
        ),
    );
    assert_eq!(projector.confirms_on_screen(), readback);
    for (id, image) in test_patterns(w, h) {
        let t0 = Instant::now();
        projector
            .show(&image)
            .unwrap_or_else(|e| panic!("show {id}: {e}"));
        let shown_in = t0.elapsed();
        let mut polls = 0;
        loop {
            polls += 1;
            let shot = screenshot(&display, 0, 0, w as u16, h as u16);
            match compare(&shot, &image) {
                None => break,
                Some(diff) if readback => {
                    panic!("{id}: show() confirmed the frame, but the screen differs: {diff}")
                }
                Some(diff) if t0.elapsed() > Duration::from_secs(5) => {
                    panic!("{id}: not on screen after 5 s: {diff}")
                }
                Some(_) => std::thread::sleep(Duration::from_millis(5)),
            }
        }
        io.say(
            "SHOWN",
            format!(
                "{id} show {:.1} ms, {polls} screenshot(s)",
                shown_in.as_secs_f64() * 1e3
            ),
        );
    }
    projector.close().expect("close cleanly");
    io.say("DONE", "");
}

fn run_sequence(width: u32, height: u32, args: &str) {
    let Some(server) = prerequisite("Xvfb", XServer::xvfb(width, height)) else {
        return;
    };
    let mut child = ChildSession::start(&entry("child_show_sequence"), &server.display(), args);
    let open = child.expect("OPEN", CHILD_TIMEOUT);
    assert!(
        open.starts_with(&format!("{width}x{height} ")),
        "window takes the monitor's native size: {open}"
    );
    for _ in 0..test_patterns(1, 1).len() {
        child.expect("SHOWN", CHILD_TIMEOUT);
    }
    child.expect("DONE", CHILD_TIMEOUT);
    let transcript = child.finish(CHILD_TIMEOUT);
    eprintln!("{transcript}");
}

#[test]
fn window_shows_patterns_exactly_1280x800_confirmed_by_read_back() {
    run_sequence(1280, 800, "confirm=readback");
}

#[test]
fn window_shows_patterns_exactly_1920x1080_confirmed_by_read_back() {
    run_sequence(1920, 1080, "confirm=readback");
}

#[test]
fn window_shows_patterns_exactly_1280x800_after_present_only() {
    run_sequence(1280, 800, "confirm=presented");
}

// ------------------------------------------------------------ lost windows

/// Child: show a pattern, let the parent close the window from outside,
/// then show again: must be `Lost` with a reason, within seconds.
#[test]
#[ignore = "child process entry: run by the window_lost_* tests through ChildSession"]
fn child_lose_window() {
    let Some(io) = ChildIo::get() else { return };
    let mut projector =
        WindowProjector::open(window_config(&io.args), Arc::new(SystemClock::new()))
            .expect("open the projector window");
    let (w, h) = (projector.info().width, projector.info().height);
    let first = ProjectorImage::filled(w, h, 200);
    projector.show(&first).expect("first pattern");
    io.say("READY", "");
    io.wait_line();
    let t0 = Instant::now();
    let mut outcome = Ok(());
    // The window may take a moment to be reported gone; a scan keeps
    // showing patterns, so keep showing until the loss is seen.
    for k in 0..200u32 {
        outcome = projector.show(&ProjectorImage::filled(w, h, (k % 200) as u8));
        if outcome.is_err() {
            break;
        }
    }
    match outcome {
        Err(ProjectorError::Lost(reason)) => io.say(
            "LOST",
            format!("{:.0} ms: {reason}", t0.elapsed().as_secs_f64() * 1e3),
        ),
        other => panic!("expected ProjectorError::Lost after the window was closed, got {other:?}"),
    }
    assert!(
        matches!(projector.show(&first), Err(ProjectorError::Lost(_))),
        "stays lost"
    );
    io.say("DONE", "");
}

/// The projector window(s) on `display`: top-level windows named
/// "scatterscan projector".
fn projector_windows(conn: &impl Connection, root: u32) -> Vec<u32> {
    use x11rb::protocol::xproto::AtomEnum;
    let tree = conn.query_tree(root).unwrap().reply().unwrap();
    tree.children
        .into_iter()
        .filter(|&w| {
            conn.get_property(false, w, AtomEnum::WM_NAME, AtomEnum::STRING, 0, 64)
                .ok()
                .and_then(|c| c.reply().ok())
                .is_some_and(|p| p.value == b"scatterscan projector")
        })
        .collect()
}

#[test]
fn window_lost_when_another_client_destroys_it() {
    let Some(server) = prerequisite("Xvfb", XServer::xvfb(1280, 800)) else {
        return;
    };
    let mut child = ChildSession::start(&entry("child_lose_window"), &server.display(), "");
    child.expect("READY", CHILD_TIMEOUT);
    let (conn, screen) = x11rb::connect(Some(&server.display())).unwrap();
    let root = conn.setup().roots[screen].root;
    let windows = projector_windows(&conn, root);
    assert_eq!(windows.len(), 1, "one projector window on the screen");
    conn.destroy_window(windows[0]).unwrap();
    // A flush only sends the request; a round trip waits until the server
    // has done it (see the xkill test below for what a flush alone races).
    conn.sync().unwrap();
    child.send("go");
    let lost = child.expect("LOST", CHILD_TIMEOUT);
    eprintln!("show() after DestroyWindow: {lost}");
    // winit either reports the window destroyed, or (when the X error for
    // the dead window reaches Xlib first) loses the whole connection: both
    // must say so rather than hang or panic.
    assert!(
        lost.contains("destroyed") || lost.contains("display connection closed"),
        "the reason says what happened: {lost}"
    );
    child.expect("DONE", CHILD_TIMEOUT);
    child.finish(CHILD_TIMEOUT);
}

#[test]
fn window_lost_when_its_client_is_killed_like_xkill() {
    let Some(server) = prerequisite("Xvfb", XServer::xvfb(1280, 800)) else {
        return;
    };
    let mut child = ChildSession::start(&entry("child_lose_window"), &server.display(), "");
    child.expect("READY", CHILD_TIMEOUT);
    let (conn, screen) = x11rb::connect(Some(&server.display())).unwrap();
    let root = conn.setup().roots[screen].root;
    let windows = projector_windows(&conn, root);
    assert_eq!(windows.len(), 1, "one projector window on the screen");
    // What xkill does: the server closes the connection owning the window,
    // and xkill waits for that (XSync) before it exits. A flush alone only
    // queues the request: under load the server could take the child's next
    // show (its GetGeometry on a connection of its own) first and the kill
    // in the middle of the frame, which Vulkan reports as the surface lost,
    // before winit's event loop reads the broken connection.
    conn.kill_client(windows[0]).unwrap();
    conn.sync().unwrap();
    child.send("go");
    let lost = child.expect("LOST", CHILD_TIMEOUT);
    eprintln!("show() after KillClient: {lost}");
    assert!(lost.contains("connection to the X server broke"), "{lost}");
    child.expect("DONE", CHILD_TIMEOUT);
    child.finish(CHILD_TIMEOUT);
}

#[test]
fn window_lost_when_the_x_server_dies() {
    let Some(mut server) = prerequisite("Xvfb", XServer::xvfb(1280, 800)) else {
        return;
    };
    let mut child = ChildSession::start(&entry("child_lose_window"), &server.display(), "");
    child.expect("READY", CHILD_TIMEOUT);
    server.kill();
    child.send("go");
    let lost = child.expect("LOST", CHILD_TIMEOUT);
    eprintln!("show() after the X server died: {lost}");
    assert!(lost.contains("connection to the X server broke"), "{lost}");
    child.expect("DONE", CHILD_TIMEOUT);
    child.finish(CHILD_TIMEOUT);
}

// ----------------------------------------------------------- monitor choice

/// Child: open on the monitor named in the args (or report why not), show
/// the texel ramp, report where the window went, and hold it until told.
#[test]
#[ignore = "child process entry: run by monitor_choice_on_two_output_xorg_dummy through ChildSession"]
fn child_open_on_monitor() {
    let Some(io) = ChildIo::get() else { return };
    let monitors =
        scatterscan::projector::window::list_monitors(Default::default()).expect("list monitors");
    io.say(
        "MONITORS",
        monitors
            .iter()
            .map(|m| m.to_string())
            .collect::<Vec<_>>()
            .join("; "),
    );
    let mut projector =
        match WindowProjector::open(window_config(&io.args), Arc::new(SystemClock::new())) {
            Ok(p) => p,
            Err(e) => {
                io.say("ERROR", e);
                return;
            }
        };
    let m = projector.monitor().clone();
    io.say(
        "MONITOR",
        format!("{} {}x{}+{}+{}", m.name, m.width, m.height, m.x, m.y),
    );
    let ramp = test_patterns(m.width as usize, m.height as usize).swap_remove(2);
    assert_eq!(ramp.0, "texel-ramp");
    projector.show(&ramp.1).expect("show on the chosen monitor");
    io.say("SHOWN", "");
    io.wait_line();
    projector.close().expect("close cleanly");
}

#[test]
fn monitor_choice_on_two_output_xorg_dummy() {
    let Some(server) = prerequisite(
        "Xorg with the dummy driver (two RandR outputs)",
        XServer::xorg_dummy_two_outputs(),
    ) else {
        return;
    };
    let display = server.display();
    let dummy0 = (0i16, 1920u16, 1080u16);
    let dummy1 = (1920i16, 1280u16, 800u16);
    for (choice, want, (x, w, h), other) in [
        ("DUMMY1", "DUMMY1 1280x800+1920+0", dummy1, dummy0),
        ("1", "DUMMY1 1280x800+1920+0", dummy1, dummy0),
        ("non-primary", "DUMMY1 1280x800+1920+0", dummy1, dummy0),
        ("primary", "DUMMY0 1920x1080+0+0", dummy0, dummy1),
        ("0", "DUMMY0 1920x1080+0+0", dummy0, dummy1),
    ] {
        let mut child = ChildSession::start(
            &entry("child_open_on_monitor"),
            &display,
            &format!("monitor={choice}"),
        );
        let monitors = child.expect("MONITORS", CHILD_TIMEOUT);
        assert!(
            monitors.contains("0: DUMMY0 1920x1080+0+0")
                && monitors.contains("(primary)")
                && monitors.contains("1: DUMMY1 1280x800+1920+0"),
            "winit lists both dummy outputs: {monitors}"
        );
        let got = child.expect("MONITOR", CHILD_TIMEOUT);
        assert_eq!(got, want, "monitor chosen by {choice:?}");
        child.expect("SHOWN", CHILD_TIMEOUT);
        let ramp = test_patterns(w as usize, h as usize).swap_remove(2).1;
        let shot = screenshot(&display, x, 0, w, h);
        assert_eq!(
            compare(&shot, &ramp),
            None,
            "{choice:?}: the pattern fills {want} exactly"
        );
        // The other output does not show it (it is smaller, so compare the
        // top-left corner both share).
        let (ox, ow, oh) = other;
        let corner = ProjectorImage {
            width: usize::from(ow.min(w)),
            height: usize::from(oh.min(h)),
            data: (0..usize::from(oh.min(h)))
                .flat_map(|y| (0..usize::from(ow.min(w))).map(move |x| (x, y)))
                .map(|(px, py)| ramp.data[py * w as usize + px])
                .collect(),
        };
        let other_shot = screenshot(&display, ox, 0, corner.width as u16, corner.height as u16);
        assert!(
            compare(&other_shot, &corner).is_some(),
            "{choice:?}: the other output stays clear"
        );
        child.send("close");
        child.finish(CHILD_TIMEOUT);
    }

    let mut child =
        ChildSession::start(&entry("child_open_on_monitor"), &display, "monitor=HDMI-9");
    child.expect("MONITORS", CHILD_TIMEOUT);
    let err = child.expect("ERROR", CHILD_TIMEOUT);
    eprintln!("unknown monitor: {err}");
    assert!(
        err.contains("HDMI-9") && err.contains("DUMMY0") && err.contains("DUMMY1"),
        "{err}"
    );
    child.finish(CHILD_TIMEOUT);
}

// --------------------------------------------------------------- no display

#[test]
#[ignore = "child process entry: run by no_display_is_a_clear_error through ChildSession"]
fn child_open_without_display() {
    let Some(io) = ChildIo::get() else { return };
    if io.args == "unset" {
        std::env::remove_var("DISPLAY");
    }
    match WindowProjector::open(window_config(""), Arc::new(SystemClock::new())) {
        Err(e @ ProjectorError::NoDisplay(_)) => io.say("ERROR", e),
        Err(other) => panic!("expected NoDisplay, got {other:?}"),
        Ok(_) => panic!("a window opened without a display"),
    }
}

#[test]
fn no_display_is_a_clear_error() {
    let mut child = ChildSession::start(&entry("child_open_without_display"), "", "unset");
    let message = child.expect("ERROR", CHILD_TIMEOUT);
    eprintln!("no display: {message}");
    assert!(
        message.contains("DISPLAY") && message.contains("WAYLAND_DISPLAY"),
        "{message}"
    );
    child.finish(CHILD_TIMEOUT);

    // A display that is named but has no server behind it.
    let mut child = ChildSession::start(&entry("child_open_without_display"), ":64999", "refused");
    let message = child.expect("ERROR", CHILD_TIMEOUT);
    eprintln!("refused: {message}");
    assert!(
        message.contains("DISPLAY") && message.contains(":64999"),
        "{message}"
    );
    child.finish(CHILD_TIMEOUT);
}

// ------------------------------------------------------ `scatterscan show`

fn scatterscan(display: &str, args: &[&str]) -> std::process::Command {
    let mut cmd = std::process::Command::new(env!("CARGO_BIN_EXE_scatterscan"));
    cmd.args(args)
        .env("DISPLAY", display)
        .env_remove("WAYLAND_DISPLAY");
    cmd
}

#[test]
fn show_command_holds_the_pattern_until_the_window_is_closed() {
    let Some(server) = prerequisite("Xvfb", XServer::xvfb(1280, 800)) else {
        return;
    };
    let display = server.display();
    let list = scatterscan(&display, &["show", "--list-monitors"])
        .output()
        .unwrap();
    let listed = String::from_utf8_lossy(&list.stdout);
    assert!(
        list.status.success() && listed.contains("1280x800+0+0") && listed.contains("(primary)"),
        "{listed}"
    );

    let mut show = scatterscan(&display, &["show", "est-x-c04-p045", "--monitor", "0"])
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let expected: PatternId = "est-x-c04-p045".parse().unwrap();
    let expected = patterns::render(&expected, 1280, 800, default_region(1280, 800)).unwrap();
    let t0 = Instant::now();
    loop {
        let shot = screenshot(&display, 0, 0, 1280, 800);
        match compare(&shot, &expected) {
            None => break,
            Some(diff) => {
                assert!(show.try_wait().unwrap().is_none(), "show exited early");
                assert!(
                    t0.elapsed() < CHILD_TIMEOUT,
                    "pattern never on screen: {diff}"
                );
                std::thread::sleep(Duration::from_millis(50));
            }
        }
    }
    // Still held a second later.
    std::thread::sleep(Duration::from_secs(1));
    assert_eq!(
        compare(&screenshot(&display, 0, 0, 1280, 800), &expected),
        None
    );
    assert!(
        show.try_wait().unwrap().is_none(),
        "holds until interrupted"
    );

    // An operator closing the window ends `show` with a clear error.
    let (conn, screen) = x11rb::connect(Some(&display)).unwrap();
    let root = conn.setup().roots[screen].root;
    for w in projector_windows(&conn, root) {
        conn.destroy_window(w).unwrap();
    }
    conn.flush().unwrap();
    let out = show.wait_with_output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "show fails once its window is gone");
    assert!(
        stderr.contains("was lost") && stderr.contains("est-x-c04-p045"),
        "{stderr}"
    );
    assert!(String::from_utf8_lossy(&out.stdout)
        .contains("showing est-x-c04-p045 on 0: screen 1280x800+0+0"));
}

#[test]
fn show_command_with_seconds_exits_by_itself_and_refuses_unknown_ids() {
    let bad = scatterscan("", &["show", "est-q-c99"]).output().unwrap();
    let stderr = String::from_utf8_lossy(&bad.stderr);
    assert!(
        !bad.status.success() && stderr.contains("est-q-c99"),
        "{stderr}"
    );

    let Some(server) = prerequisite("Xvfb", XServer::xvfb(1280, 800)) else {
        return;
    };
    let out = scatterscan(
        &server.display(),
        &["show", "white", "--monitor", "primary", "--seconds", "0.5"],
    )
    .output()
    .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
}

// -------------------------------------------------------------- closed loop

/// Child: hw-sim's camera looks at the real X screen (`X11Screen`, i.e.
/// GetImage) while a short show-then-capture sequence runs through the real
/// window. A second, identical simulated rig looks at an in-memory screen
/// given the same patterns directly; hw-sim's noise is keyed by what it
/// sees, so each frame through the window must equal that rig's frame for
/// the same pattern, bit for bit, and differ from the frame of the pattern
/// before it (so a stale frame cannot pass).
#[test]
#[ignore = "child process entry: run by closed_loop_short_scan_through_the_real_window through ChildSession"]
fn child_closed_loop() {
    use scatterscan::camera::sim::{SharedScreen, SimCamera};
    use scatterscan::camera::Camera;
    use scatterscan::image::Rect;
    use scatterscan::projector::x11_screen::X11Screen;
    use scatterscan::projector::Screen;

    let Some(io) = ChildIo::get() else { return };
    let mut projector =
        WindowProjector::open(window_config(&io.args), Arc::new(SystemClock::new()))
            .expect("open the projector window");
    let config = hw_sim::RigConfig::default();
    assert_eq!(
        (config.projector.width, config.projector.height),
        (1280, 800)
    );
    assert_eq!(
        (projector.info().width, projector.info().height),
        (1280, 800)
    );
    let real_screen: Arc<dyn Screen> =
        Arc::new(X11Screen::connect(None, None).expect("read the X screen"));
    let mut through_window = SimCamera::new(
        "sim:window",
        hw_sim::Rig::new(config.clone(), hw_sim::SimClock::virtual_time()).unwrap(),
        real_screen,
    );
    let reference_screen = SharedScreen::new(1280, 800);
    let mut reference = SimCamera::new(
        "sim:reference",
        hw_sim::Rig::new(config, hw_sim::SimClock::virtual_time()).unwrap(),
        Arc::new(reference_screen.clone()),
    );
    // hw-sim's default rig sees projector pixels (480, 240, 320, 320).
    let region = Rect::new(480, 240, 320, 320);
    let sequence = [
        "black",
        "white",
        "est-x-c08-p000",
        "est-x-c08-p045",
        "est-x-c08-p090",
        "est-x-c08-p135",
        "est-x-c08-p000+sep-y-s000",
        "est-x-c08-p000+sep-y-s090",
        "est-x-c08-p000+sep-y-s180",
        "est-x-c08-p000+sep-y-s270",
    ];
    let exposure = 0.05;
    let mut previous: Option<Vec<u16>> = None;
    let mut means = Vec::new();
    for id in sequence {
        let pattern: PatternId = id.parse().unwrap();
        let image = patterns::render(&pattern, 1280, 800, region).unwrap();
        projector
            .show(&image)
            .unwrap_or_else(|e| panic!("show {id}: {e}"));
        let frame = through_window
            .capture(exposure)
            .expect("capture through the window");
        reference_screen.show(image);
        let expected = reference.capture(exposure).expect("reference capture");
        assert!(
            frame.pixels == expected.pixels,
            "{id}: the frame through the window differs from the frame of the pattern itself"
        );
        if let Some(prev) = &previous {
            assert!(
                *prev != frame.pixels,
                "{id}: the frame equals the previous pattern's"
            );
        }
        // Over the sensor pixels that see the pattern region: the rest of
        // the sensor sees only the unlit surround.
        let mean = mean_over(&frame.pixels, frame.width, PATTERN_ON_SENSOR);
        means.push(mean);
        io.say(
            "FRAME",
            format!(
                "{id} frame {} mean {mean:.1} DN over the pattern",
                frame.meta.frame_id
            ),
        );
        previous = Some(frame.pixels);
    }
    assert!(
        means[1] > 5.0 * means[0],
        "white {} vs black {}",
        means[1],
        means[0]
    );
    projector.close().unwrap();
    io.say("DONE", "");
}

/// hw-sim's default rig images the projector's pattern region onto these
/// sensor pixels (x, y, width, height).
const PATTERN_ON_SENSOR: (usize, usize, usize, usize) = (192, 112, 256, 256);

fn mean_over(pixels: &[u16], width: usize, (x, y, w, h): (usize, usize, usize, usize)) -> f64 {
    let sum: f64 = (y..y + h)
        .flat_map(|row| &pixels[row * width + x..row * width + x + w])
        .map(|&v| f64::from(v))
        .sum();
    sum / (w * h) as f64
}

#[test]
fn closed_loop_short_scan_through_the_real_window() {
    let Some(server) = prerequisite("Xvfb", XServer::xvfb(1280, 800)) else {
        return;
    };
    let mut child = ChildSession::start(&entry("child_closed_loop"), &server.display(), "");
    child.expect("DONE", CHILD_TIMEOUT);
    let transcript = child.finish(CHILD_TIMEOUT);
    assert_eq!(transcript.matches("@FRAME").count(), 10, "{transcript}");
}

// ------------------------------------------- engine scans through the window

/// The simulated rig with its camera watching the real projector window: a
/// lab config with `projector.backend = "window"`, shrunk to the quick first
/// look of `docs/lab-setup.md` (64 px ROI, short fit) and one exposure.
fn window_rig_config(state_dir: &str) -> String {
    format!(
        r#"
[server]
state_dir = {state_dir:?}

[capture]
default_roi_size = 64
# The ROI alone: frames of 64x64 rather than 144x144 with the default
# 2 mm margin. The window path, the frames and the stripes' phases are
# what these tests check, not the fit's border.
margin_mm = 0.0
exposures_s = [0.1]
settle_s = 0.0
# One exposure a pattern, not a metered plan: the window path is tested.
bracket = "fixed"

[estimator]
gaussians = 2
max_outer_iterations = 3

[camera]
backend = "sim"

[projector]
backend = "window"
monitor = "primary"

[sim]
seed = 5
"#
    )
}

/// Any panic on any thread of this process becomes an `@PANIC` line, so the
/// parent sees one even where a thread's panic would otherwise be caught
/// (tokio tasks) or lost.
fn report_panics() {
    use std::io::Write as _;
    let default_hook = std::panic::take_hook();
    std::panic::set_hook(Box::new(move |info| {
        let line = info.to_string().replace('\n', " | ");
        let _ = writeln!(std::io::stdout(), "\n@PANIC {line}");
        default_hook(info);
    }));
}

/// Child: the service on the window rig (args `MODE STATE_DIR`): a reference
/// capture, then a material scan with estimation, each reported as its final
/// `JobStatus` in JSON. In mode `lose` it says `@MIDSCAN` once the scan has
/// taken 20 frames and goes on waiting for the scan's end (the parent
/// destroys the window meanwhile).
#[test]
#[ignore = "child process entry: run by the engine_* tests through ChildSession"]
fn child_engine_scan() {
    use scatterscan::engine::job::JobEvent;
    use scatterscan::engine::Service;

    let Some(io) = ChildIo::get() else { return };
    report_panics();
    let (mode, state_dir) = io.args.split_once(' ').expect("args: MODE STATE_DIR");
    let config = scatterscan::config::Config::from_toml(
        &window_rig_config(state_dir),
        std::path::Path::new("window-rig.toml"),
    )
    .expect("the window rig config is valid");
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .unwrap();
    runtime.block_on(async {
        let service = Service::start(config)
            .await
            .unwrap_or_else(|e| panic!("start the service on the window rig: {e}"));
        io.say("RIG", &service.health()["rig"]);
        let reference = service.start_reference(Default::default()).unwrap();
        let reference = service.job(&reference.id).await.unwrap().wait().await;
        io.say("REFERENCE", serde_json::to_string(&reference).unwrap());
        let scan = service.start_scan(Default::default()).await.unwrap();
        let job = service.job(&scan.id).await.unwrap();
        if mode == "lose" {
            let (mut events, _) = job.follow();
            loop {
                match events.recv().await {
                    Ok(JobEvent::Frame { frames_done, .. }) if frames_done >= 20 => break,
                    Ok(JobEvent::End { status }) => {
                        panic!("the scan ended before 20 frames: {status:?}")
                    }
                    Ok(_) | Err(tokio::sync::broadcast::error::RecvError::Lagged(_)) => {}
                    Err(e) => panic!("scan events: {e}"),
                }
            }
            io.say("MIDSCAN", "");
        }
        let scan = job.wait().await;
        io.say("SCAN", serde_json::to_string(&scan).unwrap());
        service.shutdown().await;
    });
    io.say("DONE", "");
}

/// Run `child_engine_scan` in `mode` on a fresh 1280x800 Xvfb (calling
/// `mid_scan` with the display at `@MIDSCAN`); returns the final status
/// of the reference and of the scan, and the sessions directory.
fn engine_scan(
    mode: &str,
    mid_scan: impl FnOnce(&str),
) -> Option<(
    scatterscan::engine::job::JobStatus,
    scatterscan::engine::job::JobStatus,
    tempfile::TempDir,
)> {
    let server = prerequisite("Xvfb", XServer::xvfb(1280, 800))?;
    let state = tempfile::tempdir().unwrap();
    let t0 = Instant::now();
    let mut child = ChildSession::start(
        &entry("child_engine_scan"),
        &server.display(),
        &format!("{mode} {}", state.path().display()),
    );
    let rig: serde_json::Value = serde_json::from_str(&child.expect("RIG", CHILD_TIMEOUT)).unwrap();
    assert_eq!(rig["simulated"], true, "{rig}");
    assert_eq!(
        (&rig["projector"]["width"], &rig["projector"]["height"]),
        (&1280.into(), &800.into()),
        "the simulated projector is the window's monitor: {rig}"
    );
    // Xvfb's one output, as winit names it: the window, not a raster.
    assert_eq!(rig["projector"]["output"], "screen", "{rig}");
    let reference = serde_json::from_str(&child.expect("REFERENCE", CHILD_TIMEOUT)).unwrap();
    if mode == "lose" {
        child.expect("MIDSCAN", CHILD_TIMEOUT);
        mid_scan(&server.display());
    }
    let scan = serde_json::from_str(&child.expect("SCAN", CHILD_TIMEOUT)).unwrap();
    child.expect("DONE", CHILD_TIMEOUT);
    let transcript = child.finish(CHILD_TIMEOUT);
    assert!(!transcript.contains("@PANIC"), "{transcript}");
    eprintln!("{mode}: {:.1} s", t0.elapsed().as_secs_f64());
    Some((reference, scan, state))
}

/// Phase (degrees) and modulation depth of the `cycles`-per-length
/// component of `profile`.
fn phase_and_depth(profile: &[f64], cycles: u32) -> (f64, f64) {
    let n = profile.len() as f64;
    let (mut re, mut im) = (0.0, 0.0);
    for (i, v) in profile.iter().enumerate() {
        let a = std::f64::consts::TAU * f64::from(cycles) * (i as f64 + 0.5) / n;
        re += v * a.cos();
        im -= v * a.sin();
    }
    let mean = profile.iter().sum::<f64>() / n;
    (im.atan2(re).to_degrees(), 2.0 * re.hypot(im) / n / mean)
}

/// The mean of `data` (row-major, `width` wide) across the axis the
/// stripes of an `axis`-pattern run along: a profile across the stripes.
fn profile(data: &[f32], width: usize, axis: char) -> Vec<f64> {
    let height = data.len() / width;
    let (n, m) = if axis == 'x' {
        (width, height)
    } else {
        (height, width)
    };
    (0..n)
        .map(|i| {
            let sum: f64 = (0..m)
                .map(|j| {
                    let (x, y) = if axis == 'x' { (i, j) } else { (j, i) };
                    f64::from(data[y * width + x])
                })
                .sum();
            sum / m as f64
        })
        .collect()
}

/// Angle `a - b` in (-180, 180].
fn angle_diff(a: f64, b: f64) -> f64 {
    let d = (a - b).rem_euclid(360.0);
    if d > 180.0 {
        d - 360.0
    } else {
        d
    }
}

/// The stripes of every coarse estimation pattern (4 and 8 cycles) in
/// `plane` of each image `read` gives are visible (modulation above
/// `min_depth`) and, relative to the pattern at phase 0 of the same axis
/// and frequency, have the phase the projector was given, within
/// `tolerance_deg`: below the 22.5 degrees that would let a stale or
/// neighbouring pattern (45 degrees off) pass.
fn check_stripe_phases(
    session: &scatterscan::session::Session,
    what: &str,
    read: impl Fn(&str) -> scatterscan::session::Planes,
    plane: &str,
    (min_depth, tolerance_deg): (f64, f64),
) {
    let rig = session.rig();
    let (pw, ph, region) = (
        rig.projector.width,
        rig.projector.height,
        rig.pattern_region,
    );
    for axis in ['x', 'y'] {
        for cycles in [4u32, 8] {
            let measure = |phase: u32| {
                let id = format!("est-{axis}-c{cycles:02}-p{phase:03}");
                let planes = read(&id);
                let p = planes
                    .get(plane)
                    .unwrap_or_else(|| panic!("{what} {id}: {plane}"));
                let (camera, depth) = phase_and_depth(&profile(&p.data, p.width, axis), cycles);
                assert!(
                    depth > min_depth,
                    "{what} {id}: stripes at {depth:.2} modulation, not visible"
                );
                let pattern: PatternId = id.parse().unwrap();
                let raster = patterns::render(&pattern, pw, ph, region).unwrap();
                let inside: Vec<f32> = (region.y..region.y + region.height)
                    .flat_map(|y| &raster.data[y * pw + region.x..y * pw + region.x + region.width])
                    .map(|&v| f32::from(v))
                    .collect();
                let (shown, _) = phase_and_depth(&profile(&inside, region.width, axis), cycles);
                (id, camera, shown)
            };
            let (_, camera0, shown0) = measure(0);
            for phase in [45, 90, 135] {
                let (id, camera, shown) = measure(phase);
                let (seen, given) = (angle_diff(camera, camera0), angle_diff(shown, shown0));
                assert!(
                    angle_diff(seen, given).abs() < tolerance_deg,
                    "{what} {id}: stripes {seen:.1} deg from phase 0 in the camera, {given:.1} deg on the projector"
                );
            }
        }
    }
}

/// Every frame of `session`'s journal is in plan order from the start,
/// readable, and each lit pattern recorded has its HDR image (the dark
/// bracket is subtracted from the others, it has none of its own).
fn check_frames(session: &scatterscan::session::Session) -> usize {
    let planned = session.planned_frames();
    let journal = session.journal();
    assert!(journal.len() <= planned.len());
    for (record, plan) in journal.iter().zip(&planned) {
        assert_eq!(
            (record.pattern.as_str(), record.exposure_index),
            (plan.pattern.as_str(), plan.exposure_index),
            "{}: frames in plan order",
            session.id()
        );
        let raw = session.read_raw_frame(record).unwrap();
        // The captured region: the 64 px ROI and its margin.
        let captured = session.rig().roi;
        assert_eq!((raw.width, raw.height), (captured.width, captured.height));
        assert_eq!(session.rig().reported().width, 64);
        assert!(
            record.pattern == "black" || session.has_hdr(&record.pattern),
            "{}: {} has no HDR image",
            session.id(),
            record.pattern
        );
    }
    journal.len()
}

/// Mean DN of a raw frame above the black level.
fn raw_signal(session: &scatterscan::session::Session, pattern: &str) -> f64 {
    let raw = session.read_raw(pattern, 0).unwrap();
    let black = session.rig().camera.black_level.unwrap_or(0.0);
    raw.pixels.iter().map(|&v| f64::from(v)).sum::<f64>() / raw.pixels.len() as f64 - black
}

#[test]
fn engine_scan_through_the_real_window() {
    use scatterscan::engine::job::JobState;
    use scatterscan::session::{Session, Status};

    let Some((reference, scan, state)) = engine_scan("complete", |_| {}) else {
        return;
    };
    assert_eq!(reference.state, JobState::Completed, "{reference:?}");
    assert_eq!(scan.state, JobState::Completed, "{scan:?}");
    assert_eq!(reference.progress.frames_done, 161);
    assert_eq!(scan.progress.frames_done, 129);
    let result = scan.result.as_ref().expect("an estimate");
    let sigmas = result["channels"][0]["sigmas_px"].as_array().unwrap();
    assert_eq!(sigmas.len(), 2, "{result}");
    assert!(sigmas.iter().all(|s| s.as_f64().unwrap().is_finite()));

    let reference = Session::open_in(state.path(), &reference.session).unwrap();
    let scan = Session::open_in(state.path(), &scan.session).unwrap();
    for (session, frames) in [(&reference, 161), (&scan, 129)] {
        assert_eq!(*session.status(), Status::Completed);
        assert_eq!(session.planned_frames().len(), frames);
        assert_eq!(
            check_frames(session),
            frames,
            "{}: every planned frame",
            session.id()
        );
        assert!(session.missing_frames().is_empty());
        assert_eq!(
            (
                session.rig().projector.width,
                session.rig().projector.height
            ),
            (1280, 800)
        );
    }
    // Lit patterns are far brighter than the projector's black.
    let dark = raw_signal(&reference, "black");
    for id in ["est-x-c04-p000", "est-y-c32-p135"] {
        let lit = raw_signal(&reference, id);
        assert!(
            lit > 10.0 * dark.max(1.0),
            "{id}: {lit:.1} DN vs black {dark:.1} DN"
        );
    }
    let dark = raw_signal(&scan, "black");
    let lit = raw_signal(&scan, "est-x-c04-p000+sep-y-s000");
    assert!(
        lit > 5.0 * dark.max(1.0),
        "material: {lit:.1} DN vs black {dark:.1} DN"
    );
    // The HDR images of the plate, and the direct light separated from the
    // material's, show each pattern's stripes where the projector put them
    // (the plate within a degree or so; the heterogeneous material, whose
    // albedo varies under the stripes, within 10). The material's direct
    // image is a surface reflection of 3.5-4.5 % plus the low-order light
    // the separation miscounts, which the stripes blur: measured
    // modulation 0.13 and up (hw-sim's material of 2026-12).
    check_stripe_phases(
        &reference,
        "reference HDR",
        |id| reference.read_hdr(id).unwrap(),
        "Y",
        (0.8, 3.0),
    );
    check_stripe_phases(
        &scan,
        "material direct",
        |id| scan.read_separated(id).unwrap(),
        "direct.Y",
        (0.08, 15.0),
    );
}

#[test]
fn engine_scan_fails_cleanly_when_the_window_is_destroyed_mid_scan() {
    use scatterscan::engine::job::JobState;
    use scatterscan::session::{Session, Status};

    let destroy = |display: &str| {
        let (conn, screen) = x11rb::connect(Some(display)).unwrap();
        let root = conn.setup().roots[screen].root;
        let windows = projector_windows(&conn, root);
        assert_eq!(windows.len(), 1, "one projector window on the screen");
        conn.destroy_window(windows[0]).unwrap();
        // A round trip before the connection closes: a client that closes
        // right after a request can have it dropped unprocessed.
        assert_eq!(
            projector_windows(&conn, root),
            Vec::<u32>::new(),
            "the window is destroyed"
        );
    };
    let Some((reference, scan, state)) = engine_scan("lose", destroy) else {
        return;
    };
    assert_eq!(reference.state, JobState::Completed, "{reference:?}");
    assert_eq!(scan.state, JobState::Failed, "{scan:?}");
    let error = scan.error.clone().unwrap_or_default();
    eprintln!("scan failed: {error}");
    assert!(
        error.contains("projector") && error.contains("lost"),
        "the error names the projector window: {error}"
    );
    let taken = scan.progress.frames_done;
    assert!((20..129).contains(&taken), "{taken} frames");

    let session = Session::open_in(state.path(), &scan.session).unwrap();
    match session.status() {
        Status::Failed { reason } => assert!(reason.contains("projector"), "{reason}"),
        other => panic!("session status {other:?}"),
    }
    let run = session.manifest().runs.last().expect("a run");
    assert!(matches!(run.exit, Some(Status::Failed { .. })), "{run:?}");
    assert_eq!(
        check_frames(&session),
        taken,
        "every frame the scan reported is in the journal"
    );
    assert_eq!(session.missing_frames().len(), 129 - taken);
}
