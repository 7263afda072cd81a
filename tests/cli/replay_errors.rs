//! `scatterscan replay` on recorded sessions that were damaged or edited by
//! hand: each is a clear error naming the input's file (and the field or
//! line), never the copy being written, a non-zero exit and no panic. The
//! output directory then holds nothing, or a replay marked failed with that
//! reason, never one that looks complete; once the input is repaired, a
//! rerun into the same `--out` replaces that failed replay. A directory in `--out` that is not
//! an earlier replay is never replaced.

use crate::edit_json;
use crate::service_support::{final_status, run_cli, Server, QUICK_RIG};
use std::path::{Path, PathBuf};

fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap().map_while(Result::ok) {
        let target = to.join(e.file_name());
        if e.file_type().unwrap().is_dir() {
            copy_dir(&e.path(), &target);
        } else {
            std::fs::copy(e.path(), &target).unwrap();
        }
    }
}

fn first_raw(dir: &Path) -> PathBuf {
    let mut raws: Vec<PathBuf> = std::fs::read_dir(dir.join("raw"))
        .unwrap()
        .map_while(Result::ok)
        .map(|e| e.path())
        .collect();
    raws.sort();
    raws.remove(0)
}

type Damage = Box<dyn Fn(&Path)>;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn damaged_or_hand_edited_sessions_are_clear_errors_naming_file_and_field() {
    let server = Server::start(QUICK_RIG);
    let (s, job) = server.post("/v1/references", "{}").await;
    assert_eq!(s, 202, "{job}");
    let id = job["id"].as_str().unwrap().to_string();
    let events = server.follow(&id, |_, _| true).await;
    assert_eq!(final_status(&events)["state"], "completed");
    let good = server.state_dir().join(&id);
    let work = tempfile::tempdir().unwrap();

    // The undamaged copy replays, identical: the cases below fail for their
    // damage alone.
    let copy = work.path().join("good").join(&id);
    copy_dir(&good, &copy);
    let out = work.path().join("good-out");
    let (ok, stdout, stderr) = run_cli(
        &[
            "replay",
            copy.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
        ],
        work.path(),
    );
    assert!(ok, "{stdout}{stderr}");

    let cases: Vec<(&str, Damage, &[&str])> = vec![
        (
            "manifest not JSON",
            Box::new(|d| std::fs::write(d.join("manifest.json"), "{\"id\": ").unwrap()),
            &["manifest.json"],
        ),
        (
            "manifest field of the wrong type",
            Box::new(|d| {
                edit_json(&d.join("manifest.json"), |v| {
                    v["rig"]["roi"]["width"] = "wide".into()
                })
            }),
            &["manifest.json", "width"],
        ),
        (
            "manifest with an unknown field",
            Box::new(|d| {
                edit_json(&d.join("manifest.json"), |v| {
                    v["rig"]["colour"] = "blue".into()
                })
            }),
            &["manifest.json", "colour"],
        ),
        (
            "negative exposure in the bracket",
            Box::new(|d| {
                edit_json(&d.join("manifest.json"), |v| {
                    v["rig"]["exposure_bracket_s"][0] = (-1.0).into()
                })
            }),
            &["manifest.json", "exposure_bracket_s"],
        ),
        (
            "journal line cut in the middle",
            Box::new(|d| {
                let p = d.join("frames.jsonl");
                let text = std::fs::read_to_string(&p).unwrap();
                let mut lines: Vec<&str> = text.lines().collect();
                let cut = &lines[3][..lines[3].len() / 2];
                lines[3] = cut;
                std::fs::write(&p, lines.join("\n") + "\n").unwrap();
            }),
            &["frames.jsonl", "line 4"],
        ),
        (
            "raw frame truncated",
            Box::new(|d| {
                let p = first_raw(d);
                let bytes = std::fs::read(&p).unwrap();
                std::fs::write(&p, &bytes[..bytes.len() / 2]).unwrap();
            }),
            &["raw/"],
        ),
        (
            "raw frame missing",
            Box::new(|d| std::fs::remove_file(first_raw(d)).unwrap()),
            &["raw/"],
        ),
        (
            "sensor model missing",
            Box::new(|d| {
                edit_json(&d.join("manifest.json"), |v| {
                    v["rig"]["sensor_model"] = serde_json::Value::Null
                })
            }),
            &["manifest.json", "field `rig.sensor_model`:"],
        ),
        (
            "sensor model field of the wrong type",
            Box::new(|d| {
                edit_json(&d.join("manifest.json"), |v| {
                    v["rig"]["sensor_model"]["read_noise_e"] = "low".into()
                })
            }),
            &["manifest.json", "field `rig.sensor_model.read_noise_e`:"],
        ),
        (
            "pixel format missing",
            Box::new(|d| {
                edit_json(&d.join("manifest.json"), |v| {
                    let camera = v["rig"]["camera"].as_object_mut().unwrap();
                    camera.remove("pixel_format");
                })
            }),
            &["manifest.json", "rig.camera.pixel_format"],
        ),
    ];
    let mut partial_replays = 0;
    for (what, damage, mentions) in cases {
        let dir = work.path().join(what.replace(' ', "-")).join(&id);
        copy_dir(&good, &dir);
        damage(&dir);
        let out = work.path().join(format!("{}-out", what.replace(' ', "-")));
        let (ok, stdout, stderr) = run_cli(
            &[
                "replay",
                dir.to_str().unwrap(),
                "--out",
                out.to_str().unwrap(),
            ],
            work.path(),
        );
        assert!(!ok, "{what}: replay must fail: {stdout}");
        assert!(!stderr.contains("panicked"), "{what}: {stderr}");
        assert!(
            stderr.contains(dir.to_str().unwrap()),
            "{what}: the error should name the input session {}: {stderr}",
            dir.display()
        );
        assert!(
            !stderr.contains(out.to_str().unwrap()),
            "{what}: the error names the replay being written: {stderr}"
        );
        assert!(!stderr.contains("..`"), "{what}: a stray `..` in {stderr}");
        for m in mentions {
            assert!(
                stderr.contains(m),
                "{what}: the error should name {m:?}: {stderr}"
            );
        }
        if let Ok(replayed) = scatterscan::session::Session::open(&out.join(&id)) {
            match replayed.status() {
                scatterscan::session::Status::Failed { reason } => {
                    for m in mentions {
                        assert!(reason.contains(m), "{what}: recorded reason {reason:?}");
                    }
                }
                other => panic!("{what}: the partial replay is marked {other:?}"),
            }
        } else {
            let written = std::fs::read_dir(&out).map(|d| d.count()).unwrap_or(0);
            assert_eq!(written, 0, "{what}: replay wrote into {}", out.display());
            // Nothing to replace: a replay into an empty --out is the
            // undamaged copy's, above.
            continue;
        }
        // Repaired, the session replays into the same --out, over the
        // failed partial replay.
        partial_replays += 1;
        copy_dir(&good, &dir);
        let (ok, stdout, stderr) = run_cli(
            &[
                "replay",
                dir.to_str().unwrap(),
                "--out",
                out.to_str().unwrap(),
            ],
            work.path(),
        );
        assert!(
            ok,
            "{what}: the rerun after repair failed: {stdout}{stderr}"
        );
        let replayed = scatterscan::session::Session::open(&out.join(&id)).unwrap();
        assert_eq!(
            replayed.status(),
            &scatterscan::session::Status::Completed,
            "{what}"
        );
    }

    assert!(
        partial_replays > 0,
        "no damage left a partial replay to replace"
    );

    // A session in --out that is not a replay is refused and left as it is,
    // and so is an --out that would hold the input itself.
    let blocked = work.path().join("blocked");
    copy_dir(&good, &blocked.join(&id));
    let before = std::fs::read(blocked.join(&id).join("manifest.json")).unwrap();
    let (ok, _, stderr) = run_cli(
        &[
            "replay",
            copy.to_str().unwrap(),
            "--out",
            blocked.to_str().unwrap(),
        ],
        work.path(),
    );
    assert!(!ok);
    assert!(
        stderr.contains("is not a replay") && stderr.contains("another --out"),
        "{stderr}"
    );
    assert_eq!(
        std::fs::read(blocked.join(&id).join("manifest.json")).unwrap(),
        before
    );
    let (ok, _, stderr) = run_cli(
        &[
            "replay",
            copy.to_str().unwrap(),
            "--out",
            copy.parent().unwrap().to_str().unwrap(),
        ],
        work.path(),
    );
    assert!(!ok);
    assert!(stderr.contains("is a session being replayed"), "{stderr}");
    let input = scatterscan::session::Session::open(&copy).unwrap();
    assert_eq!(input.status(), &scatterscan::session::Status::Completed);
}
