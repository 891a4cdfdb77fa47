//! Offline datasets in memory, in D4RL layout (see ../shared/design/reference-facts.md,
//! "Datasets"): `observations` [N, obs_dim] f32, `actions` [N, act_dim] f32, `rewards` [N] f32,
//! `terminals` [N] bool, `timeouts` [N] bool, optional `next_observations` [N, obs_dim] f32,
//! `infos/*` arrays with N rows and `metadata/*` scalars.
//!
//! An episode ends at `terminals[i] | timeouts[i]` (D4RL's rule); a trailing run of transitions
//! with neither flag is kept as a last episode, marked truncated. Minari datasets (one
//! `episode_{id}` group per episode) are flattened into this layout by `d3d-data`.
//!
//! Nothing here touches a file: reading and writing HDF5 lives in `d3d-data`.

use std::collections::BTreeMap;

/// The typed values of an [`Array`], stored flat in row-major order.
#[derive(Debug, Clone, PartialEq)]
pub enum ArrayData {
    F32(Vec<f32>),
    F64(Vec<f64>),
    I64(Vec<i64>),
    Bool(Vec<bool>),
}

impl ArrayData {
    /// Number of values.
    pub fn len(&self) -> usize {
        match self {
            ArrayData::F32(v) => v.len(),
            ArrayData::F64(v) => v.len(),
            ArrayData::I64(v) => v.len(),
            ArrayData::Bool(v) => v.len(),
        }
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The dtype's numpy name (`float32`, `float64`, `int64`, `bool`).
    pub fn dtype_name(&self) -> &'static str {
        match self {
            ArrayData::F32(_) => "float32",
            ArrayData::F64(_) => "float64",
            ArrayData::I64(_) => "int64",
            ArrayData::Bool(_) => "bool",
        }
    }
}

/// An n-dimensional array of an `infos/*` key: `shape[0]` is the row (transition) count.
#[derive(Debug, Clone, PartialEq)]
pub struct Array {
    /// Shape, rank ≥ 1; the values hold `shape.iter().product()` entries.
    pub shape: Vec<usize>,
    pub data: ArrayData,
}

impl Array {
    /// Builds an array, checking that `shape` is non-empty and matches the value count.
    pub fn new(shape: Vec<usize>, data: ArrayData) -> Result<Self, DatasetError> {
        let array = Self { shape, data };
        array.check("array")?;
        Ok(array)
    }

    /// Rows (`shape[0]`), 0 for a malformed rank-0 array.
    pub fn rows(&self) -> usize {
        self.shape.first().copied().unwrap_or(0)
    }

    /// Values per row (product of `shape[1..]`).
    pub fn row_len(&self) -> usize {
        self.shape.iter().skip(1).product()
    }

    fn check(&self, key: &str) -> Result<(), DatasetError> {
        if self.shape.is_empty() {
            return Err(DatasetError::Shape {
                key: key.to_string(),
                message: "rank 0 (a scalar); expected at least one dimension".into(),
            });
        }
        let expected: usize = self.shape.iter().product();
        if expected != self.data.len() {
            return Err(DatasetError::Shape {
                key: key.to_string(),
                message: format!(
                    "shape {:?} needs {expected} values, got {}",
                    self.shape,
                    self.data.len()
                ),
            });
        }
        Ok(())
    }
}

/// A scalar metadata value (D4RL's `metadata/*`, Minari's `metadata.json`).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(untagged)]
pub enum MetaValue {
    Bool(bool),
    Int(i64),
    Float(f64),
    Str(String),
}

impl std::fmt::Display for MetaValue {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            MetaValue::Bool(b) => write!(f, "{b}"),
            MetaValue::Int(i) => write!(f, "{i}"),
            MetaValue::Float(x) => write!(f, "{x}"),
            MetaValue::Str(s) => f.write_str(s),
        }
    }
}

/// What is wrong with a [`Dataset`]; keys are D4RL's (`observations`, `infos/qpos`, ...).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum DatasetError {
    #[error("the dataset has no transitions")]
    Empty,
    #[error("`{key}` has {len} rows but `{expected_key}` has {expected}")]
    LengthMismatch {
        key: String,
        len: usize,
        expected_key: String,
        expected: usize,
    },
    #[error("`{key}` row {row} is not finite ({value})")]
    NonFinite { key: String, row: usize, value: f64 },
    #[error("`{key}`: {message}")]
    Shape { key: String, message: String },
}

