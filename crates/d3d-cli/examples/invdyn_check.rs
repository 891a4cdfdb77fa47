//! Diagnostic: how well a dataset's actions can be recovered from its states, by an inverse
//! dynamics MLP fed the K states before s_t too: f(s_{t-K}, ..., s_t, s_{t+1}) -> a_t
//! (f_φ is K = 0). Trains one fresh net per K on the same pairs (inputs z-scored with the
//! training split's statistics, raw actions, Adam), then prints the held-out action MSE (the
//! last 10% of episodes) with the MSE of predicting the mean action. A K > 0 far below K = 0
//! says s_t and s_{t+1} leave the action undetermined (observations without velocities, as
//! Adroit relocate's), which no planner can make up for.
//!
//!   cargo run --release -p d3d-cli --example invdyn_check -- DATASET.hdf5 [STEPS [K,K,...]]
//!
//! Before an episode's first state the first state is repeated. Net: Linear layers of 256
//! units (`INVDYN_CHECK_HIDDEN`), 3 of them, ReLU; batch 256, lr 1e-3, seed 0.
use d3d_core::sequence::{Normalizer, NormalizerKind};
use tch::nn::{self, Module, OptimizerConfig};
use tch::{Device, Kind, Tensor};

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let path = args.get(1).ok_or_else(|| anyhow::anyhow!("DATASET.hdf5"))?;
    let steps: usize = args.get(2).map_or(Ok(10_000), |s| s.parse())?;
    let ks: Vec<usize> = args
        .get(3)
        .map_or("0,1,2", String::as_str)
        .split(',')
        .map(str::parse)
        .collect::<Result<_, _>>()?;
    let hidden: i64 = std::env::var("INVDYN_CHECK_HIDDEN").map_or(Ok(256), |v| v.parse())?;
    let (ds, _) = d3d_data::read_any(path)?;
    let (d, m) = (ds.obs_dim, ds.act_dim);
    let episodes = ds.episodes();
    anyhow::ensure!(
        episodes.len() >= 2,
        "{path}: {} episode(s); the check holds out whole episodes and needs 2 or more",
        episodes.len()
    );
    let split = episodes.len() - (episodes.len() / 10).max(1);
    let state = |i: usize| &ds.observations[i * d..(i + 1) * d];
    // z-scoring fitted on the training episodes' states (the first rows of the file)
    let norm = Normalizer::fit(
        NormalizerKind::Gaussian,
        &ds.observations[..episodes[split].start * d],
        d,
    );
    println!(
        "{path}: {} episodes ({} held out), obs {d}, act {m}, {steps} steps per K",
        episodes.len(),
        episodes.len() - split
    );
    for &k in &ks {
        // rows [s_{t-k}, ..., s_t, s_{t+1}] and a_t, pairs inside an episode only
        let w = ((k + 2) * d) as i64;
        let rows = |eps: &[d3d_core::dataset::Episode]| {
            let (mut x, mut y) = (Vec::new(), Vec::new());
            for e in eps {
                for t in e.start..e.end.saturating_sub(1) {
                    let past = (0..=k)
                        .rev()
                        .map(|back| t.saturating_sub(back).max(e.start));
                    for i in past.chain([t + 1]) {
                        x.extend(
                            state(i)
                                .iter()
                                .enumerate()
                                .map(|(j, v)| norm.normalize_one(j, f64::from(*v)) as f32),
                        );
                    }
                    y.extend_from_slice(&ds.actions[t * m..(t + 1) * m]);
                }
            }
            let rows = (y.len() / m) as i64;
            (
                Tensor::from_slice(&x).view([rows, w]),
                Tensor::from_slice(&y).view([rows, m as i64]),
            )
        };
        let (xt, yt) = rows(&episodes[..split]);
        let (xv, yv) = rows(&episodes[split..]);
        tch::manual_seed(0);
        let vs = nn::VarStore::new(Device::Cpu);
        let net = nn::seq()
            .add(nn::linear(vs.root() / "l0", w, hidden, Default::default()))
            .add_fn(|x| x.relu())
            .add(nn::linear(
                vs.root() / "l1",
                hidden,
                hidden,
                Default::default(),
            ))
            .add_fn(|x| x.relu())
            .add(nn::linear(
                vs.root() / "l2",
                hidden,
                m as i64,
                Default::default(),
            ));
        let mut opt = nn::Adam::default().build(&vs, 1e-3)?;
        let rows = xt.size()[0];
        let start = std::time::Instant::now();
        for _ in 0..steps {
            let idx = Tensor::randint(rows, [256], (Kind::Int64, Device::Cpu));
            let loss = net
                .forward(&xt.index_select(0, &idx))
                .mse_loss(&yt.index_select(0, &idx), tch::Reduction::Mean);
            opt.backward_step(&loss);
        }
        // per action dimension: held-out MSE, and that of the training mean action; the
        // overall figures are their means (every dimension has the same rows)
        let per_dim = |p: &Tensor| -> Vec<f64> {
            Vec::<f64>::try_from(
                (p - &yv)
                    .square()
                    .mean_dim(0, false, Kind::Float)
                    .to_kind(Kind::Double),
            )
            .unwrap_or_default()
        };
        let err = per_dim(&tch::no_grad(|| net.forward(&xv)));
        let base = per_dim(&yt.mean_dim(0, true, Kind::Float).expand_as(&yv));
        let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len().max(1) as f64;
        let train = tch::no_grad(|| net.forward(&xt).mse_loss(&yt, tch::Reduction::Mean));
        println!(
            "K = {k}: held-out action MSE {:.5} (train {:.5}; mean action {:.5}) in {:.0} s",
            mean(&err),
            train.double_value(&[]),
            mean(&base),
            start.elapsed().as_secs_f64()
        );
        let dims: Vec<String> = err
            .iter()
            .zip(&base)
            .enumerate()
            .map(|(j, (e, b))| format!("{j}:{e:.4}/{:.2}", e / b.max(1e-12)))
            .collect();
        println!(
            "  per dim (MSE/share of the mean action's): {}",
            dims.join(" ")
        );
    }
    Ok(())
}
