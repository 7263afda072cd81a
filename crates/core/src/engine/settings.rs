//! Estimator settings from outside a request: a session's record of them
//! (`extra.estimate` in its manifest, `settings` in `results/estimate.json`),
//! a settings file (`replay --estimator FILE`, JSON or TOML) and
//! command-line flags, layered over the config's `[estimator]` section.
//!
//! There is one shape of settings, [`EstimatorSettings`] (every field
//! optional, unknown fields refused), and one way to turn them into what the
//! estimator runs with, [`EstimatorSettings::resolve`]. This module handles
//! the struct as a whole (through serde), never field by field, so a field
//! added to the struct is read, layered and checked here without a change.
//!
//! A scan records its *resolved* settings ([`EstimatorParams`]), which also
//! hold the settings only the config sets (`min_progress`). A record is
//! read as settings; such a config-only value must equal the config's, since
//! nothing else can set it (a different one is an error naming it, rather
//! than a replay silently estimating with another value).

use super::request::{EstimatorParams, EstimatorSettings};
use crate::config::{Config, ConfigError};
use crate::session::manifest::field_path;
use serde_json::{Map, Value};
use std::path::{Path, PathBuf};

#[derive(Debug, thiserror::Error)]
pub enum SettingsError {
    /// A value that is of the wrong type, unknown, or out of range.
    #[error("{origin}: field `{field}`: {problem}")]
    Field {
        origin: String,
        field: String,
        problem: String,
    },
    #[error("{path}: cannot read the estimator settings: {source}")]
    Read {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    /// Not JSON or TOML at all, or a file of neither kind.
    #[error("{path}: {problem}")]
    File { path: PathBuf, problem: String },
}

/// One source of estimator settings: what it sets, and where it came from.
#[derive(Clone, Debug, PartialEq)]
pub struct SettingsLayer {
    /// Where the settings came from, as errors name it (a file, or
    /// `the command line`).
    pub origin: String,
    /// Field path of the settings inside that origin (`extra.estimate`,
    /// `settings`, or empty for a file holding only settings).
    pub prefix: String,
    pub settings: EstimatorSettings,
    /// Config-only values the origin recorded (what a scan writes besides
    /// the settings, e.g. `min_progress`), checked against the config.
    recorded_config: Map<String, Value>,
}

fn to_object<T: serde::Serialize>(value: &T) -> Map<String, Value> {
    match serde_json::to_value(value) {
        Ok(Value::Object(map)) => map,
        _ => Map::new(),
    }
}

/// The names of the settings a request may set (the keys of
/// [`EstimatorSettings`]).
fn settings_keys() -> Vec<String> {
    to_object(&EstimatorSettings::default())
        .into_iter()
        .map(|(k, _)| k)
        .collect()
}

impl SettingsLayer {
    /// Settings given directly (flags); `origin` names them in errors.
    pub fn new(origin: impl Into<String>, settings: EstimatorSettings) -> SettingsLayer {
        SettingsLayer {
            origin: origin.into(),
            prefix: String::new(),
            settings,
            recorded_config: Map::new(),
        }
    }

    fn field(&self, inner: &str) -> String {
        match (self.prefix.as_str(), inner) {
            (p, "") => p.to_string(),
            ("", i) => i.to_string(),
            (p, i) => format!("{p}.{i}"),
        }
    }

