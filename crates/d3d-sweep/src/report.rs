//! The sweep's report from the typed results of its done cells: a table per task and dataset
//! (mean and 95% CI over training seeds), `results.md`, `results.json`, a figure each and one
//! of them all side by side.

use anyhow::Result;
use d3d_algos::{Algo, EvalReport};
use d3d_core::{mean_ci, SettingResult};
use serde::Serialize;

use crate::cells::*;
use crate::figure::{write_figure, write_grid, Panel, Series};
use crate::spec::*;

#[derive(Serialize)]
pub(crate) struct Report {
    pub(crate) config: String,
    pub(crate) drop_rates: Vec<f64>,
    pub(crate) episodes: usize,
    pub(crate) eval_seed: u64,
    /// Every table's figure side by side (`fig-grid.{png,svg}`), where there are two or more.
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub(crate) figures: Vec<String>,
    pub(crate) tables: Vec<ResultTable>,
}

/// One task and dataset (the dataset is None for a task without datasets).
#[derive(Serialize)]
pub(crate) struct ResultTable {
    pub(crate) env: String,
    pub(crate) dataset: Option<String>,
    /// `normalized` (D4RL normalized score) or `return` (the task has no reference scores).
    pub(crate) score: &'static str,
    pub(crate) figures: Vec<String>,
    pub(crate) methods: Vec<MethodRow>,
}

#[derive(Serialize)]
pub(crate) struct MethodRow {
    pub(crate) method: String,
    pub(crate) label: String,
    pub(crate) algo: Algo,
    pub(crate) estimation: &'static str,
    pub(crate) seeds_done: usize,
    pub(crate) seeds_total: usize,
    /// `seeds` (Student t over the seeds' means), `episodes` (one seed: its episode CI), or
    /// `none` (no seed done).
    pub(crate) ci: &'static str,
    /// The training seed of each done cell, in the order of every point's `per_seed`
    /// (`null` where unknown: a frozen policy, a pretrained run without a seed in its config).
    pub(crate) seeds: Vec<Option<u64>>,
    pub(crate) points: Vec<Point>,
}

#[derive(Serialize)]
pub(crate) struct Point {
    pub(crate) drop_rate: f64,
    pub(crate) mean: Option<f64>,
    pub(crate) ci95: Option<f64>,
    /// Each done seed's mean, in seed order.
    pub(crate) per_seed: Vec<f64>,
    /// Adroit: the mean over the done seeds of the share of episodes with success on more than
    /// 25 steps (pen 20; results written before that key: the share that ended in success).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub(crate) success: Option<f64>,
}

