//! The real projector: a borderless full-screen winit window on the chosen
//! monitor, drawn by the shared wgpu pipeline.
//!
//! winit allows one event loop per process, and it must keep running for
//! the window to stay alive. So the process has one display thread that
//! owns the event loop and every projector window; a [`WindowProjector`] is
//! a handle that sends it requests over a channel and waits for the answer.
//! The thread is started by the first `open` and binds to the display named
//! by `$DISPLAY` / `$WAYLAND_DISPLAY` at that moment, for the life of the
//! process.
//!
//! `show` returns once the frame is on screen: after `present` (which only
//! queues it) the caller's thread reads the monitor's area back from the X
//! server until it equals the pattern, then waits the settle time on the
//! configured clock. On Wayland, where no client can read the screen,
//! confirmation stops at "presented and the GPU finished".

use std::collections::HashMap;
use std::sync::mpsc;
use std::sync::{Arc, Mutex, OnceLock};
use std::time::{Duration, Instant};

use winit::application::ApplicationHandler;
use winit::dpi::{PhysicalPosition, PhysicalSize};
use winit::event::WindowEvent;
use winit::event_loop::{ActiveEventLoop, ControlFlow, EventLoop, EventLoopProxy};
use winit::monitor::MonitorHandle;
use winit::raw_window_handle::{
    HasDisplayHandle, HasWindowHandle, RawDisplayHandle, RawWindowHandle,
};
use winit::window::{Fullscreen, Window, WindowId};

use super::gpu::{GpuContext, PatternRenderer};
use super::monitor::{describe_monitors, select_monitor, MonitorChoice, MonitorDesc};
use super::x11_screen::{ScreenRegion, X11Screen};
use super::{Projector, ProjectorError, ProjectorImage, ProjectorInfo};
use crate::clock::Clock;
use x11rb::errors::ReplyError;
use x11rb::protocol::xproto::ConnectionExt as _;
use x11rb::rust_connection::RustConnection;

/// Which windowing protocol the display thread speaks.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum DisplayBackend {
    /// winit's choice: Wayland if `WAYLAND_DISPLAY` is set, else X11.
    #[default]
    Auto,
    /// X11 only (also XWayland); needed for on-screen confirmation.
    X11,
    Wayland,
}

/// How `show` decides a frame is on screen.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(tag = "mode", rename_all = "snake_case")]
pub enum Confirm {
    /// Presented and the GPU finished; nothing is read back.
    Presented,
    /// On X11, read the monitor's area back until it equals the pattern
    /// (fails after `timeout`); elsewhere as `Presented`.
    ReadBack {
        #[serde(with = "super::serde_secs")]
        timeout: Duration,
    },
}

impl Default for Confirm {
    fn default() -> Self {
        Confirm::ReadBack {
            timeout: Duration::from_secs(3),
        }
    }
}

/// How to open a window projector.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default)]
pub struct WindowConfig {
    pub monitor: MonitorChoice,
    /// Waited after each frame is confirmed on screen, before `show`
    /// returns: the projector's own latency (see `calibrate`).
    #[serde(with = "super::serde_secs")]
    pub settle: Duration,
    pub confirm: Confirm,
    pub backend: DisplayBackend,
    /// Longest wait for the display thread to answer a request (window
    /// creation, one present).
    #[serde(with = "super::serde_secs")]
    pub request_timeout: Duration,
}

impl Default for WindowConfig {
    fn default() -> Self {
        WindowConfig {
            monitor: MonitorChoice::default(),
            settle: Duration::from_millis(100),
            confirm: Confirm::default(),
            backend: DisplayBackend::Auto,
            request_timeout: Duration::from_secs(20),
        }
    }
}

/// A projector window on one monitor. Dropping it closes the window.
pub struct WindowProjector {
    info: ProjectorInfo,
    monitor: MonitorDesc,
    id: u64,
    thread: Arc<DisplayThread>,
    shared: Arc<WindowShared>,
    readback: Option<X11Screen>,
    config: WindowConfig,
    clock: Arc<dyn Clock>,
    adapter: String,
}

