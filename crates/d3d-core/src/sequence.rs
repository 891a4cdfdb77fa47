//! What D3D trains on (paper section III-B; Decision Diffuser's `SequenceDataset`, facts in
//! reference-facts.md): state windows x = (s_t … s_{t+H−1}) of the dataset's episodes, each with
//! its return-to-go R(τ) — the discounted (γ) reward sum from the window start to the episode
//! end, with a penalty added to the last reward of an episode that terminated early — scaled
//! into [0, 1) by the dataset's largest return-to-go, plus the per-dimension state normalizer
//! (DD's empirical-CDF normalizer to [−1, 1], Diffuser's min–max `LimitsNormalizer`, or a
//! Gaussian one).
//!
//! Windows that run past an episode's end repeat its last state (DD pads with zeros in its
//! replay buffer; a repeated state is what a stopped system shows, and keeps the windows inside
//! the data's range).

use crate::dataset::{Dataset, Episode};

/// How states are mapped to the diffusion model's space.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum NormalizerKind {
    /// Per-dimension empirical CDF to [−1, 1] (Decision Diffuser's `CDFNormalizer`).
    Cdf,
    /// Per-dimension (x − mean) / std (Diffuser's `GaussianNormalizer`).
    Gaussian,
    /// Per-dimension min–max to [−1, 1] (Diffuser's `LimitsNormalizer`): keeps distances in
    /// proportion, so a dimension whose values sit in a tiny range (a joint at its limit) stays
    /// near-constant instead of being stretched over [−1, 1] with its jitter, as the CDF does
    /// (docs/notes/d3d-walker2d-diagnosis.md).
    Limits,
}

/// A fitted per-dimension normalizer.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub enum Normalizer {
    /// Per dimension: the sorted distinct values and their empirical CDF in [0, 1]; mapped to
    /// 2·cdf − 1 by linear interpolation, inverted the same way.
    Cdf {
        xs: Vec<Vec<f64>>,
        ys: Vec<Vec<f64>>,
    },
    Gaussian {
        mean: Vec<f64>,
        std: Vec<f64>,
    },
    /// Per dimension: the data's minimum and maximum (a constant dimension gets x ± 1).
    Limits {
        min: Vec<f64>,
        max: Vec<f64>,
    },
}

/// Quantile points kept per dimension by the CDF normalizer (enough for a smooth, invertible
/// map; keeps checkpoints small on 2M-transition datasets).
const CDF_POINTS: usize = 1000;

impl Normalizer {
    /// Fits on `rows` (each of length `dim`).
    pub fn fit(kind: NormalizerKind, data: &[f32], dim: usize) -> Self {
        let n = data.len().checked_div(dim).unwrap_or(0);
        let column =
            |j: usize| -> Vec<f64> { (0..n).map(|i| f64::from(data[i * dim + j])).collect() };
        match kind {
            NormalizerKind::Gaussian => {
                let (mean, std) = mean_std(data, dim);
                let std = std.into_iter().map(|s| s.max(1e-6)).collect();
                Self::Gaussian { mean, std }
            }
            NormalizerKind::Limits => {
                let (mut min, mut max) = (Vec::with_capacity(dim), Vec::with_capacity(dim));
                for j in 0..dim {
                    let c = column(j);
                    let lo = c.iter().copied().fold(f64::INFINITY, f64::min);
                    let hi = c.iter().copied().fold(f64::NEG_INFINITY, f64::max);
                    let (lo, hi) = match (lo.is_finite(), hi > lo) {
                        (true, true) => (lo, hi),
                        (true, false) => (lo - 1.0, lo + 1.0),
                        (false, _) => (-1.0, 1.0),
                    };
                    min.push(lo);
                    max.push(hi);
                }
                Self::Limits { min, max }
            }
            NormalizerKind::Cdf => {
                let (mut xs, mut ys) = (Vec::with_capacity(dim), Vec::with_capacity(dim));
                for j in 0..dim {
                    let mut c = column(j);
                    c.sort_by(f64::total_cmp);
                    // distinct values with the fraction of data at or below each
                    let mut vx: Vec<f64> = Vec::new();
                    let mut vy: Vec<f64> = Vec::new();
                    for (i, x) in c.iter().enumerate() {
                        if vx.last() == Some(x) {
                            if let Some(y) = vy.last_mut() {
                                *y = (i + 1) as f64 / n as f64;
                            }
                        } else {
                            vx.push(*x);
                            vy.push((i + 1) as f64 / n as f64);
                        }
                    }
                    if vx.len() < 2 {
                        // a constant dimension maps to 0
                        let x = vx.first().copied().unwrap_or(0.0);
                        vx = vec![x - 1.0, x + 1.0];
                        vy = vec![0.0, 1.0];
                    } else {
                        // the map runs from the minimum (0) to the maximum (1)
                        vy[0] = 0.0;
                        let stride = vx.len().div_ceil(CDF_POINTS).max(1);
                        let last = vx.len() - 1;
                        let keep: Vec<usize> = (0..vx.len())
                            .filter(|i| i % stride == 0 || *i == last)
                            .collect();
                        vx = keep.iter().map(|i| vx[*i]).collect();
                        vy = keep.iter().map(|i| vy[*i]).collect();
                    }
                    xs.push(vx);
                    ys.push(vy);
                }
                Self::Cdf { xs, ys }
            }
        }
    }

