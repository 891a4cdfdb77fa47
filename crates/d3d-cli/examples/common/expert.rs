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

/// The expert and a twin env: at each state of a run, where the expert's action would take it.
pub struct ExpertTwin {
    pub expert: Expert,
    twin: Box<dyn d3d_mujoco::MujocoTask>,
}

impl ExpertTwin {
    pub fn new(env_id: &str) -> anyhow::Result<Self> {
        Ok(Self {
            expert: Expert::load(env_id)?,
            twin: d3d_mujoco::make(env_id, &d3d_mujoco::EnvOptions::default())?,
        })
    }

    /// Call with the run's own reset: a reset arms the twin's step (Adroit refuses a step
    /// before one); `next` then places it at each state.
    pub fn reset(&mut self, seed: u64) -> anyhow::Result<()> {
        self.twin.reset(Some(seed))?;
        Ok(())
    }

    /// The expert's action at `env`'s current state (observation `obs`), and the state it
    /// reaches: (a_e, s'_e).
    pub fn next(
        &mut self,
        env: &dyn d3d_mujoco::MujocoTask,
        obs: &[f64],
    ) -> anyhow::Result<(Vec<f32>, Vec<f64>)> {
        let spec = env.spec();
        let a_e = self.expert.act(obs, &spec.action_low, &spec.action_high)?;
        self.twin.set_state(&env.get_state())?;
        let s_e = self.twin.step(&a_e)?.obs;
        Ok((a_e, s_e))
    }
}