impl WindowProjector {
    /// Open a borderless full-screen window at the native size of the
    /// monitor `config.monitor` names, and confirm it shows black.
    pub fn open(config: WindowConfig, clock: Arc<dyn Clock>) -> Result<Self, ProjectorError> {
        let thread = DisplayThread::get(config.backend)?;
        let opened: Opened = thread.request(config.request_timeout, |reply| Request::Open {
            monitor: config.monitor.clone(),
            reply,
        })??;
        let readback = match (config.confirm, opened.x11) {
            (Confirm::ReadBack { .. }, true) => {
                Some(X11Screen::connect(None, Some(region_of(&opened.monitor)?))?)
            }
            (Confirm::ReadBack { .. }, false) => {
                tracing::warn!("projector window is not on X11: frames are confirmed as presented, not read back");
                None
            }
            (Confirm::Presented, _) => None,
        };
        let mut projector = WindowProjector {
            info: ProjectorInfo {
                name: opened.monitor.name.clone(),
                width: opened.monitor.width as usize,
                height: opened.monitor.height as usize,
            },
            monitor: opened.monitor,
            id: opened.id,
            thread,
            shared: opened.shared,
            readback,
            config,
            clock,
            adapter: opened.adapter,
        };
        tracing::info!(monitor = %projector.monitor, adapter = %projector.adapter, "projector window open");
        let black = ProjectorImage::filled(projector.info.width, projector.info.height, 0);
        projector.show_frame(&black)?;
        Ok(projector)
    }

    /// The monitor the window covers.
    pub fn monitor(&self) -> &MonitorDesc {
        &self.monitor
    }

    /// The wgpu adapter drawing the window, "name (backend, type)".
    pub fn adapter_description(&self) -> &str {
        &self.adapter
    }

    /// Whether `show` confirms frames by reading the screen back.
    pub fn confirms_on_screen(&self) -> bool {
        self.readback.is_some()
    }

    /// A new `GetImage` reader of the window's monitor on the X server:
    /// what the projector really shows there (the simulated camera watches
    /// the window through it). Only meaningful where frames are confirmed
    /// on screen (X11).
    pub fn screen(&self) -> Result<X11Screen, ProjectorError> {
        X11Screen::connect(None, Some(region_of(&self.monitor)?))
    }

    /// Close the window; an error says why it could not be closed cleanly
    /// (it was already lost, or the display thread is gone).
    pub fn close(mut self) -> Result<(), ProjectorError> {
        let result = self.close_window();
        // Drop would send a second close.
        self.id = u64::MAX;
        result
    }

    fn close_window(&self) -> Result<(), ProjectorError> {
        let id = self.id;
        self.thread
            .request(self.config.request_timeout, |reply| Request::Close {
                id,
                reply,
            })?
    }

    /// Why the window is gone (closed, destroyed, monitor unplugged,
    /// display connection ended), once it is; `show` then fails with it.
    pub fn lost(&self) -> Option<String> {
        self.lost_reason()
            .or_else(|| display_ended().map(|why| format!("display connection ended: {why}")))
    }

    fn lost_reason(&self) -> Option<String> {
        self.shared
            .lost
            .lock()
            .map(|l| l.clone())
            .unwrap_or_else(|p| p.into_inner().clone())
    }

    /// Present `image` and confirm it is on screen; no settle wait.
    fn show_frame(&mut self, image: &ProjectorImage) -> Result<(), ProjectorError> {
        self.info.check_image(image)?;
        if let Some(reason) = self.lost() {
            return Err(ProjectorError::Lost(reason));
        }
        let id = self.id;
        let frame = image.clone();
        self.thread
            .request(self.config.request_timeout, |reply| Request::Show {
                id,
                image: frame,
                reply,
            })??;
        let (Some(screen), Confirm::ReadBack { timeout }) = (&self.readback, self.config.confirm)
        else {
            return Ok(());
        };
        // Real time, not the configured clock: this waits for the X server.
        let start = Instant::now();
        loop {
            let rgb = screen.capture_rgb()?;
            let Some(mismatch) = rgb.mismatch(image) else {
                tracing::trace!(
                    waited_ms = start.elapsed().as_millis() as u64,
                    "frame confirmed on screen"
                );
                return Ok(());
            };
            if let Some(reason) = self.lost() {
                return Err(ProjectorError::Lost(reason));
            }
            if start.elapsed() >= timeout {
                return Err(ProjectorError::Backend(format!(
                    "frame presented on {} but not on screen after {:.1} s: {mismatch} (another window covering the projector? a compositor or window manager moving it?)",
                    self.monitor.name,
                    timeout.as_secs_f64()
                )));
            }
            std::thread::sleep(Duration::from_millis(2));
        }
    }
}

impl Projector for WindowProjector {
    fn info(&self) -> &ProjectorInfo {
        &self.info
    }

    fn show(&mut self, image: &ProjectorImage) -> Result<(), ProjectorError> {
        let _span = tracing::debug_span!("projector_show", monitor = %self.monitor.name).entered();
        self.show_frame(image)?;
        self.clock.sleep(self.config.settle);
        Ok(())
    }
}

