//! CQL (Kumar et al. 2020; CORL's defaults), the paper's offline actor-critic baseline. Its run
//! folder's `policy.safetensors` is the deterministic policy tanh(mean) with the state
//! normalizer folded in, a policy file for `d3d eval --policy` / `d3d collect --policy`;
//! evaluated, it sees the last received observation at a dropped frame. Networks, update and
//! training: d3d-nn's `cql`.

use std::ops::ControlFlow;
use std::path::Path;

use d3d_nn::cql::{train_cql, CqlConfig};

use crate::algorithm::{Algo, Algorithm, TrainProgress, TrainRequest, TrainSummary};
use crate::algos::bc::{policy_agent, policy_meta};
use crate::config::{config_file_methods, plain_run_config, resolve_config};
use crate::evaluate::{LoadOptions, LoadedAgent};
use crate::{Context, Result};

/// The registered CQL.
pub struct Cql;
pub static CQL: Cql = Cql;

plain_run_config!(
    CqlConfig,
    "CQL",
    CqlConfig::preset,
    d3d_nn::cql::read_config
);

impl Algorithm for Cql {
    fn algo(&self) -> Algo {
        Algo::Cql
    }
    fn name(&self) -> &'static str {
        "CQL"
    }
    fn tag(&self) -> &'static str {
        d3d_nn::cql::ALGO
    }

    config_file_methods!(CqlConfig);

    fn train(
        &self,
        req: &TrainRequest,
        progress: &mut dyn FnMut(&TrainProgress) -> ControlFlow<()>,
        _warn: &mut dyn FnMut(&str),
    ) -> Result<TrainSummary> {
        let cfg: CqlConfig =
            resolve_config(self.tag(), &req.spec.id, req.out, req.resume, &req.config)?;
        let id = &req.spec.id;
        let every = cfg.log_every.max(1);
        let model = train_cql(
            &cfg,
            policy_meta(req, &cfg.actor_hidden, cfg.seed),
            req.dataset,
            req.out,
            req.resume,
            req.device,
            &mut |p| {
                let l = &p.losses;
                let message = (p.step.is_multiple_of(every) || p.step == p.total).then(|| {
                    format!(
                        "{id} critic {:.3} cql {:.3} policy {:.3} α {:.3}",
                        0.5 * (l.q1 + l.q2),
                        0.5 * (l.cql1 + l.cql2),
                        l.policy,
                        l.alpha
                    )
                });
                progress(&TrainProgress {
                    step: p.step,
                    total: p.total,
                    message,
                })
            },
        )
        .context_with(|| format!("--out {}", req.out.display()))?;
        Ok(TrainSummary {
            steps: model.step(),
            line: format!(
                "{id} CQL ({:?} preset, seed {}): {} steps; policy {}",
                cfg.preset,
                cfg.seed,
                model.step(),
                req.out.join(d3d_nn::cql::POLICY_FILE).display()
            ),
        })
    }

    fn load_agent(&self, dir: &Path, opts: &LoadOptions) -> Result<LoadedAgent> {
        policy_agent(self, dir, d3d_nn::cql::POLICY_FILE, opts)
    }
}
