//! Typed node parameters: a YAML mapping (inline in a launch file, or the
//! `ros__parameters` section of a ROS 2 parameter file) deserialised into the node's
//! `Config`, which rejects unknown keys.

use serde::de::DeserializeOwned;
use std::path::Path;

#[derive(Debug, thiserror::Error)]
pub enum ParamError {
    #[error("parameter file {path}: {source}")]
    Io { path: String, source: std::io::Error },
    #[error("parameter file {path}: {source}")]
    Yaml { path: String, source: serde_yaml::Error },
    #[error("parameter file {path}: no `{node}: ros__parameters:` section (nor `/**:`)")]
    NoSection { path: String, node: String },
    #[error("parameters of node {node}: {source}")]
    Invalid { node: String, source: serde_yaml::Error },
    #[error("parameter `{name}` of node {node}: {source}")]
    Value { node: String, name: String, source: serde_yaml::Error },
}

/// A node's parameters, as a YAML mapping.
#[derive(Debug, Clone, Default)]
pub struct Params {
    values: serde_yaml::Mapping,
}

impl Params {
    pub fn new() -> Self {
        Self::default()
    }

    pub fn from_mapping(values: serde_yaml::Mapping) -> Self {
        Self { values }
    }

    /// Read the section of a ROS 2 parameter file for `node` (a bare name or
    /// `/ns/name`), falling back to the wildcard `/**`.
    pub fn from_ros_file(path: &Path, node: &str) -> Result<Self, ParamError> {
        let p = path.display().to_string();
        let text = std::fs::read_to_string(path).map_err(|source| ParamError::Io { path: p.clone(), source })?;
        let doc: serde_yaml::Value =
            serde_yaml::from_str(&text).map_err(|source| ParamError::Yaml { path: p.clone(), source })?;
        let bare = node.rsplit('/').next().unwrap_or(node);
        let mut merged = serde_yaml::Mapping::new();
        let mut found = false;
        for key in ["/**", bare, node] {
            if let Some(section) = doc.get(key).and_then(|s| s.get("ros__parameters")).and_then(|s| s.as_mapping()) {
                found = true;
                for (k, v) in section {
                    merged.insert(k.clone(), v.clone());
                }
            }
        }
        if !found {
            return Err(ParamError::NoSection { path: p, node: node.to_string() });
        }
        Ok(Self { values: merged })
    }

    /// Overlay `other` (later wins), as inline launch-file params override a file.
    pub fn merged_with(mut self, other: &Params) -> Self {
        for (k, v) in &other.values {
            self.values.insert(k.clone(), v.clone());
        }
        self
    }

    pub fn set(&mut self, name: &str, value: impl Into<serde_yaml::Value>) {
        self.values.insert(serde_yaml::Value::String(name.to_string()), value.into());
    }

    /// One parameter, typed; `None` when absent.
    pub fn get<T: DeserializeOwned>(&self, node: &str, name: &str) -> Result<Option<T>, ParamError> {
        match self.values.get(name) {
            None => Ok(None),
            Some(v) => serde_yaml::from_value(v.clone()).map(Some).map_err(|source| ParamError::Value {
                node: node.into(),
                name: name.into(),
                source,
            }),
        }
    }

    /// All parameters as the node's `Config` (its serde defaults fill what is absent;
    /// `deny_unknown_fields` on the Config turns a typo into an error naming the key).
    pub fn to_config<C: DeserializeOwned>(&self, node: &str) -> Result<C, ParamError> {
        serde_yaml::from_value(serde_yaml::Value::Mapping(self.values.clone()))
            .map_err(|source| ParamError::Invalid { node: node.into(), source })
    }

    pub fn mapping(&self) -> &serde_yaml::Mapping {
        &self.values
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[derive(Debug, serde::Deserialize, PartialEq)]
    #[serde(deny_unknown_fields)]
    struct Cfg {
        #[serde(default = "ten")]
        tile_length_m: f64,
        #[serde(default)]
        verbose: bool,
    }
    fn ten() -> f64 {
        10.0
    }

    #[test]
    fn config_defaults_and_unknown_keys() {
        let mut p = Params::new();
        p.set("verbose", true);
        assert_eq!(p.to_config::<Cfg>("n").unwrap(), Cfg { tile_length_m: 10.0, verbose: true });
        p.set("tile_lenght_m", 3.0);
        let e = p.to_config::<Cfg>("n").unwrap_err().to_string();
        assert!(e.contains("tile_lenght_m"), "{e}");
    }

    #[test]
    fn ros_parameter_file_sections() {
        let dir = std::env::temp_dir().join(format!("tjy_params_{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let f = dir.join("p.yaml");
        std::fs::write(
            &f,
            "/**:\n  ros__parameters:\n    verbose: true\ningest:\n  ros__parameters:\n    tile_length_m: 20.0\n",
        )
        .unwrap();
        let p = Params::from_ros_file(&f, "/ingest").unwrap();
        assert_eq!(p.to_config::<Cfg>("ingest").unwrap(), Cfg { tile_length_m: 20.0, verbose: true });
        assert!(matches!(Params::from_ros_file(&dir.join("none.yaml"), "x"), Err(ParamError::Io { .. })));
        std::fs::remove_dir_all(&dir).ok();
    }
}