impl Drop for WindowProjector {
    fn drop(&mut self) {
        if self.id != u64::MAX {
            let (reply, _ignored) = mpsc::channel();
            // Nothing to report to from a destructor; a lost window or a
            // stopped thread has nothing left to close.
            let _ = self
                .thread
                .proxy
                .send_event(Request::Close { id: self.id, reply });
        }
    }
}

/// Monitors the display thread's backend lists (starts the thread if
/// needed).
pub fn list_monitors(backend: DisplayBackend) -> Result<Vec<MonitorDesc>, ProjectorError> {
    let thread = DisplayThread::get(backend)?;
    thread.request(Duration::from_secs(10), |reply| Request::ListMonitors {
        reply,
    })
}

fn region_of(m: &MonitorDesc) -> Result<ScreenRegion, ProjectorError> {
    let bad =
        || ProjectorError::Backend(format!("monitor {m} lies outside the X11 coordinate range"));
    Ok(ScreenRegion {
        x: i16::try_from(m.x).map_err(|_| bad())?,
        y: i16::try_from(m.y).map_err(|_| bad())?,
        width: u16::try_from(m.width).map_err(|_| bad())?,
        height: u16::try_from(m.height).map_err(|_| bad())?,
    })
}

/// State a window shares with its handle on the caller's thread.
struct WindowShared {
    /// Why the window is gone, once it is.
    lost: Mutex<Option<String>>,
}

impl WindowShared {
    fn mark_lost(&self, reason: String) {
        let mut lost = self.lost.lock().unwrap_or_else(|p| p.into_inner());
        if lost.is_none() {
            tracing::warn!(%reason, "projector window lost");
            *lost = Some(reason);
        }
    }
}

struct Opened {
    id: u64,
    monitor: MonitorDesc,
    shared: Arc<WindowShared>,
    x11: bool,
    adapter: String,
}

enum Request {
    Open {
        monitor: MonitorChoice,
        reply: mpsc::Sender<Result<Opened, ProjectorError>>,
    },
    Show {
        id: u64,
        image: ProjectorImage,
        reply: mpsc::Sender<Result<(), ProjectorError>>,
    },
    Close {
        id: u64,
        reply: mpsc::Sender<Result<(), ProjectorError>>,
    },
    ListMonitors {
        reply: mpsc::Sender<Vec<MonitorDesc>>,
    },
}

/// The process's display thread, as its clients see it.
struct DisplayThread {
    proxy: EventLoopProxy<Request>,
    backend: DisplayBackend,
}

/// Why the display thread's connection ended, once it has. One per
/// process, like the display thread.
static DISPLAY_ENDED: Mutex<Option<String>> = Mutex::new(None);

/// The display thread, for the Xlib I/O error handler.
static DISPLAY_THREAD_ID: OnceLock<std::thread::ThreadId> = OnceLock::new();

fn display_ended() -> Option<String> {
    DISPLAY_ENDED
        .lock()
        .unwrap_or_else(|p| p.into_inner())
        .clone()
}

fn set_display_ended(why: String) {
    let mut ended = DISPLAY_ENDED.lock().unwrap_or_else(|p| p.into_inner());
    if ended.is_none() {
        tracing::error!(reason = %why, "projector display connection ended");
        *ended = Some(why);
    }
}

/// The display thread, or why it could not start (winit cannot make a
/// second event loop, so a failure is final for the process).
static DISPLAY_THREAD: Mutex<Option<Result<Arc<DisplayThread>, String>>> = Mutex::new(None);

impl DisplayThread {
    fn get(backend: DisplayBackend) -> Result<Arc<DisplayThread>, ProjectorError> {
        let mut slot = DISPLAY_THREAD.lock().unwrap_or_else(|p| p.into_inner());
        match &*slot {
            Some(Ok(thread)) => {
                if backend != DisplayBackend::Auto && backend != thread.backend {
                    return Err(ProjectorError::Backend(format!(
                        "the display thread already runs with backend {:?}; one process has one event loop, so {backend:?} cannot be used too",
                        thread.backend
                    )));
                }
                return Ok(thread.clone());
            }
            Some(Err(why)) => return Err(ProjectorError::NoDisplay(why.clone())),
            None => {}
        }
        // Checked here rather than left to winit: this way a machine with
        // no display does not use up the process's one event loop.
        let display = std::env::var_os("DISPLAY").filter(|v| !v.is_empty());
        let wayland = std::env::var_os("WAYLAND_DISPLAY").filter(|v| !v.is_empty());
        let missing = match backend {
            DisplayBackend::Auto => display.is_none() && wayland.is_none(),
            DisplayBackend::X11 => display.is_none(),
            DisplayBackend::Wayland => wayland.is_none(),
        };
        if missing {
            return Err(ProjectorError::NoDisplay(format!(
                "backend {backend:?}: DISPLAY={:?}, WAYLAND_DISPLAY={:?}; run inside the lab user's graphical session or set DISPLAY (e.g. DISPLAY=:0)",
                display.unwrap_or_default(),
                wayland.unwrap_or_default()
            )));
        }
        match Self::spawn(backend) {
            Ok(thread) => {
                *slot = Some(Ok(thread.clone()));
                Ok(thread)
            }
            Err(ProjectorError::NoDisplay(why)) => {
                *slot = Some(Err(why.clone()));
                Err(ProjectorError::NoDisplay(why))
            }
            Err(other) => {
                *slot = Some(Err(other.to_string()));
                Err(other)
            }
        }
    }