    pub fn dim(&self) -> usize {
        match self {
            Self::Cdf { xs, .. } => xs.len(),
            Self::Gaussian { mean, .. } => mean.len(),
            Self::Limits { min, .. } => min.len(),
        }
    }

    /// One value of dimension `j` into the model's space.
    pub fn normalize_one(&self, j: usize, x: f64) -> f64 {
        match self {
            Self::Gaussian { mean, std } => (x - mean[j]) / std[j],
            Self::Limits { min, max } => 2.0 * (x - min[j]) / (max[j] - min[j]) - 1.0,
            Self::Cdf { xs, ys } => 2.0 * interp(x, &xs[j], &ys[j]) - 1.0,
        }
    }

    /// One value of dimension `j` back to state space.
    pub fn unnormalize_one(&self, j: usize, y: f64) -> f64 {
        match self {
            Self::Gaussian { mean, std } => y * std[j] + mean[j],
            Self::Limits { min, max } => (y + 1.0) / 2.0 * (max[j] - min[j]) + min[j],
            Self::Cdf { xs, ys } => interp((y.clamp(-1.0, 1.0) + 1.0) / 2.0, &ys[j], &xs[j]),
        }
    }

    /// A state (or a flat run of states) into the model's space.
    pub fn normalize(&self, x: &[f64]) -> Vec<f64> {
        let d = self.dim().max(1);
        x.iter()
            .enumerate()
            .map(|(i, v)| self.normalize_one(i % d, *v))
            .collect()
    }

    pub fn unnormalize(&self, y: &[f64]) -> Vec<f64> {
        let d = self.dim().max(1);
        y.iter()
            .enumerate()
            .map(|(i, v)| self.unnormalize_one(i % d, *v))
            .collect()
    }
}

/// Piecewise-linear interpolation of (xs → ys), clamped at the ends (numpy's `interp`).
/// Per dimension of `data` (rows of `dim`): the mean and the population standard deviation.
pub fn mean_std(data: &[f32], dim: usize) -> (Vec<f64>, Vec<f64>) {
    let n = data.len().checked_div(dim).unwrap_or(0);
    let count = n.max(1) as f64;
    (0..dim)
        .map(|j| {
            let column = || (0..n).map(|i| f64::from(data[i * dim + j]));
            let m = column().sum::<f64>() / count;
            let v = column().map(|x| (x - m).powi(2)).sum::<f64>() / count;
            (m, v.sqrt())
        })
        .unzip()
}

fn interp(x: f64, xs: &[f64], ys: &[f64]) -> f64 {
    let n = xs.len();
    if n == 0 {
        return 0.0;
    }
    if x <= xs[0] {
        return ys[0];
    }
    if x >= xs[n - 1] {
        return ys[n - 1];
    }
    let i = xs.partition_point(|v| *v <= x).clamp(1, n - 1);
    let (x0, x1, y0, y1) = (xs[i - 1], xs[i], ys[i - 1], ys[i]);
    if x1 == x0 {
        y0
    } else {
        y0 + (y1 - y0) * (x - x0) / (x1 - x0)
    }
}

/// How returns-to-go are computed and scaled.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ReturnConfig {
    /// Discount γ of the return-to-go (DD: 0.99).
    pub discount: f64,
    /// Added to the last reward of an episode that terminated (DD: −100); 0 disables.
    pub termination_penalty: f64,
}

impl Default for ReturnConfig {
    fn default() -> Self {
        Self {
            discount: 0.99,
            termination_penalty: -100.0,
        }
    }
}

