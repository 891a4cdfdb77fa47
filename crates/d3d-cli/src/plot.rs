//! `d3d plot RESULTS.json ... --out FILE.png|FILE.svg`: normalized score vs drop rate, one line
//! per method (algorithm × estimation) with its 95% confidence band, titled by task and dataset —
//! the layout of the D3D paper's Fig. 4. Reads the JSON `d3d eval` writes; [`write_figure`]
//! draws in-memory series the same way (`d3d sweep`'s figures).

use std::path::PathBuf;

use anyhow::{bail, Result};
use clap::Args;
use d3d_algos::EvalReport;
use d3d_core::Estimation;
use d3d_sweep::figure::{write_figure, Series};

#[derive(Args)]
pub struct PlotArgs {
    /// Results files written by `d3d eval --json` (one or more methods each).
    #[arg(required = true)]
    results: Vec<PathBuf>,
    /// Output files; the extension picks the format (.png or .svg). Repeatable.
    #[arg(long, required = true)]
    out: Vec<PathBuf>,
    /// Figure title (default: the task and the dataset of the results).
    #[arg(long)]
    title: Option<String>,
    /// Plot raw returns instead of D4RL normalized scores.
    #[arg(long)]
    raw: bool,
}

fn load(args: &PlotArgs) -> Result<(Vec<Series>, String)> {
    let mut series: Vec<Series> = Vec::new();
    let mut titles: Vec<String> = Vec::new();
    for path in &args.results {
        let f = path.display().to_string();
        let r = EvalReport::read(path)?;
        let title = match &r.dataset {
            Some(d) => format!("{} — {d}", r.env),
            None => r.env.clone(),
        };
        if !titles.contains(&title) {
            titles.push(title);
        }
        let algo = r.label.clone().unwrap_or_else(|| r.algo.clone());
        // each estimation once, in order of first appearance (results run rate by rate)
        let mut estimations: Vec<Estimation> = Vec::new();
        for s in &r.results {
            if !estimations.contains(&s.estimation) {
                estimations.push(s.estimation);
            }
        }
        let several = estimations.len() > 1;
        for est in estimations {
            let mut points = Vec::new();
            for s in r.results.iter().filter(|s| s.estimation == est) {
                let (m, c) = if args.raw {
                    (s.return_mean, s.return_ci95)
                } else {
                    match (s.normalized_mean, s.normalized_ci95) {
                        (Some(m), Some(c)) => (m, c),
                        _ => bail!(
                            "results file {f}: {} has no normalized score (use --raw)",
                            r.env
                        ),
                    }
                };
                if !(m.is_finite() && s.drop_rate.is_finite()) {
                    bail!(
                        "results file {f}: non-finite value at drop rate {}",
                        s.drop_rate
                    );
                }
                points.push((s.drop_rate, m, if c.is_finite() { c } else { 0.0 }));
            }
            points.sort_by(|a, b| a.0.total_cmp(&b.0));
            let label = if est == Estimation::Hold && !several {
                algo.clone()
            } else {
                format!("{algo}-{est}")
            };
            series.push(Series { label, points });
        }
    }
    if series.iter().all(|s| s.points.is_empty()) {
        bail!("no results to plot");
    }
    let title = args.title.clone().unwrap_or_else(|| titles.join(", "));
    Ok((series, title))
}

pub fn run(args: &PlotArgs) -> Result<()> {
    let (series, title) = load(args)?;
    for out in &args.out {
        write_figure(&series, &title, args.raw, out)?;
        println!("wrote {}", out.display());
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use d3d_core::{DropStats, EpisodeResult, SettingResult};

    /// `d3d eval --run` writes settings rate by rate (iterative, direct, hold at each rate):
    /// one line per estimation with all its rates, in the order first seen.
    #[test]
    fn interleaved_estimations_make_one_series_each() {
        let dir = tempfile::tempdir().expect("tmp");
        let path = dir.path().join("r.json");
        let episode = |r: f64| EpisodeResult {
            seed: 0,
            terminated: false,
            success: None,
            success_steps: None,
            substitution_mae: None,
            drops: DropStats {
                true_return: r,
                steps: 10,
                ..DropStats::default()
            },
        };
        let mut results = Vec::new();
        for rate in [0.0, 0.4, 0.8] {
            for est in [Estimation::Iterative, Estimation::Direct, Estimation::Hold] {
                let eps = vec![
                    episode(3000.0 * (1.0 - rate)),
                    episode(2900.0 * (1.0 - rate)),
                ];
                results.push(SettingResult::new("Hopper-v4", rate, est, eps));
            }
        }
        let report = EvalReport {
            env: "Hopper-v4".into(),
            algo: "d3d".into(),
            label: Some("D3D".into()),
            dataset: Some("medium-expert".into()),
            drop_model: None,
            seed: None,
            episodes: None,
            mkl_cbwr: None,
            results,
            extra: Default::default(),
        };
        report.write(&path).expect("write");
        let args = PlotArgs {
            results: vec![path],
            out: vec![],
            title: None,
            raw: false,
        };
        let (series, title) = load(&args).expect("load");
        let labels: Vec<&str> = series.iter().map(|s| s.label.as_str()).collect();
        assert_eq!(labels, ["D3D-iterative", "D3D-direct", "D3D-hold"]);
        for s in &series {
            let xs: Vec<f64> = s.points.iter().map(|p| p.0).collect();
            assert_eq!(xs, [0.0, 0.4, 0.8], "{}", s.label);
        }
        assert_eq!(title, "Hopper-v4 — medium-expert");
    }
}
