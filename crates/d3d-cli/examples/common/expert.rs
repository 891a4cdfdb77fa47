//! The frozen reference policy the diagnostics compare against (shared by the examples).
use d3d_nn::dapg::{self, DapgPolicy};
use d3d_nn::policy::ActorPolicy;

/// The reference policy: the shipped TD3 expert, or the Adroit task's DAPG mean action.
pub enum Expert {
    Td3(ActorPolicy),
    Dapg(DapgPolicy),
}

impl Expert {
    pub fn load(env_id: &str) -> anyhow::Result<Self> {
        use d3d_algos::policies::{resolve_policy, PolicyChoice};
        let level = if env_id.starts_with("AdroitHand") {
            "dapg"
        } else {
            "expert"
        };
        Ok(match resolve_policy(level, env_id)? {
            PolicyChoice::Dapg { path, .. } => Self::Dapg(DapgPolicy::load(&path)?),
            PolicyChoice::File(path) => Self::Td3(ActorPolicy::load(&path, tch::Device::Cpu)?),
            PolicyChoice::Random => anyhow::bail!("no expert policy for {env_id}"),
        })
    }

    pub fn act(&self, obs: &[f64], low: &[f32], high: &[f32]) -> anyhow::Result<Vec<f32>> {
        Ok(match self {
            Self::Td3(p) => p.act_batch(&[obs.to_vec()])?.remove(0),
            Self::Dapg(p) => dapg::clipped(&p.mean(obs)?, low, high),
        })
    }
}