pub(crate) fn report(sw: &Sweep, cells: &[Cell]) -> Result<Report> {
    let loaded: Vec<Option<EvalReport>> = cells
        .iter()
        .map(|c| read_results(&c.results()).filter(|r| covers(r, sw, c)))
        .collect();
    let (cells, loaded) = &per_seed(cells, loaded);
    let mut tables = Vec::new();
    for (ti, task) in sw.tasks.iter().enumerate() {
        let datasets: Vec<Option<usize>> = if task.datasets.is_empty() {
            vec![None]
        } else {
            (0..task.datasets.len()).map(Some).collect()
        };
        for di in datasets {
            // the algo's cells of this table: its seeds here, or the task's evaluation cell
            let members = |ai: usize| -> Vec<usize> {
                (0..cells.len())
                    .filter(|&i| {
                        let c = &cells[i];
                        c.task == ti && c.algo == ai && (c.dataset.is_none() || c.dataset == di)
                    })
                    .collect()
            };
            let all: Vec<&EvalReport> = (0..sw.algos.len())
                .flat_map(&members)
                .filter_map(|i| loaded[i].as_ref())
                .collect();
            let normalized = all
                .iter()
                .all(|f| f.results.iter().all(|s| s.normalized_mean.is_some()));
            let mut methods = Vec::new();
            for (ai, a) in sw.algos.iter().enumerate() {
                if a.algo.trained() && di.is_none() {
                    continue;
                }
                let member = members(ai);
                let done_cells: Vec<usize> = member
                    .iter()
                    .copied()
                    .filter(|&i| loaded[i].is_some())
                    .collect();
                let done: Vec<&EvalReport> = done_cells
                    .iter()
                    .filter_map(|&i| loaded[i].as_ref())
                    .collect();
                for &est in &a.estimation {
                    let points = sw
                        .drop_rates
                        .iter()
                        .map(|&rate| {
                            let settings: Vec<&SettingResult> =
                                done.iter().filter_map(|f| f.setting(rate, est)).collect();
                            let value = |s: &SettingResult| {
                                if normalized {
                                    (s.normalized_mean.unwrap_or(f64::NAN), s.normalized_ci95)
                                } else {
                                    (s.return_mean, Some(s.return_ci95))
                                }
                            };
                            let per_seed: Vec<f64> = settings.iter().map(|s| value(s).0).collect();
                            let (mean, ci95) = match settings.as_slice() {
                                [] => (None, None),
                                [one] => (Some(value(one).0), value(one).1),
                                _ => {
                                    let m = mean_ci(&per_seed);
                                    (Some(m.mean), Some(m.ci95))
                                }
                            };
                            let rates: Option<Vec<f64>> = settings
                                .iter()
                                .map(|s| s.episode_success_rate.or(s.success_rate))
                                .collect();
                            Point {
                                drop_rate: rate,
                                mean: mean.filter(|m| m.is_finite()),
                                ci95: ci95.filter(|c| c.is_finite()),
                                per_seed,
                                success: rates
                                    .filter(|r| !r.is_empty())
                                    .map(|r| r.iter().sum::<f64>() / r.len() as f64),
                            }
                        })
                        .collect();
                    methods.push(MethodRow {
                        method: a.method(est),
                        label: a.label.clone(),
                        algo: a.algo,
                        estimation: est.name(),
                        seeds_done: done.len(),
                        seeds_total: member.len(),
                        ci: match done.len() {
                            0 => "none",
                            1 => "episodes",
                            _ => "seeds",
                        },
                        seeds: done_cells.iter().map(|&i| cells[i].train_seed).collect(),
                        points,
                    });
                }
            }
            tables.push(ResultTable {
                env: task.env.clone(),
                dataset: di.map(|d| task.datasets[d].name.clone()),
                score: if normalized { "normalized" } else { "return" },
                figures: Vec::new(),
                methods,
            });
        }
    }
    let mut panels = Vec::new();
    for t in &mut tables {
        let series: Vec<Series> = t
            .methods
            .iter()
            .map(|m| Series {
                label: m.method.clone(),
                points: m
                    .points
                    .iter()
                    .filter_map(|p| {
                        p.mean
                            .map(|mean| (p.drop_rate, mean, p.ci95.unwrap_or(0.0)))
                    })
                    .collect(),
            })
            .filter(|s| !s.points.is_empty())
            .collect();
        if series.is_empty() {
            continue;
        }
        let (stem, title) = match &t.dataset {
            Some(d) => (format!("fig-{}-{d}", t.env), format!("{} — {d}", t.env)),
            None => (format!("fig-{}", t.env), t.env.clone()),
        };
        for ext in ["png", "svg"] {
            let name = format!("{stem}.{ext}");
            write_figure(&series, &title, t.score == "return", &sw.out.join(&name))?;
            t.figures.push(name);
        }
        panels.push((
            (t.env.clone(), t.dataset.clone()),
            t.score == "return",
            Panel { title, series },
        ));
    }
    // all tables side by side, where they share a y axis's meaning
    let mut figures = Vec::new();
    let raw = panels.first().is_some_and(|(_, r, _)| *r);
    if panels.len() > 1 && panels.iter().all(|(_, r, _)| *r == raw) {
        let keys: Vec<(String, Option<String>)> = panels.iter().map(|(k, ..)| k.clone()).collect();
        let (order, cols) = grid_layout(&keys);
        let mut panels: Vec<Option<Panel>> = panels.into_iter().map(|(.., p)| Some(p)).collect();
        let panels: Vec<Panel> = order.iter().filter_map(|&i| panels[i].take()).collect();
        // the legend in the tables' method order, of the methods with results
        let mut legend: Vec<&str> = Vec::new();
        for m in tables.iter().flat_map(|t| t.methods.iter()) {
            let drawn = panels
                .iter()
                .any(|p| p.series.iter().any(|s| s.label == m.method));
            if drawn && !legend.contains(&m.method.as_str()) {
                legend.push(&m.method);
            }
        }
        let name = std::path::Path::new(&sw.file)
            .file_stem()
            .map_or_else(|| sw.file.clone(), |s| s.to_string_lossy().into_owned());
        let title = format!(
            "{name}: {} under frame drops",
            if raw { "return" } else { "normalized score" }
        );
        for ext in ["png", "svg"] {
            let file = format!("fig-grid.{ext}");
            write_grid(&panels, cols, &legend, &title, raw, &sw.out.join(&file))?;
            figures.push(file);
        }
    }
    let report = Report {
        config: sw.file.clone(),
        drop_rates: sw.drop_rates.clone(),
        episodes: sw.episodes,
        eval_seed: sw.eval_seed,
        figures,
        tables,
    };
    crate::write_atomic(
        &sw.out.join("results.json"),
        serde_json::to_string_pretty(&report)?.as_bytes(),
    )?;
    crate::write_atomic(&sw.out.join("results.md"), markdown(&report).as_bytes())?;
    Ok(report)
}