/// Dimensions whose central 90% of values (5th to 95th percentile) spans less than
/// `max_share` of their full range, with that share: the `cdf` normalizer spreads those 90%
/// over 90% of [−1, 1], so a dimension that sits in a tiny range with rare excursions (a joint
/// at its limit) becomes its own jitter, magnified. On our Walker2d expert data dims 3, 6 and
/// 12 (knee angles and a knee velocity) have shares 0.005, 0.013 and 0.024 and its `cdf` model
/// plans worse than holding the state (docs/notes/d3d-walker2d-diagnosis.md); Hopper's lowest share is 0.33.
pub fn narrow_dims(data: &[f32], dim: usize, max_share: f64) -> Vec<(usize, f64)> {
    let n = data.len().checked_div(dim).unwrap_or(0);
    if n < 2 {
        return Vec::new();
    }
    (0..dim)
        .filter_map(|j| {
            let mut c: Vec<f32> = (0..n).map(|i| data[i * dim + j]).collect();
            c.sort_by(f32::total_cmp);
            let q = |p: f64| f64::from(c[((n - 1) as f64 * p).round() as usize]);
            let range = q(1.0) - q(0.0);
            let share = (q(0.95) - q(0.05)) / range;
            (range > 0.0 && share < max_share).then_some((j, share))
        })
        .collect()
}

/// The episodes of a dataset cut into training windows, with returns-to-go.
#[derive(Debug, Clone)]
pub struct SequenceData {
    pub obs_dim: usize,
    pub act_dim: usize,
    pub horizon: usize,
    pub episodes: Vec<Episode>,
    /// Discounted return-to-go at every transition (penalty included), unscaled.
    pub rtg: Vec<f64>,
    /// R(τ) = rtg / `return_scale` lies in [0, 1) for every window of the dataset.
    pub return_scale: f64,
    /// (episode index, start offset within the episode) of every window.
    pub windows: Vec<(usize, usize)>,
}

impl SequenceData {
    /// Windows start at every step of every episode (those past the end repeat the last state).
    pub fn new(ds: &Dataset, horizon: usize, returns: &ReturnConfig) -> Self {
        let episodes = ds.episodes();
        let mut rtg = vec![0.0; ds.len()];
        for e in &episodes {
            let mut acc = 0.0;
            for i in (e.start..e.end).rev() {
                let mut r = f64::from(ds.rewards[i]);
                if i + 1 == e.end && e.terminated {
                    r += returns.termination_penalty;
                }
                acc = r + returns.discount * acc;
                rtg[i] = acc;
            }
        }
        let max_abs = rtg.iter().fold(0.0f64, |m, r| m.max(r.abs()));
        // strictly above the largest return-to-go, so R(τ) < 1
        let return_scale = if max_abs > 0.0 {
            max_abs * (1.0 + 1e-3)
        } else {
            1.0
        };
        let windows = episodes
            .iter()
            .enumerate()
            .flat_map(|(k, e)| (0..e.len()).map(move |o| (k, o)))
            .collect();
        Self {
            obs_dim: ds.obs_dim,
            act_dim: ds.act_dim,
            horizon,
            episodes,
            rtg,
            return_scale,
            windows,
        }
    }

    /// The H states of window `w` as dataset row indices (past the end: the last row).
    pub fn window_rows(&self, w: usize) -> Vec<usize> {
        self.strided_rows(w, self.horizon, 1)
    }

    /// Dataset rows of `len` states of window `w`'s episode every `stride` steps from its start
    /// (a coarse plan's states), past the episode's end its last state.
    pub fn strided_rows(&self, w: usize, len: usize, stride: usize) -> Vec<usize> {
        let (k, o) = self.windows[w];
        let e = &self.episodes[k];
        (0..len)
            .map(|h| (e.start + o + h * stride).min(e.end - 1))
            .collect()
    }

