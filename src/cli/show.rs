//! `scatterscan show PATTERN_ID [--monitor M] [--seconds S]`: put one
//! pattern on the projector and hold it, to align the rig.
//! `scatterscan show --list-monitors` lists the monitors to choose from.

use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{bail, Context};

use scatterscan::clock::SystemClock;
use scatterscan::image::Rect;
use scatterscan::patterns::{self, default_region, PatternId};
use scatterscan::projector::monitor::MonitorChoice;
use scatterscan::projector::window::{
    list_monitors, DisplayBackend, WindowConfig, WindowProjector,
};
use scatterscan::projector::Projector;

#[derive(clap::Args, Debug)]
pub struct Args {
    /// Pattern id as `scatterscan patterns` names them, e.g. `white`,
    /// `est-x-c04-p045`, `sep-y-s090`, `est-x-c04-p045+sep-y-s090`.
    #[arg(required_unless_present = "list_monitors")]
    pub pattern: Option<String>,
    /// Projector monitor: `non-primary`, `primary`, an index from
    /// `--list-monitors`, or an output name such as `HDMI-1`.
    #[arg(long, default_value = "non-primary")]
    pub monitor: MonitorChoice,
    /// Hold the pattern this many seconds; default: until interrupted.
    #[arg(long)]
    pub seconds: Option<f64>,
    /// Pattern region X,Y,W,H in projector pixels; default: the largest
    /// centred square whose side is a multiple of 256.
    #[arg(long, value_parser = parse_region)]
    pub region: Option<Rect>,
    /// Print the monitors and exit.
    #[arg(long)]
    pub list_monitors: bool,
}

fn parse_region(s: &str) -> Result<Rect, String> {
    let nums: Result<Vec<usize>, _> = s.split(',').map(|v| v.trim().parse::<usize>()).collect();
    match nums.as_deref() {
        Ok(&[x, y, w, h]) => Ok(Rect::new(x, y, w, h)),
        _ => Err(format!(
            "expected X,Y,W,H (four non-negative integers), got {s:?}"
        )),
    }
}

pub fn run(args: Args) -> anyhow::Result<()> {
    if args.list_monitors {
        for m in list_monitors(DisplayBackend::Auto).context("listing monitors")? {
            println!("{m}");
        }
        return Ok(());
    }
    let id_text = args.pattern.as_deref().unwrap_or_default();
    let id: PatternId = id_text
        .parse()
        .with_context(|| format!("pattern {id_text:?} (run `scatterscan patterns` for the ids)"))?;
    let hold = match args.seconds {
        None => None,
        Some(s) if s.is_finite() && s >= 0.0 => Some(Duration::from_secs_f64(s)),
        Some(s) => bail!("--seconds {s} must be a non-negative number"),
    };
    let config = WindowConfig {
        monitor: args.monitor.clone(),
        settle: Duration::ZERO,
        ..WindowConfig::default()
    };
    let mut projector = WindowProjector::open(config, Arc::new(SystemClock::new()))
        .with_context(|| format!("opening the projector window on monitor {}", args.monitor))?;
    let (w, h) = (projector.info().width, projector.info().height);
    let region = args.region.unwrap_or_else(|| default_region(w, h));
    let image = patterns::render(&id, w, h, region)
        .with_context(|| format!("rendering {id} for the {w}x{h} projector"))?;
    projector
        .show(&image)
        .with_context(|| format!("showing {id} on {}", projector.monitor()))?;
    let how_long = hold.map_or("until interrupted".to_owned(), |d| {
        format!("for {:.1} s", d.as_secs_f64())
    });
    println!(
        "showing {id} on {} ({w}x{h}), region {},{},{},{}, {how_long}",
        projector.monitor(),
        region.x,
        region.y,
        region.width,
        region.height
    );
    let start = Instant::now();
    while hold.is_none_or(|d| start.elapsed() < d) {
        if let Some(reason) = projector.lost() {
            bail!("the projector window was lost while holding {id}: {reason}");
        }
        std::thread::sleep(Duration::from_millis(100));
    }
    projector.close().context("closing the projector window")
}