    fn spawn(backend: DisplayBackend) -> Result<Arc<DisplayThread>, ProjectorError> {
        let (tx, rx) = mpsc::channel();
        std::thread::Builder::new()
            .name("projector-display".into())
            .spawn(move || display_thread_main(backend, tx))
            .map_err(|e| ProjectorError::Backend(format!("spawning the display thread: {e}")))?;
        let proxy = rx.recv().map_err(|_| {
            ProjectorError::Backend("the display thread stopped before it started".into())
        })??;
        Ok(Arc::new(DisplayThread { proxy, backend }))
    }

    /// Send the request `make(reply)` and wait up to `timeout` for its
    /// answer.
    fn request<T>(
        &self,
        timeout: Duration,
        make: impl FnOnce(mpsc::Sender<T>) -> Request,
    ) -> Result<T, ProjectorError> {
        let (tx, rx) = mpsc::channel();
        if self.proxy.send_event(make(tx)).is_err() {
            return Err(self.stopped());
        }
        let start = Instant::now();
        // In slices: a display thread whose X connection died never
        // answers, and says so only through DISPLAY_ENDED.
        loop {
            match rx.recv_timeout(Duration::from_millis(20)) {
                Ok(v) => return Ok(v),
                Err(mpsc::RecvTimeoutError::Disconnected) => return Err(self.stopped()),
                Err(mpsc::RecvTimeoutError::Timeout) => {}
            }
            if display_ended().is_some() {
                return Err(self.stopped());
            }
            if start.elapsed() >= timeout {
                return Err(ProjectorError::Backend(format!(
                    "the display thread did not answer within {:.0} s",
                    timeout.as_secs_f64()
                )));
            }
        }
    }

    fn stopped(&self) -> ProjectorError {
        let why = display_ended();
        ProjectorError::Lost(format!(
            "the display thread has stopped: {}",
            why.unwrap_or_else(|| "the display connection closed".into())
        ))
    }
}

fn display_thread_main(
    backend: DisplayBackend,
    started: mpsc::Sender<Result<EventLoopProxy<Request>, ProjectorError>>,
) {
    // Set before any Xlib call on this thread can fail.
    let _ = DISPLAY_THREAD_ID.set(std::thread::current().id());
    let mut builder = EventLoop::<Request>::with_user_event();
    {
        use winit::platform::x11::EventLoopBuilderExtX11;
        EventLoopBuilderExtX11::with_any_thread(&mut builder, true);
        if backend == DisplayBackend::X11 {
            builder.with_x11();
        }
    }
    if backend == DisplayBackend::Wayland {
        use winit::platform::wayland::EventLoopBuilderExtWayland;
        builder.with_wayland();
    }
    // winit panics (rather than failing) when a library it loads at run
    // time is missing, e.g. libxkbcommon-x11.
    let built = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| builder.build()));
    let event_loop = match built {
        Ok(Ok(l)) => l,
        Err(panic) => {
            let why = panic
                .downcast_ref::<String>()
                .map(String::as_str)
                .or_else(|| panic.downcast_ref::<&str>().copied())
                .unwrap_or("(no message)");
            let _ = started.send(Err(ProjectorError::Backend(format!(
                "winit could not start its event loop: {why} (the X11 backend needs libX11, libX11-xcb, libXcursor, libXi and libxkbcommon-x11 at run time)"
            ))));
            return;
        }
        Ok(Err(e)) => {
            let _ = started.send(Err(ProjectorError::NoDisplay(format!(
                "DISPLAY={:?}, WAYLAND_DISPLAY={:?}: {e}",
                std::env::var("DISPLAY").unwrap_or_default(),
                std::env::var("WAYLAND_DISPLAY").unwrap_or_default()
            ))));
            return;
        }
    };
    event_loop.set_control_flow(ControlFlow::Wait);
    let on_x11 = matches!(
        event_loop.display_handle().map(|h| h.as_raw()),
        Ok(RawDisplayHandle::Xlib(_) | RawDisplayHandle::Xcb(_))
    );
    if on_x11 {
        if let Err(e) = xlib_io::install() {
            // Then a lost X connection ends the process, as Xlib does by
            // default; everything else still works.
            tracing::warn!(error = %e, "cannot install the Xlib I/O error handler");
        }
    }
    let instance = wgpu::Instance::new(wgpu::InstanceDescriptor::new_with_display_handle_from_env(
        Box::new(event_loop.owned_display_handle()),
    ));
    if started.send(Ok(event_loop.create_proxy())).is_err() {
        return;
    }
    let mut app = DisplayApp {
        instance: Some(instance),
        gpu: None,
        windows: HashMap::new(),
        by_winit: HashMap::new(),
        next_id: 0,
    };
    let outcome = event_loop.run_app(&mut app);
    let why = match outcome {
        Ok(()) => "the event loop exited".to_owned(),
        Err(e) => format!("the event loop failed: {e}"),
    };
    for w in app.windows.values() {
        w.shared
            .mark_lost(format!("display connection ended ({why})"));
    }
    set_display_ended(why);
}