    /// R(τ) of window `w`, in [0, 1) for a dataset of non-negative returns.
    pub fn window_return(&self, w: usize) -> f64 {
        let (k, o) = self.windows[w];
        self.rtg[self.episodes[k].start + o] / self.return_scale
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn toy() -> Dataset {
        // two episodes: 3 steps terminated, 2 steps cut by the time limit
        let obs: Vec<f32> = (0..5).flat_map(|i| [i as f32, -(i as f32)]).collect();
        Dataset::new(
            2,
            1,
            obs,
            vec![0.0; 5],
            vec![1.0, 2.0, 3.0, 4.0, 5.0],
            vec![false, false, true, false, false],
            vec![false, false, false, false, true],
        )
        .expect("dataset")
    }

    #[test]
    fn returns_to_go_are_discounted_penalised_and_scaled() {
        let ds = toy();
        let s = SequenceData::new(
            &ds,
            4,
            &ReturnConfig {
                discount: 0.5,
                termination_penalty: -10.0,
            },
        );
        // episode 1: r = 1, 2, 3 - 10 → rtg[2] = -7, rtg[1] = 2 + 0.5·(-7) = -1.5, rtg[0] = 0.25
        let want = [0.25, -1.5, -7.0, 4.0 + 0.5 * 5.0, 5.0];
        for (g, w) in s.rtg.iter().zip(want) {
            assert!((g - w).abs() < 1e-12, "{:?}", s.rtg);
        }
        assert!((s.return_scale - 7.0 * 1.001).abs() < 1e-12);
        assert_eq!(s.windows.len(), 5);
        for w in 0..5 {
            assert!(s.window_return(w).abs() < 1.0);
        }
        // windows past the end repeat the last state of their episode
        assert_eq!(s.window_rows(1), vec![1, 2, 2, 2]);
        assert_eq!(s.window_rows(3), vec![3, 4, 4, 4]);
        assert_eq!(s.strided_rows(0, 3, 2), vec![0, 2, 2]);
        assert_eq!(s.strided_rows(3, 2, 3), vec![3, 4]);
    }

    #[test]
    fn cdf_normalizer_maps_to_unit_range_and_inverts() {
        let data: Vec<f32> = (0..2000).flat_map(|i| [(i as f32).sqrt(), 3.0]).collect();
        let n = Normalizer::fit(NormalizerKind::Cdf, &data, 2);
        assert!((n.normalize_one(0, 0.0) + 1.0).abs() < 1e-12);
        assert!((n.normalize_one(0, f64::from(1999f32.sqrt())) - 1.0).abs() < 1e-12);
        // the median maps near 0
        assert!(n.normalize_one(0, 1000f64.sqrt()).abs() < 0.01);
        for x in [0.5, 10.0, 30.0, 44.0] {
            let y = n.normalize_one(0, x);
            assert!((n.unnormalize_one(0, y) - x).abs() < 0.05, "{x}");
        }
        // constant dimension → 0, and back
        assert!(n.normalize_one(1, 3.0).abs() < 1e-12);
        assert!((n.unnormalize_one(1, 0.0) - 3.0).abs() < 1e-12);
        let g = Normalizer::fit(NormalizerKind::Gaussian, &data, 2);
        assert!((g.unnormalize(&g.normalize(&[7.0, 3.0]))[0] - 7.0).abs() < 1e-9);
    }

    #[test]
    fn narrow_dims_finds_a_dimension_stuck_in_a_tiny_range() {
        // dim 0 uniform, dim 1 in [0, 0.01] but for 20 far values, dim 2 constant
        let data: Vec<f32> = (0..1000)
            .flat_map(|i| {
                let stuck = if i % 50 == 0 {
                    -2.0
                } else {
                    0.01 * (i % 7) as f32 / 6.0
                };
                [i as f32, stuck, 1.0]
            })
            .collect();
        let narrow = narrow_dims(&data, 3, 0.05);
        assert_eq!(narrow.len(), 1, "{narrow:?}");
        assert_eq!(narrow[0].0, 1);
        assert!((narrow[0].1 - 0.01 / 2.01).abs() < 1e-3, "{narrow:?}");
        assert!(narrow_dims(&data, 3, 0.001).is_empty());
    }

    #[test]
    fn limits_normalizer_maps_min_max_to_unit_range_in_proportion() {
        // one value far out and the rest in a tiny range (a joint at its limit): the CDF
        // spreads the tiny range over most of [−1, 1], min–max keeps it tiny
        let data: Vec<f32> = (0..1000)
            .flat_map(|i| {
                [
                    if i == 0 {
                        -2.0
                    } else {
                        0.01 * (i % 10) as f32 / 9.0
                    },
                    5.0,
                ]
            })
            .collect();
        let l = Normalizer::fit(NormalizerKind::Limits, &data, 2);
        assert!((l.normalize_one(0, -2.0) + 1.0).abs() < 1e-12);
        assert!((l.normalize_one(0, 0.01) - 1.0).abs() < 1e-6);
        let spread = |n: &Normalizer| n.normalize_one(0, 0.01) - n.normalize_one(0, 0.0);
        assert!(spread(&l) < 0.02, "{}", spread(&l));
        let cdf = Normalizer::fit(NormalizerKind::Cdf, &data, 2);
        assert!(spread(&cdf) > 1.5, "{}", spread(&cdf));
        for x in [-2.0, -0.7, 0.004, 0.01] {
            assert!(
                (l.unnormalize_one(0, l.normalize_one(0, x)) - x).abs() < 1e-9,
                "{x}"
            );
        }
        // constant dimension → 0, and back
        assert!(l.normalize_one(1, 5.0).abs() < 1e-12);
        assert!((l.unnormalize_one(1, 0.0) - 5.0).abs() < 1e-12);
    }
}
