//! d3d-data: offline datasets on disk, read into [`d3d_core::Dataset`] (D4RL layout in memory).
//!
//! - [`read_d4rl`] / [`write_d4rl`]: D4RL HDF5 files (`observations`, `actions`, `rewards`,
//!   `terminals`, `timeouts`, optional `next_observations`, `infos/*`, `metadata/*`), as listed
//!   in ../shared/design/reference-facts.md ("Datasets").
//! - [`read_minari`]: Minari datasets (`<dataset_id>/data/main_data.hdf5`, one `episode_{id}`
//!   group per episode with T+1 observations and T actions, rewards, terminations, truncations;
//!   `data/metadata.json`), flattened into the D4RL layout.
//! - [`read_any`]: picks the format; [`info`]: the summary numbers (and D4RL normalized score).
//!
//! Every error is a [`DataError`]: one line that names the file and the problem. Nothing here
//! panics on a bad file.

mod d4rl;
mod h5;
mod minari;

use std::path::{Path, PathBuf};

use d3d_core::{Dataset, DatasetError, DatasetStats};

pub use d4rl::{read_d4rl, write_d4rl};
pub use minari::read_minari;

/// A file that could not be read or written, and why. Displays as `<path>: <problem>`.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{}: {kind}", path.display())]
pub struct DataError {
    pub path: PathBuf,
    pub kind: DataErrorKind,
}

/// The problem of a [`DataError`]; keys are paths inside the HDF5 file.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum DataErrorKind {
    #[error("no such file or directory")]
    NotFound,
    #[error("{0}")]
    Io(String),
    /// Not HDF5, truncated or corrupt (the HDF5 error stack condensed to one line).
    #[error("not a readable HDF5 file ({0})")]
    NotHdf5(String),
    #[error("HDF5 error at `{key}`: {message}")]
    Hdf5 { key: String, message: String },
    #[error("missing `{0}`")]
    MissingKey(String),
    #[error("`{key}` has dtype {found}, expected {expected}")]
    Dtype {
        key: String,
        found: String,
        expected: String,
    },
    #[error("`{key}` has shape {shape:?}, expected {expected}")]
    Shape {
        key: String,
        shape: Vec<usize>,
        expected: String,
    },
    #[error("`{key}` has {len} rows but `{other_key}` has {other_len}")]
    LengthMismatch {
        key: String,
        len: usize,
        other_key: String,
        other_len: usize,
    },
    #[error("`{key}` row {row} is not finite ({value})")]
    NonFinite { key: String, row: usize, value: f64 },
    #[error("{0}")]
    Unsupported(String),
    #[error("{0}")]
    Invalid(String),
    #[error("unknown env `{0}` for D4RL normalized scores")]
    UnknownEnv(String),
}

impl DataError {
    pub fn new(path: impl Into<PathBuf>, kind: DataErrorKind) -> Self {
        Self {
            path: path.into(),
            kind,
        }
    }

    /// A [`Dataset::validate`] failure of the dataset read from (or written to) `path`.
    pub fn from_dataset(path: impl Into<PathBuf>, e: DatasetError) -> Self {
        let kind = match e {
            DatasetError::LengthMismatch {
                key,
                len,
                expected_key,
                expected,
            } => DataErrorKind::LengthMismatch {
                key,
                len,
                other_key: expected_key,
                other_len: expected,
            },
            DatasetError::NonFinite { key, row, value } => {
                DataErrorKind::NonFinite { key, row, value }
            }
            other => DataErrorKind::Invalid(other.to_string()),
        };
        Self::new(path, kind)
    }
}

/// On-disk dataset formats.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Format {
    /// One HDF5 file with flat [N, ...] arrays.
    D4rl,
    /// A folder with `data/main_data.hdf5` of `episode_{id}` groups.
    Minari,
}

impl std::fmt::Display for Format {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Format::D4rl => "d4rl",
            Format::Minari => "minari",
        })
    }
}

/// Detects the format of `path` and reads it: a directory, or an HDF5 file with `episode_*`
/// groups at its root, is Minari; any other file is D4RL.
pub fn read_any(path: impl AsRef<Path>) -> Result<(Dataset, Format), DataError> {
    let path = path.as_ref();
    let format = detect(path)?;
    let dataset = match format {
        Format::D4rl => read_d4rl(path)?,
        Format::Minari => read_minari(path)?,
    };
    Ok((dataset, format))
}

/// The format [`read_any`] would read `path` as.
pub fn detect(path: impl AsRef<Path>) -> Result<Format, DataError> {
    let path = path.as_ref();
    let ctx = h5::Ctx::new(path);
    if path.is_dir() {
        return Ok(Format::Minari);
    }
    let file = ctx.open()?;
    let names = file.member_names().map_err(|e| ctx.h5_error("/", &e))?;
    let has_episodes = names.iter().any(|n| {
        n.starts_with("episode_")
            && matches!(file.loc_type_by_name(n), Ok(hdf5::LocationType::Group))
    });
    Ok(if has_episodes {
        Format::Minari
    } else {
        Format::D4rl
    })
}

/// Summary of a dataset file, as `d3d data info` prints it (JSON keys are the field names;
/// `normalized_score` only when an env ID was given).
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct DatasetInfo {
    pub format: Format,
    #[serde(flatten)]
    pub stats: DatasetStats,
    /// D4RL normalized score of `return_mean` for the given env (d4rl/infos.py references).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub normalized_score: Option<f64>,
    /// Where the file has `infos/success` (Adroit): the share of episodes with success on
    /// more than 25 steps (pen: 20), DAPG's and D4RL's criterion; the task is `env_id`, else
    /// the file's `metadata/env`.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub success_rate: Option<f64>,
}

/// The per-episode success rate of `ds` ([`DatasetInfo::success_rate`]).
fn success_rate(ds: &Dataset, env_id: Option<&str>) -> Option<f64> {
    let d3d_core::dataset::ArrayData::Bool(flags) = &ds.infos.get("success")?.data else {
        return None;
    };
    if flags.len() != ds.len() {
        return None;
    }
    let env = match (env_id, ds.metadata.get("env")) {
        (Some(id), _) => id.to_string(),
        (None, Some(d3d_core::dataset::MetaValue::Str(id))) => id.clone(),
        _ => String::new(),
    };
    let episodes = ds.episodes();
    let won = episodes
        .iter()
        .filter(|e| {
            let steps = flags[e.start..e.end].iter().filter(|x| **x).count();
            d3d_core::scores::episode_succeeded(&env, steps)
        })
        .count();
    (!episodes.is_empty()).then(|| won as f64 / episodes.len() as f64)
}

/// Reads `path` (any format) and summarizes it; with `env_id`, also the D4RL normalized score
/// of the mean episode return (an env without D4RL reference scores is an error).
pub fn info(path: impl AsRef<Path>, env_id: Option<&str>) -> Result<DatasetInfo, DataError> {
    let path = path.as_ref();
    let normalized = |mean: f64| -> Result<Option<f64>, DataError> {
        env_id
            .map(|id| {
                d3d_core::scores::normalized_score(id, mean)
                    .ok_or_else(|| DataError::new(path, DataErrorKind::UnknownEnv(id.to_string())))
            })
            .transpose()
    };
    // An unknown env is reported before the (possibly long) read.
    normalized(0.0)?;
    let (dataset, format) = read_any(path)?;
    let s = dataset.stats();
    Ok(DatasetInfo {
        format,
        normalized_score: normalized(s.return_mean)?,
        success_rate: success_rate(&dataset, env_id),
        stats: s,
    })
}