/// Xlib's default I/O error handler ends the process when the X connection
/// breaks (server gone, or this client killed, e.g. by xkill); winit keeps
/// it. This one turns the break into a lost display instead.
mod xlib_io {
    use std::os::raw::c_int;
    use std::sync::OnceLock;

    use x11_dl::xlib::{Display, Xlib};

    type Handler = unsafe extern "C" fn(*mut Display) -> c_int;

    static PREVIOUS: OnceLock<Option<Handler>> = OnceLock::new();

    pub fn install() -> Result<(), String> {
        if PREVIOUS.get().is_some() {
            return Ok(());
        }
        let xlib = Xlib::open().map_err(|e| format!("loading libX11: {e}"))?;
        // SAFETY: XSetIOErrorHandler only swaps a process-wide function
        // pointer; `on_io_error` has the signature Xlib calls.
        let previous = unsafe { (xlib.XSetIOErrorHandler)(Some(on_io_error)) };
        // The handler lives in libX11, which x11-dl keeps loaded for the
        // life of the process (it caches the library in a static).
        let _ = PREVIOUS.set(previous);
        Ok(())
    }

    unsafe extern "C" fn on_io_error(display: *mut Display) -> c_int {
        if Some(std::thread::current().id()) == super::DISPLAY_THREAD_ID.get().copied() {
            super::set_display_ended(
                "the connection to the X server broke (the server exited, or a client such as xkill closed this one)"
                    .into(),
            );
            // Xlib exits the process when this handler returns. The display
            // thread parks for good instead: its windows are gone with the
            // connection, and clients learn it from DISPLAY_ENDED.
            loop {
                std::thread::park();
            }
        }
        match PREVIOUS.get().copied().flatten() {
            // SAFETY: the handler Xlib had before ours, called as Xlib would.
            Some(previous) => unsafe { previous(display) },
            None => 0,
        }
    }
}

struct DisplayApp {
    /// The wgpu instance until the first window makes the GPU context
    /// (which then owns it).
    instance: Option<wgpu::Instance>,
    gpu: Option<GpuContext>,
    windows: HashMap<u64, ProjectorWindow>,
    by_winit: HashMap<WindowId, u64>,
    next_id: u64,
}

struct ProjectorWindow {
    window: Arc<Window>,
    surface: wgpu::Surface<'static>,
    surface_config: wgpu::SurfaceConfiguration,
    renderer: PatternRenderer,
    monitor: MonitorDesc,
    shared: Arc<WindowShared>,
    /// On X11: the window as the server knows it.
    x11: Option<X11Window>,
}

/// An X11 window, asked about over a connection of its own: winit's
/// `inner_size` unwraps its `GetGeometry` reply, so it panics once another
/// client has destroyed the window (before winit reports `Destroyed`).
struct X11Window {
    conn: RustConnection,
    id: u32,
}

impl X11Window {
    fn connect(id: u32) -> Result<Self, ProjectorError> {
        let (conn, _) = x11rb::connect(None).map_err(|e| {
            ProjectorError::NoDisplay(format!("second X11 connection for the window: {e}"))
        })?;
        Ok(X11Window { conn, id })
    }
}

/// Why a window destroyed from outside is lost.
fn destroyed_reason(monitor: &MonitorDesc) -> String {
    format!(
        "the projector window on {} was destroyed by another X client or the window manager",
        monitor.name
    )
}

