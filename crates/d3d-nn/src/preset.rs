//! The model presets every algorithm's config is made from: `paper` (the paper's or the
//! reference implementation's sizes), `cpu` (sized to train a cell in hours on one core) and
//! `tiny` (seconds-long runs for tests). Each algorithm's module says what its presets hold.

/// Model presets (D3D's values below; DT, DeFog and BC: at their configs' `preset`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[cfg_attr(feature = "clap", derive(clap::ValueEnum))]
#[serde(rename_all = "kebab-case")]
pub enum Preset {
    /// D3D Table II: H = 100 (MuJoCo) / 20 (pen) / 40 (door, relocate, hammer), K = 200, U-Net
    /// dim 128 mults (1, 4, 8), ω = 1.2, α = 0.5, C = 20 (10 for pen, where C = 20 would leave
    /// no state to plan), 2e6 steps, inverse dynamics 1024 hidden; DDPM over all K steps.
    Paper,
    /// A CPU-sized model: H = 32 (Adroit: pen 20, the others 40), C = 8, dim 32 mults (1, 2),
    /// K = 100 sampled by DDIM in 5 steps, warm-started from the previous plan at k0 = 29
    /// (cold: an episode's first plan), 150k steps (the reasons and measurements are at
    /// `Preset::config`).
    Cpu,
    /// Seconds-long runs for tests: H = 8, C = 2, dim 8, K = 10.
    Tiny,
}

impl Preset {
    /// The preset's name in configs and on the command line.
    pub fn name(self) -> &'static str {
        match self {
            Preset::Paper => "paper",
            Preset::Cpu => "cpu",
            Preset::Tiny => "tiny",
        }
    }
}
