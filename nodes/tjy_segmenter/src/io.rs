//! Model files: `BASE.json` (what the network is: its [`NetConfig`] and class names) and
//! `BASE.bpk` (burnpack weights). Loading checks both and names what is wrong: a missing
//! file, a config that is not one, weights of another shape, a corrupt weights file.

use crate::config::NetConfig;
use crate::model::TjyRoadNet;
use burn::module::Module;
use burn::tensor::Device;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// The format tag written into every model's JSON.
pub const FORMAT: &str = "tjyroad-segmenter/1";

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct ModelMeta {
    format: String,
    net: NetConfig,
    parameters: usize,
}

/// Why a model cannot be saved or loaded.
#[derive(Debug, thiserror::Error)]
pub enum ModelError {
    #[error("{path}: {source}")]
    Io { path: PathBuf, source: std::io::Error },
    #[error("{path}: not a tjyroad model description: {message}")]
    Meta { path: PathBuf, message: String },
    #[error(
        "{path}: weights do not fit the network described beside them (wrong shape or missing tensors): {message}"
    )]
    Shape { path: PathBuf, message: String },
    #[error("{path}: unreadable weights file (corrupt or not burnpack): {message}")]
    Record { path: PathBuf, message: String },
}

fn with_ext(base: &Path, ext: &str) -> PathBuf {
    let mut s = base.as_os_str().to_owned();
    s.push(ext);
    PathBuf::from(s)
}

/// The two files of model `base` (`base` may already end in `.json` or `.bpk`).
pub fn model_paths(base: &Path) -> (PathBuf, PathBuf) {
    let s = base.to_string_lossy();
    let stem =
        s.strip_suffix(".json").or_else(|| s.strip_suffix(".bpk")).map_or_else(|| base.to_path_buf(), PathBuf::from);
    (with_ext(&stem, ".json"), with_ext(&stem, ".bpk"))
}

/// Writes `BASE.json` and `BASE.bpk`.
///
/// # Errors
/// [`ModelError::Io`] / [`ModelError::Record`] naming the file.
pub fn save_model(model: &TjyRoadNet, net: &NetConfig, base: &Path) -> Result<(), ModelError> {
    let (json, bpk) = model_paths(base);
    make_parent(&json)?;
    // Weights first, description last: a description means the weights beside it are whole.
    let tmp = with_ext(&bpk, ".tmp");
    model.clone().save_file(&tmp).map_err(|e| ModelError::Record { path: tmp.clone(), message: e.to_string() })?;
    std::fs::rename(&tmp, &bpk).map_err(|source| ModelError::Io { path: bpk.clone(), source })?;
    write_description(net, model.num_params(), &json)
}

/// Writes model `from`'s weights file unchanged under `base` (nothing to copy when it is
/// the same file), then `BASE.json` describing it as `net`: a new description of the same
/// weights (e.g. calibration offsets), with no rewrite of the weights' bytes.
///
/// # Errors
/// [`ModelError::Io`] naming the file.
pub fn save_description(from: &Path, net: &NetConfig, parameters: usize, base: &Path) -> Result<(), ModelError> {
    let (_, src) = model_paths(from);
    let (json, bpk) = model_paths(base);
    make_parent(&json)?;
    let same = matches!((src.canonicalize(), bpk.canonicalize()), (Ok(a), Ok(b)) if a == b);
    if !same {
        let tmp = with_ext(&bpk, ".tmp");
        std::fs::copy(&src, &tmp).map_err(|source| ModelError::Io { path: src.clone(), source })?;
        std::fs::rename(&tmp, &bpk).map_err(|source| ModelError::Io { path: bpk.clone(), source })?;
    }
    write_description(net, parameters, &json)
}

fn make_parent(path: &Path) -> Result<(), ModelError> {
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).map_err(|source| ModelError::Io { path: dir.to_path_buf(), source })?;
    }
    Ok(())
}

fn write_description(net: &NetConfig, parameters: usize, json: &Path) -> Result<(), ModelError> {
    let meta = ModelMeta { format: FORMAT.into(), net: net.clone(), parameters };
    let text = serde_json::to_string_pretty(&meta)
        .map_err(|e| ModelError::Meta { path: json.to_path_buf(), message: e.to_string() })?;
    std::fs::write(json, text).map_err(|source| ModelError::Io { path: json.to_path_buf(), source })
}

/// Reads the description of model `base`.
///
/// # Errors
/// [`ModelError::Io`] or [`ModelError::Meta`].
pub fn load_config(base: &Path) -> Result<NetConfig, ModelError> {
    let (json, _) = model_paths(base);
    let text = std::fs::read_to_string(&json).map_err(|source| ModelError::Io { path: json.clone(), source })?;
    let meta: ModelMeta =
        serde_json::from_str(&text).map_err(|e| ModelError::Meta { path: json.clone(), message: e.to_string() })?;
    if meta.format != FORMAT {
        return Err(ModelError::Meta { path: json, message: format!("format '{}', expected '{FORMAT}'", meta.format) });
    }
    meta.net.validate().map_err(|message| ModelError::Meta { path: json, message })?;
    Ok(meta.net)
}

/// Loads model `base` onto `device`.
///
/// # Errors
/// [`ModelError`] naming the file and what is wrong with it.
pub fn load_model(base: &Path, device: &Device) -> Result<(TjyRoadNet, NetConfig), ModelError> {
    let net = load_config(base)?;
    let (_, bpk) = model_paths(base);
    if !bpk.exists() {
        return Err(ModelError::Io {
            path: bpk,
            source: std::io::Error::new(std::io::ErrorKind::NotFound, "no weights file"),
        });
    }
    let record = burn::store::ModuleRecord::load(&bpk)
        .map_err(|e| ModelError::Record { path: bpk.clone(), message: e.to_string() })?;
    let model = TjyRoadNet::new(&net, device)
        .try_load_record(record)
        .map_err(|e| ModelError::Shape { path: bpk.clone(), message: e.to_string() })?;
    Ok((model, net))
}

/// Resolves `laser|image|kitti` to a shipped model: `$TJY_MODELS/NAME`, `./models/NAME`,
/// or the source tree's `models/NAME` (the first that exists); anything else is a path.
pub fn resolve_model(name: &str) -> PathBuf {
    if !matches!(name, "laser" | "image" | "kitti") {
        return PathBuf::from(name);
    }
    let mut dirs = Vec::new();
    if let Some(d) = std::env::var_os("TJY_MODELS") {
        dirs.push(PathBuf::from(d));
    }
    dirs.push(PathBuf::from("models"));
    dirs.push(Path::new(env!("CARGO_MANIFEST_DIR")).join("../../models"));
    for d in &dirs {
        if d.join(format!("{name}.json")).exists() {
            return d.join(name);
        }
    }
    dirs[0].join(name)
}