fn monitor_list(event_loop: &ActiveEventLoop) -> Vec<(MonitorDesc, MonitorHandle)> {
    let primary = event_loop.primary_monitor();
    event_loop
        .available_monitors()
        .enumerate()
        .map(|(index, handle)| {
            let size = handle.size();
            let pos = handle.position();
            let desc = MonitorDesc {
                index,
                name: handle.name().unwrap_or_else(|| format!("monitor{index}")),
                width: size.width,
                height: size.height,
                x: pos.x,
                y: pos.y,
                primary: primary.as_ref() == Some(&handle),
                refresh_millihertz: handle.refresh_rate_millihertz(),
            };
            (desc, handle)
        })
        .collect()
}

impl DisplayApp {
    fn open(
        &mut self,
        event_loop: &ActiveEventLoop,
        choice: &MonitorChoice,
    ) -> Result<Opened, ProjectorError> {
        let monitors = monitor_list(event_loop);
        let descs: Vec<MonitorDesc> = monitors.iter().map(|(d, _)| d.clone()).collect();
        let chosen = select_monitor(&descs, choice)?.clone();
        let handle = monitors[chosen.index].1.clone();
        tracing::debug!(monitors = %describe_monitors(&descs), chosen = %chosen, "opening projector window");

        // Without a window manager, Fullscreen only moves the window: the
        // size and position must be asked for too.
        let attrs = Window::default_attributes()
            .with_title("scatterscan projector")
            .with_decorations(false)
            .with_resizable(false)
            .with_inner_size(PhysicalSize::new(chosen.width, chosen.height))
            .with_position(PhysicalPosition::new(chosen.x, chosen.y))
            .with_fullscreen(Some(Fullscreen::Borderless(Some(handle))));
        let window = Arc::new(event_loop.create_window(attrs).map_err(|e| {
            ProjectorError::Backend(format!("creating the window on {chosen}: {e}"))
        })?);
        window.set_cursor_visible(false);
        let xid = match window.window_handle().map(|h| h.as_raw()) {
            Ok(RawWindowHandle::Xlib(h)) => u32::try_from(h.window).ok(),
            Ok(RawWindowHandle::Xcb(h)) => Some(h.window.get()),
            _ => None,
        };
        let x11 = xid.is_some();
        let x11_window = match xid {
            Some(id) => Some(X11Window::connect(id)?),
            None => None,
        };

        let surface = {
            let instance = match (&self.gpu, &self.instance) {
                (Some(gpu), _) => &gpu.instance,
                (None, Some(instance)) => instance,
                (None, None) => {
                    return Err(ProjectorError::Backend(
                        "no wgpu instance on the display thread".into(),
                    ))
                }
            };
            instance.create_surface(window.clone()).map_err(|e| {
                ProjectorError::Backend(format!(
                    "wgpu surface for the window on {}: {e}",
                    chosen.name
                ))
            })?
        };
        if self.gpu.is_none() {
            let instance = self
                .instance
                .take()
                .ok_or_else(|| ProjectorError::Backend("wgpu instance already used".into()))?;
            self.gpu = Some(GpuContext::with_instance(instance, Some(&surface))?);
        }
        let gpu = self
            .gpu
            .as_ref()
            .ok_or_else(|| ProjectorError::Backend("no GPU context".into()))?;

        let caps = surface.get_capabilities(&gpu.adapter);
        // Bgra8Unorm is what X11 visuals are; never an sRGB format, which
        // would encode the pattern's values (get_default_config picks one).
        let format = [
            wgpu::TextureFormat::Bgra8Unorm,
            wgpu::TextureFormat::Rgba8Unorm,
        ]
        .into_iter()
        .find(|f| caps.formats.contains(f))
        .ok_or_else(|| {
            ProjectorError::Backend(format!(
                "the window surface on {} offers no 8-bit UNORM format, only {:?} ({})",
                chosen.name,
                caps.formats,
                gpu.adapter_description()
            ))
        })?;
        let alpha_mode = if caps.alpha_modes.contains(&wgpu::CompositeAlphaMode::Opaque) {
            wgpu::CompositeAlphaMode::Opaque
        } else {
            caps.alpha_modes
                .first()
                .copied()
                .unwrap_or(wgpu::CompositeAlphaMode::Auto)
        };
        let size = window.inner_size();
        let surface_config = wgpu::SurfaceConfiguration {
            usage: wgpu::TextureUsages::RENDER_ATTACHMENT,
            format,
            color_space: wgpu::SurfaceColorSpace::Auto,
            width: size.width.max(1),
            height: size.height.max(1),
            // Fifo is always supported and never tears; Vulkan's default
            // would be Immediate.
            present_mode: wgpu::PresentMode::Fifo,
            desired_maximum_frame_latency: 1,
            alpha_mode,
            view_formats: vec![],
        };
        gpu.checked("configuring the window surface", || {
            surface.configure(&gpu.device, &surface_config)
        })?;
        let renderer = PatternRenderer::new(gpu, format)?;

        let id = self.next_id;
        self.next_id += 1;
        let shared = Arc::new(WindowShared {
            lost: Mutex::new(None),
        });
        self.by_winit.insert(window.id(), id);
        self.windows.insert(
            id,
            ProjectorWindow {
                window,
                surface,
                surface_config,
                renderer,
                monitor: chosen.clone(),
                shared: shared.clone(),
                x11: x11_window,
            },
        );
        Ok(Opened {
            id,
            monitor: chosen,
            shared,
            x11,
            adapter: gpu.adapter_description(),
        })
    }

