//! Diagnostic: how well a trained D3D run's plans track the dataset. For random windows with a
//! full history of C real states, plans from the history and prints, per plan position after
//! the history, the mean absolute error (raw units) of the plan against the dataset's states,
//! beside that of holding the last history state. Then, in the model's normalized space (where
//! the diffusion model and f_φ work), the worst dimensions of the first planned state against
//! holding, and the action error against the dataset's a_t of f_φ(s_t, s_{t+1}) with the true
//! and with the planned s_{t+1}: a plan worse than holding, or f_φ good on true pairs but not on
//! planned ones, is a model that cannot control (e.g. the `cdf` normalizer on a dimension whose
//! values sit in a tiny range, docs/notes/d3d-walker2d-diagnosis.md).
//!
//!   cargo run --release -p d3d-cli --example plan_check -- RUN_DIR DATASET.hdf5 [WINDOWS [SAMPLER [GUIDANCE_W]]]
//!
//! `PLAN_CHECK_TRUE_DIMS=13,16` adds f_φ's action error with those dimensions of the planned
//! s_{t+1} replaced by the true ones (which dimensions' errors cost the actions);
//! `PLAN_CHECK_SHOW_DIM=12` prints dimension 12's planned and true s_{t+1} of the first windows;
//! `PLAN_CHECK_HISTORY=n` plans from n ≤ C states, `PLAN_CHECK_EPISODE_START=1` takes only
//! windows that start an episode (with n = 1: the plan an episode's first decision gets).
use d3d_core::planning::Planner;
use d3d_core::sequence::SequenceData;
use d3d_nn::d3d::{D3dModel, DiffusionPlanner};
use rand::{Rng, SeedableRng};

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let run = std::path::Path::new(&args[1]);
    let (ds, _) = d3d_data::read_any(&args[2])?;
    let n: usize = args.get(3).map_or(Ok(64), |s| s.parse())?;
    let mut model = D3dModel::load(run, tch::Device::Cpu, false)?;
    if let Some(s) = args.get(4) {
        model.cfg.sampler.sampler = s.parse().map_err(anyhow::Error::msg)?;
    }
    if let Some(w) = args.get(5) {
        model.cfg.sampler.guidance = d3d_nn::diffusion::Guidance::Cfg { w: w.parse()? };
    }
    // the whole plan the agent sees (with a coarse level: interpolated past the fine plan)
    let h = model.cfg.plan_length();
    let c = match std::env::var("PLAN_CHECK_HISTORY") {
        Ok(v) => v.parse::<usize>()?.clamp(1, model.cfg.history),
        Err(_) => model.cfg.history,
    };
    let at_start = std::env::var_os("PLAN_CHECK_EPISODE_START").is_some();
    let seq = SequenceData::new(&ds, h, &model.cfg.returns);
    let d = ds.obs_dim;
    let mut p = DiffusionPlanner::new(model);
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
    let mut hists = Vec::new();
    let mut truth = Vec::new();
    let mut act_rows = Vec::new();
    while hists.len() < n {
        let w = rng.random_range(0..seq.windows.len());
        let (k, o) = seq.windows[w];
        if o + h > seq.episodes[k].len() || (at_start && o != 0) {
            continue;
        }
        let rows = seq.window_rows(w);
        let states: Vec<Vec<f64>> = rows
            .iter()
            .map(|r| {
                ds.observations[r * d..(r + 1) * d]
                    .iter()
                    .map(|x| f64::from(*x))
                    .collect()
            })
            .collect();
        act_rows.push(rows[c - 1]);
        hists.push(states[..c].to_vec());
        truth.push(states);
    }
    let plans = p.plan(&hists)?;
    let c0 = c;
    let per_dim: Vec<(f64, f64)> = (0..d)
        .map(|j| {
            let n = plans.len() as f64;
            (
                plans
                    .iter()
                    .zip(&truth)
                    .map(|(pl, tr)| (pl[c0][j] - tr[c0][j]).abs())
                    .sum::<f64>()
                    / n,
                truth
                    .iter()
                    .map(|tr| (tr[c0 - 1][j] - tr[c0][j]).abs())
                    .sum::<f64>()
                    / n,
            )
        })
        .collect();
    println!("first planned state, per dim (plan, hold): {per_dim:.3?}");
    if let Ok(j) = std::env::var("PLAN_CHECK_SHOW_DIM") {
        let j: usize = j.parse()?;
        let show: Vec<String> = plans
            .iter()
            .zip(&truth)
            .take(12)
            .map(|(pl, tr)| format!("{:.2}/{:.2}", pl[c0][j], tr[c0][j]))
            .collect();
        println!(
            "dim {j}, planned/true s_t+1 of the first windows: {}",
            show.join(" ")
        );
    }
    println!("pos  plan_mae  hold_mae  plan_vs_previous_true");
    for k in c..h {
        let (mut e_plan, mut e_hold, mut e_lag) = (0.0, 0.0, 0.0);
        for (pl, tr) in plans.iter().zip(&truth) {
            for j in 0..d {
                e_plan += (pl[k][j] - tr[k][j]).abs();
                e_hold += (tr[c - 1][j] - tr[k][j]).abs();
                e_lag += (pl[k][j] - tr[k - 1][j]).abs();
            }
        }
        let z = (n * d) as f64;
        println!(
            "{k:>3}  {:>8.4}  {:>8.4}  {:>8.4}",
            e_plan / z,
            e_hold / z,
            e_lag / z
        );
    }
    normalized_report(&p, &plans, &truth, &act_rows, &ds, c)
}