    /// Settings as a session records them at `prefix` of the file `origin`:
    /// an [`EstimatorSettings`] object, or the resolved settings a scan
    /// writes ([`EstimatorParams`]: the same fields plus config-only ones).
    /// `null` (a scan started without an estimate) is no settings: `None`.
    pub fn from_record(
        origin: &Path,
        prefix: &str,
        value: &Value,
    ) -> Result<Option<SettingsLayer>, SettingsError> {
        let origin_s = origin.display().to_string();
        let object = match value {
            Value::Null => return Ok(None),
            Value::Object(o) => o,
            other => {
                return Err(SettingsError::Field {
                    origin: origin_s,
                    field: prefix.to_string(),
                    problem: format!("{other} is not an object of estimator settings"),
                })
            }
        };
        // Keys a scan records that settings cannot hold come from the config.
        let resolved = EstimatorSettings::default()
            .resolve(&Config::default())
            .map(|p| to_object(&p))
            .unwrap_or_default();
        let keys = settings_keys();
        let mut settings = Map::new();
        let mut recorded_config = Map::new();
        for (k, v) in object {
            if resolved.contains_key(k) && !keys.contains(k) {
                recorded_config.insert(k.clone(), v.clone());
            } else {
                settings.insert(k.clone(), v.clone());
            }
        }
        let settings: EstimatorSettings = serde_path_to_error::deserialize(Value::Object(settings))
            .map_err(|e| SettingsError::Field {
                origin: origin_s.clone(),
                field: field_path(prefix, e.path()),
                problem: e.inner().to_string(),
            })?;
        Ok(Some(SettingsLayer {
            origin: origin_s,
            prefix: prefix.to_string(),
            settings,
            recorded_config,
        }))
    }

    /// A settings file: an [`EstimatorSettings`] object as JSON (`.json`) or
    /// TOML (`.toml`, top-level keys).
    pub fn from_file(path: &Path) -> Result<SettingsLayer, SettingsError> {
        let text = std::fs::read_to_string(path).map_err(|source| SettingsError::Read {
            path: path.to_path_buf(),
            source,
        })?;
        let ext = path
            .extension()
            .and_then(|e| e.to_str())
            .map(str::to_ascii_lowercase);
        let origin = path.display().to_string();
        let field_error = |field: String, problem: String| SettingsError::Field {
            origin: origin.clone(),
            field,
            problem,
        };
        let settings: EstimatorSettings = match ext.as_deref() {
            Some("json") => {
                let mut de = serde_json::Deserializer::from_str(&text);
                serde_path_to_error::deserialize(&mut de).map_err(|e| {
                    let at = format!(
                        "{} (line {}, column {})",
                        crate::session::manifest::json_message(e.inner()),
                        e.inner().line(),
                        e.inner().column()
                    );
                    use serde_json::error::Category;
                    let syntax = matches!(e.inner().classify(), Category::Syntax | Category::Eof);
                    match e.path().to_string().as_str() {
                        _ if syntax => SettingsError::File {
                            path: path.to_path_buf(),
                            problem: format!("not JSON: {at}"),
                        },
                        "" | "." => SettingsError::File {
                            path: path.to_path_buf(),
                            problem: at,
                        },
                        _ => field_error(field_path("", e.path()), at),
                    }
                })?
            }
            Some("toml") => serde_path_to_error::deserialize(toml::Deserializer::new(&text))
                .map_err(|e| match e.path().to_string().as_str() {
                    "" | "." => SettingsError::File {
                        path: path.to_path_buf(),
                        problem: e.inner().to_string(),
                    },
                    _ => field_error(field_path("", e.path()), e.inner().message().to_string()),
                })?,
            _ => {
                return Err(SettingsError::File {
                    path: path.to_path_buf(),
                    problem: "estimator settings are a .json or a .toml file".into(),
                })
            }
        };
        Ok(SettingsLayer {
            origin,
            prefix: String::new(),
            settings,
            recorded_config: Map::new(),
        })
    }