    fn show(
        &mut self,
        event_loop: &ActiveEventLoop,
        id: u64,
        image: &ProjectorImage,
    ) -> Result<(), ProjectorError> {
        let gpu = self
            .gpu
            .as_ref()
            .ok_or_else(|| ProjectorError::Backend("no GPU context".into()))?;
        let Some(w) = self.windows.get_mut(&id) else {
            return Err(ProjectorError::Lost(
                "the projector window no longer exists".into(),
            ));
        };
        if let Some(reason) = w
            .shared
            .lost
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .clone()
        {
            return Err(ProjectorError::Lost(reason));
        }
        // A monitor unplugged or switched to another mode: the window no
        // longer covers the projector as the scan assumes.
        let still_there = monitor_list(event_loop).iter().any(|(m, _)| {
            m.name == w.monitor.name && m.width == w.monitor.width && m.height == w.monitor.height
        });
        if !still_there {
            let reason = format!(
                "monitor {} ({}x{}) is gone or changed mode; monitors now: {}",
                w.monitor.name,
                w.monitor.width,
                w.monitor.height,
                describe_monitors(
                    &monitor_list(event_loop)
                        .into_iter()
                        .map(|(m, _)| m)
                        .collect::<Vec<_>>()
                )
            );
            w.shared.mark_lost(reason.clone());
            return Err(ProjectorError::Lost(reason));
        }
        w.renderer.upload(gpu, image)?;
        w.draw(gpu)
    }
}

impl ProjectorWindow {
    /// The window's size now; `Lost` (and marked so) once it is gone.
    fn inner_size(&self) -> Result<PhysicalSize<u32>, ProjectorError> {
        let Some(x) = &self.x11 else {
            return Ok(self.window.inner_size());
        };
        let reply = x
            .conn
            .get_geometry(x.id)
            .map_err(ReplyError::from)
            .and_then(|cookie| cookie.reply());
        let reason = match reply {
            Ok(g) => return Ok(PhysicalSize::new(g.width.into(), g.height.into())),
            Err(ReplyError::X11Error(_)) => destroyed_reason(&self.monitor),
            Err(ReplyError::ConnectionError(e)) => {
                format!("the connection to the X server broke: {e}")
            }
        };
        self.shared.mark_lost(reason.clone());
        Err(ProjectorError::Lost(reason))
    }