/// Squared errors in the model's normalized space: the first planned state per dimension (the
/// five worst, against holding s_t), and f_φ's actions against the dataset's.
fn normalized_report(
    p: &DiffusionPlanner,
    plans: &[Vec<Vec<f64>>],
    truth: &[Vec<Vec<f64>>],
    act_rows: &[usize],
    ds: &d3d_core::Dataset,
    c: usize,
) -> anyhow::Result<()> {
    let norm = &p.model.meta.normalizer;
    let (d, a) = (ds.obs_dim, ds.act_dim);
    let n = plans.len();
    let tensor = |rows: Vec<&Vec<f64>>| {
        let flat: Vec<f32> = rows
            .iter()
            .flat_map(|s| {
                s.iter()
                    .enumerate()
                    .map(|(j, x)| norm.normalize_one(j, *x) as f32)
            })
            .collect();
        tch::Tensor::from_slice(&flat).reshape([n as i64, d as i64])
    };
    let s_t = tensor(truth.iter().map(|t| &t[c - 1]).collect());
    let s_next = tensor(truth.iter().map(|t| &t[c]).collect());
    let planned = tensor(plans.iter().map(|pl| &pl[c]).collect());
    let per_dim = |x: &tch::Tensor| -> anyhow::Result<Vec<f64>> {
        let v = (x - &s_next).square().mean_dim(0, false, tch::Kind::Double);
        Ok(Vec::try_from(v)?)
    };
    let (e_plan, e_hold) = (per_dim(&planned)?, per_dim(&s_t)?);
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
    println!(
        "normalized first planned state: MSE plan {:.4}, hold {:.4}",
        mean(&e_plan),
        mean(&e_hold)
    );
    let mut worst: Vec<usize> = (0..d).collect();
    worst.sort_by(|i, j| e_plan[*j].total_cmp(&e_plan[*i]));
    let worst: Vec<String> = worst[..5.min(d)]
        .iter()
        .map(|&j| format!("{j}: {:.4} (hold {:.4})", e_plan[j], e_hold[j]))
        .collect();
    println!("  worst dims (plan MSE): {}", worst.join(", "));
    let actions: Vec<f32> = act_rows
        .iter()
        .flat_map(|r| ds.actions[r * a..(r + 1) * a].iter().copied())
        .collect();
    let actions = tch::Tensor::from_slice(&actions).reshape([n as i64, a as i64]);
    let mse = |x: &tch::Tensor| {
        (x - &actions)
            .square()
            .mean(tch::Kind::Double)
            .double_value(&[])
    };
    println!(
        "action MSE against the dataset's a_t: f(s_t, true s_t+1) {:.4}, f(s_t, planned s_t+1) \
         {:.4}, a = 0 {:.4}",
        mse(&p.model.inverse_normalized(&s_t, &s_next)),
        mse(&p.model.inverse_normalized(&s_t, &planned)),
        mse(&actions.zeros_like())
    );
    // which dimensions' plan errors cost the actions: the plan with these taken from the truth
    if let Ok(dims) = std::env::var("PLAN_CHECK_TRUE_DIMS") {
        let mixed = planned.copy();
        for j in dims.split(',').filter(|j| !j.is_empty()) {
            let j: i64 = j.trim().parse()?;
            mixed.select(1, j).copy_(&s_next.select(1, j));
        }
        println!(
            "  f(s_t, planned s_t+1 with dims {dims} true) {:.4}",
            mse(&p.model.inverse_normalized(&s_t, &mixed))
        );
    }
    Ok(())
}