/// One episode: transitions `start..end` of the dataset.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
pub struct Episode {
    pub start: usize,
    /// Exclusive.
    pub end: usize,
    /// `terminals` is set on the last transition.
    pub terminated: bool,
    /// `timeouts` is set on the last transition, or the data ends before the episode did.
    pub truncated: bool,
}

impl Episode {
    pub fn len(&self) -> usize {
        self.end - self.start
    }

    pub fn is_empty(&self) -> bool {
        self.end == self.start
    }
}

/// Summary numbers of a dataset; returns are undiscounted episode returns (sums in f64).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct DatasetStats {
    pub transitions: usize,
    pub episodes: usize,
    pub obs_dim: usize,
    pub act_dim: usize,
    /// NaN when there are no episodes (likewise std, min, max).
    pub return_mean: f64,
    /// Population standard deviation (numpy's default, ddof = 0).
    pub return_std: f64,
    pub return_min: f64,
    pub return_max: f64,
}

/// An offline dataset in D4RL layout: row i of every array is transition i.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Dataset {
    pub obs_dim: usize,
    pub act_dim: usize,
    /// [N * obs_dim], row-major.
    pub observations: Vec<f32>,
    /// [N * act_dim], row-major.
    pub actions: Vec<f32>,
    /// [N]
    pub rewards: Vec<f32>,
    /// [N] the episode ended in a terminal state.
    pub terminals: Vec<bool>,
    /// [N] the episode was cut off (time limit or end of collection).
    pub timeouts: Vec<bool>,
    /// [N * obs_dim] when the file has them.
    pub next_observations: Option<Vec<f32>>,
    /// `infos/*` arrays with N rows, keyed by their path below `infos/` (`qpos`, `a/b`).
    pub infos: BTreeMap<String, Array>,
    /// `metadata/*` values, keyed by their path below `metadata/` (`algorithm`, `env_id`).
    pub metadata: BTreeMap<String, MetaValue>,
}

impl Dataset {
    /// A dataset of the required arrays, validated; add `next_observations`, `infos` and
    /// `metadata` through the fields (and call [`Dataset::validate`] again).
    pub fn new(
        obs_dim: usize,
        act_dim: usize,
        observations: Vec<f32>,
        actions: Vec<f32>,
        rewards: Vec<f32>,
        terminals: Vec<bool>,
        timeouts: Vec<bool>,
    ) -> Result<Self, DatasetError> {
        let d = Self {
            obs_dim,
            act_dim,
            observations,
            actions,
            rewards,
            terminals,
            timeouts,
            ..Self::default()
        };
        d.validate()?;
        Ok(d)
    }

    /// Transitions (N, the length of `rewards`).
    pub fn len(&self) -> usize {
        self.rewards.len()
    }

    pub fn is_empty(&self) -> bool {
        self.rewards.is_empty()
    }

    /// observations[i]: [obs_dim]. Panics if `i >= len()`.
    pub fn observation(&self, i: usize) -> &[f32] {
        &self.observations[i * self.obs_dim..(i + 1) * self.obs_dim]
    }

    /// actions[i]: [act_dim]. Panics if `i >= len()`.
    pub fn action(&self, i: usize) -> &[f32] {
        &self.actions[i * self.act_dim..(i + 1) * self.act_dim]
    }

    /// next_observations[i]: [obs_dim], when present. Panics if `i >= len()`.
    pub fn next_observation(&self, i: usize) -> Option<&[f32]> {
        self.next_observations
            .as_ref()
            .map(|n| &n[i * self.obs_dim..(i + 1) * self.obs_dim])
    }