/// The order and column count of a grid of tables given as (task, dataset): a task per column
/// and a dataset per row (the paper's Fig. 5) where every task has the same datasets and there
/// are at most four tasks, the datasets in the first task's order; else the tables' own order
/// in three columns.
fn grid_layout(keys: &[(String, Option<String>)]) -> (Vec<usize>, usize) {
    let mut envs: Vec<&str> = Vec::new();
    let mut datasets: Vec<Option<&str>> = Vec::new();
    for (e, d) in keys {
        if !envs.contains(&e.as_str()) {
            envs.push(e);
        }
        if !datasets.contains(&d.as_deref()) {
            datasets.push(d.as_deref());
        }
    }
    let find = |e: &str, d: Option<&str>| {
        keys.iter()
            .position(|(ke, kd)| ke == e && kd.as_deref() == d)
    };
    let full = keys.len() == envs.len() * datasets.len()
        && envs
            .iter()
            .all(|e| datasets.iter().all(|d| find(e, *d).is_some()));
    if full && envs.len() <= 4 && datasets.len() > 1 {
        let order = datasets
            .iter()
            .flat_map(|d| envs.iter().filter_map(move |e| find(e, *d)))
            .collect();
        (order, envs.len())
    } else {
        ((0..keys.len()).collect(), 3)
    }
}

/// The cells and results with each seed's per-rate cells (`train_drop = "per-rate"`) taken
/// together: one entry per seed, holding the settings of its done drop-rate cells.
fn per_seed(
    cells: &[Cell],
    loaded: Vec<Option<EvalReport>>,
) -> (Vec<Cell>, Vec<Option<EvalReport>>) {
    let (mut out_cells, mut out): (Vec<Cell>, Vec<Option<EvalReport>>) = (Vec::new(), Vec::new());
    for (c, r) in cells.iter().zip(loaded) {
        let same = |o: &Cell| {
            o.train_drop.is_some()
                && (o.task, o.dataset, o.algo, o.seed) == (c.task, c.dataset, c.algo, c.seed)
        };
        match out_cells
            .iter()
            .position(same)
            .filter(|_| c.train_drop.is_some())
        {
            Some(i) => match (&mut out[i], r) {
                (Some(into), Some(r)) => into.results.extend(r.results),
                (slot @ None, Some(r)) => *slot = Some(r),
                (_, None) => {}
            },
            None => {
                out_cells.push(c.clone());
                out.push(r);
            }
        }
    }
    (out_cells, out)
}

pub(crate) fn markdown(r: &Report) -> String {
    let mut s = format!(
        "# Sweep results: {}\n\n\
         Entries: D4RL normalized score (raw return where a task has no reference scores), \
         mean over the training seeds of each seed's mean ± 95% CI (Student t over the \
         seeds); a method with one seed done shows the CI over its episodes instead. \
         {} episodes per setting, eval seed {}. Frozen online policies (td3) are one cell per \
         task, online-trained ones (rlrd) a run per task, seed and drop rate, both the same in \
         each dataset's table. Written by `d3d sweep`.\n",
        r.config, r.episodes, r.eval_seed
    );
    if let Some(png) = r.figures.iter().find(|f| f.ends_with(".png")) {
        s += &format!("\n![every table side by side]({png})\n");
    }
    for t in &r.tables {
        let title = match &t.dataset {
            Some(d) => format!("{} — {d}", t.env),
            None => t.env.clone(),
        };
        s += &format!("\n## {title}\n\n");
        if t.score == "return" {
            s += "(raw returns: no reference scores for this task)\n\n";
        }
        s += &table_header(&r.drop_rates, "seeds");
        for m in &t.methods {
            s += &format!("| {} |", m.method);
            for p in &m.points {
                s += &match (p.mean, p.ci95) {
                    (Some(mean), Some(ci)) => format!(" {mean:.1} ± {ci:.1} |"),
                    (Some(mean), None) => format!(" {mean:.1} |"),
                    _ => " – |".into(),
                };
            }
            let note = if m.seeds_done == 1 {
                " (1 seed: CI over episodes)"
            } else {
                ""
            };
            s += &format!(" {}/{}{note} |\n", m.seeds_done, m.seeds_total);
        }
        if t.methods.iter().any(|m| m.seeds_done > 1) {
            s += &per_seed_table(r, t);
        }
        if t.methods
            .iter()
            .any(|m| m.points.iter().any(|p| p.success.is_some()))
        {
            s += "\nSuccess rate (episodes with the task's success flag on more than 25 steps, \
                  pen 20; mean over the done seeds):\n\n";
            s += &table_header(&r.drop_rates, "seeds");
            for m in &t.methods {
                s += &format!("| {} |", m.method);
                for p in &m.points {
                    s += &p
                        .success
                        .map_or(" – |".into(), |x| format!(" {:.0}% |", 100.0 * x));
                }
                s += &format!(" {}/{} |\n", m.seeds_done, m.seeds_total);
            }
        }
        if let Some(png) = t.figures.iter().find(|f| f.ends_with(".png")) {
            s += &format!("\n![{title}]({png})\n");
        }
    }
    s
}

