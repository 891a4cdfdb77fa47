//! Property tests of what user input can reach (random sizes, random kill points):
//! - a D3D config either fails `validate` with a message, or builds a model that trains a step
//!   and plans without a panic inside libtorch;
//! - a checkpoint commit interrupted at any point leaves a folder whose reader view and
//!   recovered state are the old checkpoint whole or the new one whole.

use std::path::Path;

use d3d_core::planning::Planner;
use d3d_core::sequence::Normalizer;
use d3d_nn::checkpoint::{self, COMMITTED_DIR, STAGING_DIR};
use d3d_nn::d3d::{CoarseConfig, D3dModel, DiffusionPlanner, ModelMeta, Preset, SequenceBatch};
use d3d_nn::NnError;
use proptest::prelude::*;
use tch::{Device, Kind, Tensor};

fn meta(obs: usize) -> ModelMeta {
    ModelMeta {
        env: "Toy-v0".into(),
        obs_dim: obs,
        act_dim: 2,
        normalizer: Normalizer::Gaussian {
            mean: vec![0.0; obs],
            std: vec![1.0; obs],
        },
        return_scale: 1.0,
        step: 0,
        differences: None,
    }
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 256, ..ProptestConfig::default() })]

    #[test]
    fn a_config_is_refused_or_trains_and_plans(
        horizon in 0usize..24,
        history in 0usize..10,
        levels in 1usize..4,
        dim in prop::sample::select(vec![0i64, 7, 8, 8, 16, 16]),
        kernel in prop::sample::select(vec![0i64, 2, 1, 3, 5, 5]),
        batch in prop::sample::select(vec![0usize, 1, 2, 3]),
        obs in 1usize..5,
        coarse in prop::option::of((0usize..6, prop::sample::select(vec![0usize, 3, 2, 4, 8]))),
    ) {
        tch::set_num_threads(1);
        let mut cfg = Preset::Tiny.config("Toy-v0");
        cfg.horizon = horizon;
        cfg.history = history;
        cfg.unet.dim = dim;
        cfg.unet.kernel = kernel;
        cfg.unet.dim_mults = (0..levels as u32).map(|l| 1 << l).collect();
        cfg.batch_size = batch;
        cfg.coarse = coarse.map(|(stride, tokens)| CoarseConfig {
            stride,
            tokens,
            unet: cfg.unet.clone(),
            backbone: Default::default(),
            transformer: None,
        });
        let Ok(()) = cfg.validate() else {
            return Ok(());
        };
        let mut model = D3dModel::new(&cfg, meta(obs), Device::Cpu).expect("a valid config");
        let (b, h, o) = (batch as i64, horizon as i64, obs as i64);
        let f = (Kind::Float, Device::Cpu);
        let batch = SequenceBatch {
            actions: None,
            states: Tensor::rand([b, h, o], f),
            returns: Tensor::rand([b, 1], f),
            history: Tensor::randint_low(1, history as i64 + 1, [b], (Kind::Int64, Device::Cpu)),
            s: Tensor::rand([b, o], f),
            s_next: Tensor::rand([b, o], f),
            a: Tensor::rand([b, 2], f),
            coarse: cfg.coarse.as_ref().map(|k| {
                (Tensor::rand([b, k.tokens as i64, o], f), Tensor::rand([b, 1], f))
            }),
        };
        model.train_step(&batch).expect("a train step");
        let mut planner = DiffusionPlanner::new(model);
        let hist = vec![vec![vec![0.1; obs]; history], vec![vec![0.2; obs]]];
        let plans = planner.plan(&hist).expect("a plan");
        prop_assert!(plans.iter().all(|p| p.len() == cfg.plan_length()));
    }

    #[test]
    fn an_interrupted_commit_is_all_or_nothing(
        files in 1usize..6,
        written in 0usize..6,
        moved in 0usize..6,
        committed in any::<bool>(),
    ) {
        let tmp = tempfile::tempdir().expect("tmp");
        let dir = tmp.path();
        let names: Vec<String> = (0..files).map(|i| format!("f{i}.bin")).collect();
        let write_all = |tag: &str| {
            let names = names.clone();
            let tag = tag.to_string();
            move |stage: &Path| -> Result<(), NnError> {
                for n in &names {
                    std::fs::write(stage.join(n), format!("{tag}:{n}"))
                        .map_err(|e| NnError::file(stage, e))?;
                }
                Ok(())
            }
        };
        checkpoint::commit(dir, write_all("old")).expect("old");
        let view = |dir: &Path| -> Vec<String> {
            names
                .iter()
                .map(|n| std::fs::read_to_string(checkpoint::file(dir, n)).expect("read"))
                .collect()
        };
        let all = |tag: &str| -> Vec<String> {
            names.iter().map(|n| format!("{tag}:{n}")).collect()
        };
        prop_assert_eq!(view(dir), all("old"));
        if committed {
            // the commit point passed; the kill came after `moved` files were moved in
            std::fs::create_dir(dir.join(COMMITTED_DIR)).expect("mkdir");
            for (i, n) in names.iter().enumerate() {
                let to = if i < moved { dir.join(n) } else { dir.join(COMMITTED_DIR).join(n) };
                std::fs::write(to, format!("new:{n}")).expect("write");
            }
            prop_assert_eq!(view(dir), all("new"));
            checkpoint::recover(dir).expect("recover");
            prop_assert_eq!(view(dir), all("new"));
        } else {
            // the writing failed (a full disk) after `written` files: nothing changes
            let names2 = names.clone();
            let r = checkpoint::commit(dir, move |stage: &Path| -> Result<(), NnError> {
                for n in names2.iter().take(written) {
                    std::fs::write(stage.join(n), format!("new:{n}"))
                        .map_err(|e| NnError::file(stage, e))?;
                }
                Err(NnError::Invalid("disk full".into()))
            });
            prop_assert!(r.is_err());
            prop_assert_eq!(view(dir), all("old"));
            checkpoint::recover(dir).expect("recover");
            prop_assert!(!dir.join(STAGING_DIR).exists());
            prop_assert_eq!(view(dir), all("old"));
        }
        checkpoint::commit(dir, write_all("next")).expect("next");
        prop_assert_eq!(view(dir), all("next"));
    }
}
