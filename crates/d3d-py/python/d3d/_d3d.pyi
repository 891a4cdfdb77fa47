"""Type stubs of the native module (crates/d3d-py/src); the documented API is `d3d`'s."""

from typing import Any, Callable

import numpy as np
import numpy.typing as npt

__version__: str

def env_ids() -> list[str]: ...
def set_asset_root(prefix: str, path: str) -> None: ...
def set_threads(n: int) -> None:
    """libtorch's intra-op threads for the agents' networks (the CLI's ``--threads``)."""

def normalized_score(env: str, ret: float) -> float | None:
    """D4RL's normalized score of return ``ret`` on ``env`` (None without references)."""

def load_dataset(path: str) -> tuple[dict[str, Any], str]: ...
def collect(
    env: str,
    out: str,
    policy: str = "expert",
    mix: list[str] | None = None,
    transitions: int = 1_000_000,
    seed: int = 0,
    noise: float = 0.0,
    envs: int = 16,
    use_contact_forces: bool | None = None,
    threads: int | None = None,
    progress: bool = True,
) -> dict[str, Any]: ...
def load_agent(
    source: str,
    env: str | None = None,
    estimation: str | None = None,
    seed: int = 0,
    device: str = "cpu",
    target_return: float | None = None,
    sampler: str | None = None,
    warm_start: str | None = None,
    history: int | None = None,
) -> Agent: ...
def evaluate(
    agent: Agent | Callable[[npt.NDArray[np.float64], npt.NDArray[np.bool_]], Any],
    env: str | None = None,
    drop_rates: list[float] | None = None,
    episodes: int = 10,
    seed: int = 0,
    estimation: list[str] | None = None,
    burst_length: float | None = None,
    hold_last: bool = False,
    label: str | None = None,
    dataset: str | None = None,
    json: str | None = None,
    threads: int | None = None,
    progress: bool = True,
) -> str: ...

class Env:
    def __init__(
        self,
        id: str,
        drop_rate: float = 0.0,
        burst_length: float | None = None,
        mask: list[bool] | None = None,
        drop_seed: int = 0,
        use_contact_forces: bool | None = None,
    ) -> None: ...
    id: str
    obs_dim: int
    act_dim: int
    max_episode_steps: int
    action_bounds: tuple[list[float], list[float]]
    drop_config: str
    def reset(self, seed: int | None = None) -> npt.NDArray[np.float64]: ...
    def step(
        self, action: npt.NDArray[np.float32]
    ) -> tuple[npt.NDArray[np.float64], float, bool, bool, dict[str, Any]]: ...
    def get_state(self) -> dict[str, list[float]]: ...
    def set_state(self, state: dict[str, list[float]]) -> npt.NDArray[np.float64]: ...

class VecEnv:
    def __init__(
        self,
        id: str,
        num_envs: int,
        drop_rate: float = 0.0,
        burst_length: float | None = None,
        mask: list[bool] | None = None,
        drop_seed: int = 0,
        use_contact_forces: bool | None = None,
        threads: int | None = None,
    ) -> None: ...
    num_envs: int
    id: str
    obs_dim: int
    act_dim: int
    max_episode_steps: int
    action_bounds: tuple[list[float], list[float]]
    def reset(self, seeds: list[int | None]) -> npt.NDArray[np.float64]: ...
    def step(
        self, actions: npt.NDArray[np.float32]
    ) -> tuple[
        npt.NDArray[np.float64],
        npt.NDArray[np.float64],
        npt.NDArray[np.bool_],
        npt.NDArray[np.bool_],
        dict[str, npt.NDArray[Any]],
    ]: ...

class Agent:
    """A trained agent, batched over n episodes: ``reset(n)``, then one ``act`` per step."""

    algo: str
    name: str
    summary: str
    env: str
    obs_dim: int
    act_dim: int
    estimation: str
    estimations: list[str]
    def reset(self, n: int, seeds: list[int] | None = None) -> None:
        """Starts ``n`` episodes; the next ``act`` gets their reset observations."""
    def act(
        self,
        observations: npt.NDArray[np.float64],
        dropped: npt.NDArray[np.bool_] | None = None,
        rewards: npt.NDArray[np.float64] | None = None,
        active: npt.NDArray[np.bool_] | None = None,
    ) -> npt.NDArray[np.float32]:
        """Actions [n, act_dim] for observations [n, obs_dim]; dropped rows are estimated."""
    def substitutes(self) -> npt.NDArray[np.float64] | None:
        """The states put in place of dropped observations at the last ``act`` (NaN: none)."""
def train(
    algo: str,
    env: str,
    dataset: str,
    out: str,
    preset: str | None = None,
    config: str | None = None,
    steps: int | None = None,
    seed: int | None = None,
    resume: bool = False,
    train_drop_rate: float | None = None,
    train_drop_seed: int = 0,
    device: str = "cpu",
    threads: int | None = None,
    progress: bool = True,
) -> dict[str, Any]: ...
def train_online(
    algo: str,
    env: str,
    out: str,
    steps: int | None = None,
    seed: int = 0,
    resume: bool = False,
    preset: str | None = None,
    config: str | None = None,
    drop_rate: float | None = None,
    random_delays: bool = False,
    max_obs_delay: int | None = None,
    max_act_delay: int | None = None,
    start_steps: int | None = None,
    backup: str | None = None,
    eval_interval: int | None = None,
    eval_episodes: int | None = None,
    checkpoint_interval: int | None = None,
    use_contact_forces: bool | None = None,
    save_replay: str | None = None,
    device: str = "cpu",
    threads: int | None = None,
    progress: bool = True,
) -> dict[str, Any]: ...
