//! The example configuration shipped as /etc/scatterscan/scatterscan.toml
//! must stay in step with the config parser: it parses, every field the
//! parser knows is documented in it, every setting has an explanation above
//! it, and every commented-out alternative ("#key = value") is itself valid.

use scatterscan::config::Config;
use std::collections::BTreeSet;
use std::path::Path;

const EXAMPLE: &str = include_str!("../../systemd/scatterscan.toml");
const EXAMPLE_PATH: &str = "systemd/scatterscan.toml";

/// One `key = value` line of the example, active or commented out.
struct Setting {
    line_no: usize,
    section: String,
    key: String,
    /// The line with any leading '#' removed.
    assignment: String,
    commented_out: bool,
}

fn settings() -> Vec<Setting> {
    let mut section = String::new();
    let mut out = Vec::new();
    for (i, raw) in EXAMPLE.lines().enumerate() {
        let line = raw.trim_end();
        if let Some(name) = line.strip_prefix('[').and_then(|l| l.strip_suffix(']')) {
            section = name.to_string();
            continue;
        }
        // Prose comments are "# text"; a commented-out setting is "#key = ..".
        let (body, commented_out) = match line.strip_prefix('#') {
            Some(rest) if rest.starts_with(|c: char| c.is_ascii_lowercase()) => (rest, true),
            Some(_) => continue,
            None => (line, false),
        };
        let Some((key, _)) = body.split_once('=') else {
            continue;
        };
        let key = key.trim();
        if key.is_empty()
            || !key
                .chars()
                .all(|c| c.is_ascii_lowercase() || c == '_' || c.is_ascii_digit())
        {
            continue;
        }
        out.push(Setting {
            line_no: i + 1,
            section: section.clone(),
            key: key.to_string(),
            assignment: body.to_string(),
            commented_out,
        });
    }
    out
}

#[test]
fn example_parses_and_is_the_documented_default_rig() {
    let config =
        Config::from_toml(EXAMPLE, Path::new(EXAMPLE_PATH)).unwrap_or_else(|e| panic!("{e}"));
    // The installed file must be safe as shipped: loopback only, no token
    // needed, simulated hardware until the lab switches it.
    assert!(
        config.server.listen.ip().is_loopback(),
        "{}",
        config.server.listen
    );
    assert!(config.is_simulated());
    assert!(
        config.server.state_dir.as_os_str().is_empty(),
        "state_dir must defer to StateDirectory="
    );
    assert_eq!(config.bearer_token().expect("no token configured"), None);
}

#[test]
fn every_config_field_is_documented_in_the_example() {
    // Field names from the parser's own serialisation (JSON keeps `None`
    // fields as null, so optional fields are listed too).
    let defaults = serde_json::to_value(Config::default()).expect("config serialises");
    let mut fields = BTreeSet::new();
    for (section, table) in defaults.as_object().expect("a table of sections") {
        let table = table
            .as_object()
            .unwrap_or_else(|| panic!("[{section}] is not a table"));
        for key in table.keys() {
            fields.insert(format!("{section}.{key}"));
        }
    }
    assert!(fields.len() > 20, "suspiciously few fields: {fields:?}");
    let documented: BTreeSet<String> = settings()
        .iter()
        .map(|s| format!("{}.{}", s.section, s.key))
        .collect();
    let missing: Vec<_> = fields.difference(&documented).collect();
    assert!(
        missing.is_empty(),
        "fields missing from {EXAMPLE_PATH}: {missing:?}"
    );
    let unknown: Vec<_> = documented.difference(&fields).collect();
    assert!(
        unknown.is_empty(),
        "{EXAMPLE_PATH} sets fields the parser does not know: {unknown:?}"
    );
}

#[test]
fn every_setting_has_an_explanation_above_it() {
    let lines: Vec<&str> = EXAMPLE.lines().collect();
    for s in settings() {
        // Walk up over alternatives of the same setting to the prose above.
        let mut k = s.line_no - 1;
        let mut explained = false;
        while k > 0 {
            let above = lines[k - 1].trim_end();
            if above.starts_with("# ") {
                explained = true;
                break;
            }
            let is_setting_line = !above.is_empty() && !above.starts_with('[');
            if !is_setting_line {
                break;
            }
            k -= 1;
        }
        assert!(
            explained,
            "{EXAMPLE_PATH}:{}: `{}` has no comment above it",
            s.line_no, s.key
        );
    }
}

#[test]
fn every_commented_out_alternative_is_valid_on_its_own() {
    let alternatives: Vec<_> = settings().into_iter().filter(|s| s.commented_out).collect();
    assert!(
        alternatives.len() >= 8,
        "expected the lab alternatives to be shown"
    );
    for s in alternatives {
        let doc = format!("[{}]\n{}\n", s.section, s.assignment);
        let result = Config::from_toml(&doc, Path::new(EXAMPLE_PATH));
        if s.key == "calibration" {
            // Names a file `scatterscan calibrate` writes on the lab PC: the
            // key and value are accepted, and the missing file is named.
            let e = result.expect_err("no calibration file sits beside the example");
            assert!(
                e.to_string()
                    .contains("cannot read config file systemd/projector-calibration.json"),
                "{e}"
            );
            continue;
        }
        if let Err(e) = result {
            panic!(
                "{EXAMPLE_PATH}:{}: enabling `{}` gives: {e}",
                s.line_no, s.assignment
            );
        }
    }
}

#[test]
fn a_misspelt_key_in_the_example_would_be_refused() {
    // Guards the premise of the tests above: the parser rejects unknown keys,
    // so parsing the example really checks its key names.
    let broken = EXAMPLE.replacen("settle_s = ", "settle_seconds = ", 1);
    assert_ne!(broken, EXAMPLE);
    let err = Config::from_toml(&broken, Path::new(EXAMPLE_PATH)).unwrap_err();
    assert!(err.to_string().contains("settle_seconds"), "{err}");
}