    /// Checks dims, equal row counts of every array, and that observations, next_observations,
    /// actions and rewards are finite (the error names the key and the first bad row).
    pub fn validate(&self) -> Result<(), DatasetError> {
        let n = self.len();
        if n == 0 {
            return Err(DatasetError::Empty);
        }
        for (key, dim) in [("observations", self.obs_dim), ("actions", self.act_dim)] {
            if dim == 0 {
                return Err(DatasetError::Shape {
                    key: key.into(),
                    message: "dimension is 0".into(),
                });
            }
        }
        let mut flat: Vec<(&str, &[f32], usize)> = vec![
            ("observations", &self.observations, self.obs_dim),
            ("actions", &self.actions, self.act_dim),
        ];
        if let Some(next) = &self.next_observations {
            flat.push(("next_observations", next, self.obs_dim));
        }
        for (key, values, dim) in &flat {
            if values.len() % dim != 0 {
                return Err(DatasetError::Shape {
                    key: key.to_string(),
                    message: format!(
                        "{} values is not a whole number of rows of {dim}",
                        values.len()
                    ),
                });
            }
            check_rows(key, values.len() / dim, n)?;
        }
        check_rows("terminals", self.terminals.len(), n)?;
        check_rows("timeouts", self.timeouts.len(), n)?;
        for (key, array) in &self.infos {
            let key = format!("infos/{key}");
            array.check(&key)?;
            check_rows(&key, array.rows(), n)?;
        }
        check_finite("rewards", &self.rewards, 1)?;
        for (key, values, dim) in flat {
            check_finite(key, values, dim)?;
        }
        Ok(())
    }

    /// The episodes, in order; they partition `0..len()`. An episode ends at the first
    /// transition with `terminals | timeouts`; a trailing unfinished run is marked truncated.
    pub fn episodes(&self) -> Vec<Episode> {
        let flag = |v: &[bool], i: usize| v.get(i).copied().unwrap_or(false);
        let mut out = Vec::new();
        let mut start = 0;
        for i in 0..self.len() {
            let terminated = flag(&self.terminals, i);
            let truncated = flag(&self.timeouts, i);
            if terminated || truncated {
                out.push(Episode {
                    start,
                    end: i + 1,
                    terminated,
                    truncated,
                });
                start = i + 1;
            }
        }
        if start < self.len() {
            out.push(Episode {
                start,
                end: self.len(),
                terminated: false,
                truncated: true,
            });
        }
        out
    }

    /// Undiscounted return of each episode (f64 sums of the f32 rewards).
    pub fn episode_returns(&self) -> Vec<f64> {
        self.episodes()
            .iter()
            .map(|e| {
                self.rewards[e.start..e.end]
                    .iter()
                    .map(|&r| f64::from(r))
                    .sum()
            })
            .collect()
    }

    /// Transition and episode counts, dims, and the mean / population std / min / max of the
    /// episode returns.
    pub fn stats(&self) -> DatasetStats {
        let returns = self.episode_returns();
        let (mean, std, min, max) = if returns.is_empty() {
            (f64::NAN, f64::NAN, f64::NAN, f64::NAN)
        } else {
            let k = returns.len() as f64;
            let mean = returns.iter().sum::<f64>() / k;
            let var = returns.iter().map(|r| (r - mean).powi(2)).sum::<f64>() / k;
            let min = returns.iter().copied().fold(f64::INFINITY, f64::min);
            let max = returns.iter().copied().fold(f64::NEG_INFINITY, f64::max);
            (mean, var.sqrt(), min, max)
        };
        DatasetStats {
            transitions: self.len(),
            episodes: returns.len(),
            obs_dim: self.obs_dim,
            act_dim: self.act_dim,
            return_mean: mean,
            return_std: std,
            return_min: min,
            return_max: max,
        }
    }
}

fn check_rows(key: &str, len: usize, n: usize) -> Result<(), DatasetError> {
    if len != n {
        return Err(DatasetError::LengthMismatch {
            key: key.to_string(),
            len,
            expected_key: "rewards".into(),
            expected: n,
        });
    }
    Ok(())
}

