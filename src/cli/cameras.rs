//! `scatterscan cameras [--json]`: every camera each compiled-in backend
//! finds, and which backends this build has.

use scatterscan::camera::{self, CameraBackend, CameraListing};
use serde::Serialize;

#[derive(clap::Args, Debug)]
pub struct Args {
    /// Print one JSON object instead of a table.
    #[arg(long)]
    pub json: bool,
}

#[derive(Serialize)]
struct Missing {
    backend: &'static str,
    feature: &'static str,
}

#[derive(Serialize)]
struct BackendError {
    backend: &'static str,
    error: String,
}

#[derive(Serialize)]
struct Report {
    compiled: Vec<&'static str>,
    not_compiled: Vec<Missing>,
    cameras: Vec<CameraListing>,
    errors: Vec<BackendError>,
}

fn survey(backends: &[Box<dyn CameraBackend>]) -> Report {
    let mut cameras = Vec::new();
    let mut errors = Vec::new();
    for b in backends {
        match b.enumerate() {
            Ok(list) => cameras.extend(list),
            Err(e) => errors.push(BackendError {
                backend: b.name(),
                error: e.to_string(),
            }),
        }
    }
    Report {
        compiled: backends.iter().map(|b| b.name()).collect(),
        not_compiled: camera::backends_not_compiled()
            .into_iter()
            .map(|(backend, feature)| Missing { backend, feature })
            .collect(),
        cameras,
        errors,
    }
}

fn table(r: &Report) -> String {
    let mut out = format!("backends compiled in: {}\n", r.compiled.join(", "));
    if !r.not_compiled.is_empty() {
        let list: Vec<String> = r
            .not_compiled
            .iter()
            .map(|m| format!("{} (build with --features {})", m.backend, m.feature))
            .collect();
        out += &format!("not compiled in: {}\n", list.join(", "));
    }
    let header = ["ID", "BACKEND", "MODEL", "SERIAL", "VENDOR"];
    let rows: Vec<[&str; 5]> = r
        .cameras
        .iter()
        .map(|c| {
            [
                c.id.as_str(),
                c.backend.as_str(),
                c.model.as_str(),
                c.serial.as_str(),
                c.vendor.as_str(),
            ]
        })
        .collect();
    let mut width = header.map(str::len);
    for row in &rows {
        for (w, cell) in width.iter_mut().zip(row) {
            *w = (*w).max(cell.len());
        }
    }
    let line = |cells: [&str; 5]| {
        let padded: Vec<String> = cells
            .iter()
            .zip(width)
            .map(|(c, w)| format!("{c:<w$}"))
            .collect();
        padded.join("  ").trim_end().to_string() + "\n"
    };
    if rows.is_empty() {
        out += "no cameras found\n";
    } else {
        out += &line(header);
        for row in rows {
            out += &line(row);
        }
    }
    for e in &r.errors {
        out += &format!("{}: could not list cameras: {}\n", e.backend, e.error);
    }
    out
}

pub fn run(args: Args) -> anyhow::Result<()> {
    let report = survey(&camera::backends());
    if args.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        print!("{}", table(&report));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use scatterscan::camera::{Camera, CameraError};

    struct Broken;

    impl CameraBackend for Broken {
        fn name(&self) -> &'static str {
            "broken"
        }
        fn enumerate(&self) -> Result<Vec<CameraListing>, CameraError> {
            Err(CameraError::Device {
                camera: "bus".into(),
                why: "no permission on /dev/bus/usb".into(),
            })
        }
        fn open(&self, id: &str) -> Result<Box<dyn Camera>, CameraError> {
            Err(CameraError::NotFound(id.into()))
        }
    }

    #[test]
    fn lists_the_simulated_camera_and_backend_errors() {
        let backends: Vec<Box<dyn CameraBackend>> = vec![
            Box::new(camera::sim::SimBackend::default()),
            Box::new(Broken),
        ];
        let r = survey(&backends);
        assert_eq!(r.compiled, vec!["sim", "broken"]);
        let t = table(&r);
        assert!(t.starts_with("backends compiled in: sim, broken\n"), "{t}");
        let sim_line = t
            .lines()
            .find(|l| l.starts_with("sim:0"))
            .expect("sim:0 listed");
        assert!(
            sim_line.contains("hw-sim rig") && sim_line.contains("SIM0001"),
            "{sim_line}"
        );
        assert!(
            t.contains("broken: could not list cameras: camera bus: no permission"),
            "{t}"
        );
        #[cfg(not(feature = "aravis"))]
        assert!(t.contains("aravis (build with --features aravis)"), "{t}");
    }

    #[test]
    fn the_default_build_has_the_simulated_backend() {
        let names: Vec<&str> = camera::backends().iter().map(|b| b.name()).collect();
        assert_eq!(names[0], "sim");
    }
}