    /// A range error of `resolve` as an error of this layer (the config's
    /// `estimator.<name>` is this layer's `<prefix>.<name>`).
    fn range_error(&self, e: ConfigError) -> SettingsError {
        match e {
            ConfigError::Invalid { field, value, why } => SettingsError::Field {
                origin: self.origin.clone(),
                field: self.field(field.strip_prefix("estimator.").unwrap_or(field)),
                problem: format!("{value}: {why}"),
            },
            other => SettingsError::Field {
                origin: self.origin.clone(),
                field: self.field(""),
                problem: other.to_string(),
            },
        }
    }
}

/// `over` on top of `base`: every field `over` sets (leaves other than at
/// its default, unset) wins.
pub fn layered(base: &EstimatorSettings, over: &EstimatorSettings) -> EstimatorSettings {
    let unset = to_object(&EstimatorSettings::default());
    let mut merged = to_object(base);
    for (k, v) in to_object(over) {
        if unset.get(&k) != Some(&v) {
            merged.insert(k, v);
        }
    }
    serde_json::from_value(Value::Object(merged)).unwrap_or_else(|_| over.clone())
}

/// The settings `layers` (lowest first) resolve to over `config`: each
/// layer's values are checked on their own (so an error names the layer
/// that gave the value), then all are layered and resolved.
pub fn resolve_layers(
    layers: &[SettingsLayer],
    config: &Config,
) -> Result<EstimatorParams, SettingsError> {
    let mut merged = EstimatorSettings::default();
    for layer in layers {
        layer
            .settings
            .resolve(config)
            .map_err(|e| layer.range_error(e))?;
        merged = layered(&merged, &layer.settings);
    }
    let params = merged.resolve(config).map_err(|e| SettingsError::Field {
        origin: "the layered estimator settings".into(),
        field: String::new(),
        problem: e.to_string(),
    })?;
    let used = to_object(&params);
    for layer in layers {
        for (k, v) in &layer.recorded_config {
            let ours = used.get(k).cloned().unwrap_or(Value::Null);
            if !same_value(v, &ours) {
                return Err(SettingsError::Field {
                    origin: layer.origin.clone(),
                    field: layer.field(k),
                    problem: format!(
                        "{v} was recorded, but only the config sets {k} ([estimator] {k}) \
                         and the config in use gives {ours}; give a config with {k} = {v} \
                         (replay --config FILE)"
                    ),
                });
            }
        }
    }
    Ok(params)
}

/// JSON equality, numbers compared as f64 (`1` and `1.0` are the same).
fn same_value(a: &Value, b: &Value) -> bool {
    match (a.as_f64(), b.as_f64()) {
        (Some(x), Some(y)) => x == y,
        _ => a == b,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    fn record(v: Value) -> Result<Option<SettingsLayer>, SettingsError> {
        SettingsLayer::from_record(Path::new("m/manifest.json"), "extra.estimate", &v)
    }

    #[test]
    fn a_later_layer_overrides_only_what_it_sets() {
        let c = Config::default();
        let low = record(json!({"gaussians": 3, "heldout": 0}))
            .unwrap()
            .unwrap();
        let high = SettingsLayer::new(
            "the command line",
            serde_json::from_value(json!({"gaussians": 5})).unwrap(),
        );
        let p = resolve_layers(&[low, high], &c).unwrap();
        assert_eq!(p.gaussians, 5);
        assert_eq!(p.heldout, 0);
        assert_eq!(p.max_outer_iterations, c.estimator.max_outer_iterations);
    }

    #[test]
    fn a_scans_record_reads_back_and_its_config_only_values_must_agree() {
        let c = Config::default();
        let scan = EstimatorSettings {
            gaussians: Some(4),
            ..Default::default()
        }
        .resolve(&c)
        .unwrap();
        let v = serde_json::to_value(&scan).unwrap();
        let layer = record(v.clone()).unwrap().unwrap();
        assert_eq!(resolve_layers(&[layer], &c).unwrap(), scan);
        let mut other = v;
        other["min_progress"] = json!(0.25);
        let layer = record(other).unwrap().unwrap();
        let e = resolve_layers(&[layer], &c).unwrap_err().to_string();
        assert!(e.contains("extra.estimate.min_progress"), "{e}");
        assert!(e.contains("m/manifest.json"), "{e}");
        assert!(record(Value::Null).unwrap().is_none());
    }

    /// The refit is the config's choice, unset the input's: a record of
    /// another choice is refused naming it, and a config that makes it
    /// replays it. A record from before the choice existed has nothing to
    /// check, and reads as refitted.
    #[test]
    fn a_recorded_refit_must_be_the_configs() {
        let c = Config::default();
        let scan = EstimatorSettings::default().resolve(&c).unwrap();
        // Unset, and so recorded: by the input, whichever input a replay
        // then estimates.
        assert_eq!(scan.refit_with_held_out, None);
        let refits = |p: &EstimatorParams| {
            crate::engine::process::estimator_config(p, 4.0).refit_with_held_out
        };
        assert!(!refits(&scan), "a joint fit is not refitted");
        let separated = EstimatorParams {
            input: crate::config::EstimatorInput::Separated,
            ..scan.clone()
        };
        assert!(refits(&separated), "a fit of 32 patterns is");
        let layer = record(serde_json::to_value(&separated).unwrap())
            .unwrap()
            .unwrap();
        assert_eq!(resolve_layers(&[layer], &c).unwrap(), separated);

        let mut refitted = serde_json::to_value(&scan).unwrap();
        refitted["refit_with_held_out"] = json!(true);
        let layer = record(refitted.clone()).unwrap().unwrap();
        let e = resolve_layers(std::slice::from_ref(&layer), &c)
            .unwrap_err()
            .to_string();
        assert!(e.contains("extra.estimate.refit_with_held_out"), "{e}");
        let mut refitting = Config::default();
        refitting.estimator.refit_with_held_out = Some(true);
        let p = resolve_layers(&[layer], &refitting).unwrap();
        assert!(refits(&p));

        let mut before = refitted;
        before
            .as_object_mut()
            .unwrap()
            .remove("refit_with_held_out");
        let params: EstimatorParams = serde_json::from_value(before.clone()).unwrap();
        assert_eq!(
            params.refit_with_held_out,
            Some(true),
            "an older record was refitted"
        );
        let layer = record(before).unwrap().unwrap();
        assert_eq!(
            resolve_layers(&[layer], &c).unwrap().refit_with_held_out,
            None
        );
    }

    #[test]
    fn unknown_mistyped_and_out_of_range_settings_name_their_field() {
        let c = Config::default();
        let e = record(json!({"gausians": 4})).unwrap_err().to_string();
        assert!(
            e.contains("extra.estimate") && e.contains("gausians"),
            "{e}"
        );
        let e = record(json!({"heldout": "two"})).unwrap_err().to_string();
        assert!(e.contains("`extra.estimate.heldout`"), "{e}");
        let e = record(json!(7)).unwrap_err().to_string();
        assert!(e.contains("`extra.estimate`"), "{e}");
        let layer = record(json!({"gaussians": 0})).unwrap().unwrap();
        let e = resolve_layers(&[layer], &c).unwrap_err().to_string();
        assert!(
            e.contains("m/manifest.json: field `extra.estimate.gaussians`: 0"),
            "{e}"
        );
    }

    #[test]
    fn settings_files_are_json_or_toml() {
        let dir = tempfile::tempdir().unwrap();
        let json_file = dir.path().join("e.json");
        std::fs::write(&json_file, r#"{"gaussians": 2, "heldout": 0}"#).unwrap();
        let toml_file = dir.path().join("e.toml");
        std::fs::write(&toml_file, "gaussians = 2\nheldout = 0\n").unwrap();
        let a = SettingsLayer::from_file(&json_file).unwrap();
        let b = SettingsLayer::from_file(&toml_file).unwrap();
        assert_eq!(a.settings, b.settings);
        assert_eq!(a.settings.gaussians, Some(2));
        std::fs::write(&toml_file, "gaussians = 2\nspeed = 1\n").unwrap();
        let e = SettingsLayer::from_file(&toml_file)
            .unwrap_err()
            .to_string();
        assert!(e.contains("e.toml") && e.contains("speed"), "{e}");
        std::fs::write(&toml_file, "target_rel_residual = nan\n").unwrap();
        let layer = SettingsLayer::from_file(&toml_file).unwrap();
        let e = resolve_layers(&[layer], &Config::default())
            .unwrap_err()
            .to_string();
        assert!(e.contains("`target_rel_residual`"), "{e}");
        std::fs::write(&json_file, r#"{"gaussians": 3,"#).unwrap();
        let e = SettingsLayer::from_file(&json_file)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("e.json: not JSON") && !e.contains("field"),
            "{e}"
        );
        std::fs::write(&toml_file, "gaussians = [\n").unwrap();
        let e = SettingsLayer::from_file(&toml_file)
            .unwrap_err()
            .to_string();
        assert!(e.contains("e.toml") && !e.contains("field"), "{e}");
        let txt = dir.path().join("e.txt");
        std::fs::write(&txt, "{}").unwrap();
        assert!(SettingsLayer::from_file(&txt).is_err());
    }
}
