//! Diagnostic: how well a trained D3D run's plans track the dataset. For random windows with a
//! full history of C real states, plans from the history and prints, per plan position after
//! the history, the mean absolute error (raw units) of the plan against the dataset's states,
//! beside that of holding the last history state.
//!
//!   cargo run --release -p d3d-cli --example plan_check -- RUN_DIR DATASET.hdf5 [WINDOWS [SAMPLER [GUIDANCE_W]]]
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
    let (h, c) = (model.cfg.horizon, model.cfg.history);
    let seq = SequenceData::new(&ds, h, &model.cfg.returns);
    let d = ds.obs_dim;
    let mut p = DiffusionPlanner::new(model);
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
    let mut hists = Vec::new();
    let mut truth = Vec::new();
    while hists.len() < n {
        let w = rng.random_range(0..seq.windows.len());
        let (k, o) = seq.windows[w];
        if o + h > seq.episodes[k].len() {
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
    Ok(())
}