/// A markdown table's header: `method`, one column per drop rate, then `last`.
pub(crate) fn table_header(drop_rates: &[f64], last: &str) -> String {
    let mut s = String::from("| method |");
    for rate in drop_rates {
        s += &format!(" μ = {rate} |");
    }
    s += &format!(" {last} |\n|---|");
    for _ in drop_rates {
        s += "---:|";
    }
    s + "---|\n"
}

/// Each training seed's own mean (over its episodes), for the methods with several seeds: the
/// spread a mean ± CI over three seeds summarises.
pub(crate) fn per_seed_table(r: &Report, t: &ResultTable) -> String {
    let mut s = String::from(
        "\nPer training seed (each seed's mean over its episodes, in the order of the last \
         column):\n\n",
    );
    s += &table_header(&r.drop_rates, "training seeds");
    for m in t.methods.iter().filter(|m| m.seeds_done > 1) {
        s += &format!("| {} |", m.method);
        for p in &m.points {
            let v: Vec<String> = p.per_seed.iter().map(|x| format!("{x:.1}")).collect();
            s += &format!(" {} |", v.join(" / "));
        }
        let seeds: Vec<String> = m
            .seeds
            .iter()
            .map(|x| x.map_or_else(|| "?".to_string(), |x| x.to_string()))
            .collect();
        s += &format!(" {} |\n", seeds.join(", "));
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    fn table(success: Option<f64>) -> Report {
        Report {
            config: "s.toml".into(),
            drop_rates: vec![0.0, 0.5],
            episodes: 10,
            eval_seed: 0,
            figures: Vec::new(),
            tables: vec![ResultTable {
                env: "AdroitHandPen-v2".into(),
                dataset: Some("expert".into()),
                score: "normalized",
                figures: Vec::new(),
                methods: vec![MethodRow {
                    method: "BC".into(),
                    label: "BC".into(),
                    algo: Algo::Bc,
                    estimation: "hold",
                    seeds_done: 1,
                    seeds_total: 1,
                    ci: "episodes",
                    seeds: vec![Some(0)],
                    points: [0.0, 0.5]
                        .iter()
                        .map(|&rate| Point {
                            drop_rate: rate,
                            mean: Some(50.0),
                            ci95: Some(5.0),
                            per_seed: vec![50.0],
                            success,
                        })
                        .collect(),
                }],
            }],
        }
    }

    /// Tables of every task × dataset pair make a grid with a task per column and a dataset
    /// per row; others keep their order in three columns.
    #[test]
    fn grid_puts_tasks_in_columns_and_datasets_in_rows() {
        let key = |e: &str, d: &str| (e.to_string(), Some(d.to_string()));
        let full = [
            key("door", "cloned"),
            key("door", "expert"),
            key("pen", "cloned"),
            key("pen", "expert"),
            key("relocate", "cloned"),
            key("relocate", "expert"),
        ];
        assert_eq!(grid_layout(&full), (vec![0, 2, 4, 1, 3, 5], 3));
        let ragged = [
            key("hopper", "expert"),
            key("hopper", "medium"),
            key("walker", "expert"),
        ];
        assert_eq!(grid_layout(&ragged), (vec![0, 1, 2], 3));
    }

    /// Adroit tables get a success-rate table beside the scores; others do not.
    #[test]
    fn success_rates_get_their_own_table() {
        let md = markdown(&table(Some(0.8)));
        assert!(md.contains("Success rate"), "{md}");
        assert!(md.contains("| BC | 80% | 80% | 1/1 |"), "{md}");
        let md = markdown(&table(None));
        assert!(!md.contains("Success rate"), "{md}");
        let json = serde_json::to_string(&table(None)).expect("json");
        assert!(!json.contains("success"), "{json}");
    }
}