fn check_finite(key: &str, values: &[f32], dim: usize) -> Result<(), DatasetError> {
    match values.iter().position(|v| !v.is_finite()) {
        Some(i) => Err(DatasetError::NonFinite {
            key: key.to_string(),
            row: i / dim,
            value: f64::from(values[i]),
        }),
        None => Ok(()),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    /// 5 transitions, obs_dim 2, act_dim 1: episode [0,2) terminates, [2,4) times out, [4,5)
    /// is unfinished.
    fn small() -> Dataset {
        Dataset::new(
            2,
            1,
            (0..10).map(|x| x as f32).collect(),
            vec![0.1, 0.2, 0.3, 0.4, 0.5],
            vec![1.0, 2.0, 3.0, 4.0, 10.0],
            vec![false, true, false, false, false],
            vec![false, false, false, true, false],
        )
        .expect("valid")
    }

    #[test]
    fn episodes_and_stats() {
        let d = small();
        assert_eq!(d.observation(1), &[2.0, 3.0]);
        assert_eq!(d.action(4), &[0.5]);
        let eps = d.episodes();
        assert_eq!(
            eps,
            vec![
                Episode {
                    start: 0,
                    end: 2,
                    terminated: true,
                    truncated: false
                },
                Episode {
                    start: 2,
                    end: 4,
                    terminated: false,
                    truncated: true
                },
                Episode {
                    start: 4,
                    end: 5,
                    terminated: false,
                    truncated: true
                },
            ]
        );
        let s = d.stats();
        assert_eq!(
            (s.transitions, s.episodes, s.obs_dim, s.act_dim),
            (5, 3, 2, 1)
        );
        // returns 3, 7, 10: mean 20/3, population std sqrt(((11/3)^2 + (1/3)^2 + (10/3)^2) / 3)
        assert!((s.return_mean - 20.0 / 3.0).abs() < 1e-12);
        let std = ((121.0 + 1.0 + 100.0) / 27.0f64).sqrt();
        assert!((s.return_std - std).abs() < 1e-12, "{}", s.return_std);
        assert_eq!((s.return_min, s.return_max), (3.0, 10.0));
    }

    #[test]
    fn validate_reports_lengths_and_non_finite() {
        let mut d = small();
        d.timeouts.pop();
        assert_eq!(
            d.validate(),
            Err(DatasetError::LengthMismatch {
                key: "timeouts".into(),
                len: 4,
                expected_key: "rewards".into(),
                expected: 5
            })
        );
        let mut d = small();
        d.observations[7] = f32::NAN;
        let e = d.validate().expect_err("NaN");
        assert!(matches!(&e, DatasetError::NonFinite { key, row: 3, .. } if key == "observations"));
        assert_eq!(e.to_string(), "`observations` row 3 is not finite (NaN)");
        let mut d = small();
        d.rewards[2] = f32::INFINITY;
        assert!(matches!(
            d.validate(),
            Err(DatasetError::NonFinite { row: 2, .. })
        ));
        let mut d = small();
        d.next_observations = Some(vec![0.0; 9]);
        assert!(matches!(d.validate(), Err(DatasetError::Shape { .. })));
        let mut d = small();
        d.infos.insert(
            "qpos".into(),
            Array::new(vec![4, 2], ArrayData::F64(vec![0.0; 8])).expect("array"),
        );
        assert!(d
            .validate()
            .expect_err("rows")
            .to_string()
            .contains("`infos/qpos` has 4 rows"));
        assert!(Array::new(vec![3, 2], ArrayData::F32(vec![0.0; 5])).is_err());
        assert_eq!(Dataset::default().validate(), Err(DatasetError::Empty));
    }

    #[test]
    fn empty_stats_are_nan() {
        let s = Dataset {
            obs_dim: 1,
            act_dim: 1,
            ..Dataset::default()
        }
        .stats();
        assert_eq!(s.episodes, 0);
        assert!(s.return_mean.is_nan() && s.return_std.is_nan());
    }

    proptest! {
        #[test]
        fn episodes_partition_the_transitions(
            flags in proptest::collection::vec((any::<bool>(), any::<bool>()), 0..200)
        ) {
            let n = flags.len();
            let d = Dataset {
                obs_dim: 1,
                act_dim: 1,
                observations: vec![0.0; n],
                actions: vec![0.0; n],
                rewards: (0..n).map(|i| i as f32).collect(),
                terminals: flags.iter().map(|f| f.0).collect(),
                timeouts: flags.iter().map(|f| f.1).collect(),
                ..Dataset::default()
            };
            let eps = d.episodes();
            let mut next = 0;
            for (k, e) in eps.iter().enumerate() {
                prop_assert_eq!(e.start, next);
                prop_assert!(e.end > e.start);
                let last = e.end - 1;
                prop_assert_eq!(e.terminated, d.terminals[last]);
                let ended = d.terminals[last] || d.timeouts[last];
                prop_assert!(ended || k + 1 == eps.len());
                prop_assert!(e.truncated == d.timeouts[last] || !ended);
                prop_assert!((e.start..last).all(|i| !d.terminals[i] && !d.timeouts[i]));
                next = e.end;
            }
            prop_assert_eq!(next, n);
            let total: f64 = d.episode_returns().iter().sum();
            prop_assert_eq!(total, d.rewards.iter().map(|&r| f64::from(r)).sum::<f64>());
        }
    }
}