    /// Draw the current pattern and present it, then wait until the GPU is
    /// done with it.
    fn draw(&mut self, gpu: &GpuContext) -> Result<(), ProjectorError> {
        let size = self.inner_size()?;
        if (size.width, size.height) != (self.surface_config.width, self.surface_config.height)
            && size.width > 0
            && size.height > 0
        {
            self.reconfigure(gpu, size)?;
        }
        for attempt in 0..3 {
            let texture = match gpu.checked("acquiring the window's next frame", || {
                self.surface.get_current_texture()
            })? {
                wgpu::CurrentSurfaceTexture::Success(t)
                | wgpu::CurrentSurfaceTexture::Suboptimal(t) => t,
                wgpu::CurrentSurfaceTexture::Outdated => {
                    tracing::debug!(attempt, "window surface outdated; reconfiguring");
                    self.reconfigure(gpu, self.inner_size()?)?;
                    continue;
                }
                wgpu::CurrentSurfaceTexture::Timeout => continue,
                wgpu::CurrentSurfaceTexture::Occluded => {
                    return Err(ProjectorError::Backend(format!(
                        "the projector window on {} is occluded (minimised or covered)",
                        self.monitor.name
                    )))
                }
                wgpu::CurrentSurfaceTexture::Lost => {
                    let reason = format!("the window surface on {} was lost", self.monitor.name);
                    self.shared.mark_lost(reason.clone());
                    return Err(ProjectorError::Lost(reason));
                }
                wgpu::CurrentSurfaceTexture::Validation => {
                    return Err(ProjectorError::Backend(
                        "validation error acquiring the window's next frame".into(),
                    ))
                }
            };
            gpu.checked("drawing the pattern to the window", || {
                let view = texture
                    .texture
                    .create_view(&wgpu::TextureViewDescriptor::default());
                let mut encoder =
                    gpu.device
                        .create_command_encoder(&wgpu::CommandEncoderDescriptor {
                            label: Some("projector frame"),
                        });
                self.renderer.draw(&mut encoder, &view);
                gpu.queue.submit([encoder.finish()]);
                self.window.pre_present_notify();
                gpu.queue.present(texture);
            })?;
            gpu.device
                .poll(wgpu::PollType::wait_indefinitely())
                .map_err(|e| {
                    ProjectorError::Backend(format!("waiting for the GPU to finish the frame: {e}"))
                })?;
            return Ok(());
        }
        Err(ProjectorError::Backend(format!(
            "could not acquire a frame of the window on {} in 3 attempts",
            self.monitor.name
        )))
    }

    fn reconfigure(
        &mut self,
        gpu: &GpuContext,
        size: PhysicalSize<u32>,
    ) -> Result<(), ProjectorError> {
        self.surface_config.width = size.width.max(1);
        self.surface_config.height = size.height.max(1);
        gpu.checked("reconfiguring the window surface", || {
            self.surface.configure(&gpu.device, &self.surface_config)
        })
    }
}

impl ApplicationHandler<Request> for DisplayApp {
    fn resumed(&mut self, _event_loop: &ActiveEventLoop) {}

    fn user_event(&mut self, event_loop: &ActiveEventLoop, request: Request) {
        // A client that stopped waiting (timeout) no longer reads replies:
        // send errors are ignored throughout.
        match request {
            Request::Open { monitor, reply } => {
                let _ = reply.send(self.open(event_loop, &monitor));
            }
            Request::Show { id, image, reply } => {
                let _ = reply.send(self.show(event_loop, id, &image));
            }
            Request::Close { id, reply } => {
                let result = match self.windows.remove(&id) {
                    Some(w) => {
                        self.by_winit.remove(&w.window.id());
                        let lost = w
                            .shared
                            .lost
                            .lock()
                            .unwrap_or_else(|p| p.into_inner())
                            .clone();
                        match lost {
                            Some(reason) => Err(ProjectorError::Lost(reason)),
                            None => Ok(()),
                        }
                    }
                    None => Err(ProjectorError::Lost(
                        "the projector window no longer exists".into(),
                    )),
                };
                let _ = reply.send(result);
            }
            Request::ListMonitors { reply } => {
                let _ = reply.send(
                    monitor_list(event_loop)
                        .into_iter()
                        .map(|(m, _)| m)
                        .collect(),
                );
            }
        }
    }

    fn window_event(
        &mut self,
        _event_loop: &ActiveEventLoop,
        window_id: WindowId,
        event: WindowEvent,
    ) {
        let Some(&id) = self.by_winit.get(&window_id) else {
            return;
        };
        let Some(gpu) = self.gpu.as_ref() else {
            return;
        };
        let Some(w) = self.windows.get_mut(&id) else {
            return;
        };
        match event {
            WindowEvent::CloseRequested => {
                w.shared.mark_lost(format!(
                    "the projector window on {} was closed (close request from the window manager or the user)",
                    w.monitor.name
                ));
            }
            WindowEvent::Destroyed => {
                w.shared.mark_lost(destroyed_reason(&w.monitor));
            }
            WindowEvent::Resized(size) => {
                tracing::debug!(
                    width = size.width,
                    height = size.height,
                    "projector window resized"
                );
                if size.width > 0
                    && size.height > 0
                    && w.shared.lost.lock().map(|l| l.is_none()).unwrap_or(false)
                {
                    if let Err(e) = w.reconfigure(gpu, size).and_then(|()| w.draw(gpu)) {
                        tracing::warn!(error = %e, "redrawing after resize failed");
                    }
                }
            }
            WindowEvent::RedrawRequested
                if w.shared.lost.lock().map(|l| l.is_none()).unwrap_or(false) =>
            {
                if let Err(e) = w.draw(gpu) {
                    tracing::warn!(error = %e, "redraw failed");
                }
            }
            _ => {}
        }
    }
}
