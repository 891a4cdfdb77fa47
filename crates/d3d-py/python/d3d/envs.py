"""d3d's tasks as Gymnasium environments, seen through the RDMDP frame-drop protocol.

``gymnasium.make("d3d/Hopper-v4", drop_rate=0.4)`` gives a :class:`D3DEnv`; ``d3d.VecEnv`` steps N
of them on native threads. With ``drop_rate=0`` (the default) an env is the plain task, step for
step equal to Gymnasium's own. Under drops (paper eq. 1-2):

* a dropped step's observation is zeros and ``info["dropped"]`` is true;
* its reward is held back and handed over, summed, at the next received step (or at the
  episode's end), so the delivered rewards of an episode add up to its true return;
* ``info`` carries the truth: ``true_reward``, ``true_return``, ``delivered_return``,
  ``pending_reward``, ``steps``, ``dropped_steps``, ``drop_fraction``, ``longest_dropped_run``.

The drop pattern of an episode is a function of ``drop_seed`` and the episode's reset seed only,
so every algorithm sees the same pattern for the same seeds.
"""

from __future__ import annotations

from typing import Any, Sequence

import gymnasium
import numpy as np
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorEnv as _GymVectorEnv

from . import _native
from ._native import _d3d

__all__ = ["D3DEnv", "VecEnv", "env_ids", "register_envs"]

PREFIX = "d3d/"


def env_ids() -> list[str]:
    """Every task ID d3d knows (register them as ``d3d/<ID>``)."""
    return list(_d3d.env_ids())


def _check_assets(env_id: str) -> None:
    if env_id.startswith("AdroitHand") and not _native.has_robotics_assets():
        raise ValueError(
            f"{env_id}: the Adroit models come from gymnasium-robotics: "
            "pip install gymnasium-robotics==1.4.2 (or set D3D_ASSETS)"
        )


def _seed_from(rng: np.random.Generator) -> int:
    return int(rng.integers(0, 2**63 - 1))


class D3DEnv(gymnasium.Env):
    """One d3d task under frame drops, with Gymnasium's API.

    Args:
        env_id: the task's Gymnasium ID, e.g. ``"Hopper-v4"`` (``d3d.env_ids()`` lists them).
        drop_rate: μ, the probability that a step's observation is dropped, in [0, 1).
        burst_length: the mean length of a dropped run: drops follow a Gilbert–Elliott chain
            with stationary rate ``drop_rate`` (None: i.i.d. Bernoulli drops, the paper's).
        mask: explicit flags, ``mask[t]`` dropping step t + 1 of every episode (steps past its
            end are received); excludes ``drop_rate`` and ``burst_length``.
        drop_seed: the seed of the drop pattern (mixed with each episode's reset seed).
        use_contact_forces: Ant only: observe the contact forces (Ant-v4: 111 dims).
    """

    metadata = {"render_modes": []}

    def __init__(
        self,
        env_id: str,
        drop_rate: float = 0.0,
        burst_length: float | None = None,
        mask: Sequence[bool] | None = None,
        drop_seed: int = 0,
        use_contact_forces: bool | None = None,
    ) -> None:
        _check_assets(env_id)
        self._env = _d3d.Env(
            env_id,
            drop_rate=float(drop_rate),
            burst_length=None if burst_length is None else float(burst_length),
            mask=None if mask is None else [bool(m) for m in mask],
            drop_seed=int(drop_seed),
            use_contact_forces=use_contact_forces,
        )
        low, high = self._env.action_bounds
        self.observation_space = spaces.Box(
            -np.inf, np.inf, shape=(self._env.obs_dim,), dtype=np.float64
        )
        self.action_space = spaces.Box(
            np.asarray(low, np.float32), np.asarray(high, np.float32), dtype=np.float32
        )
        self.env_id = env_id
        self.drop_rate = float(drop_rate)
        self._seeded = False

    @property
    def max_episode_steps(self) -> int:
        """The task's time limit: ``truncated`` is set on this step."""
        return self._env.max_episode_steps

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Starts an episode; ``seed`` fixes the task's start and the drop pattern."""
        super().reset(seed=seed)
        if seed is None and not self._seeded:
            seed = _seed_from(self.np_random)
        if seed is not None:
            if seed < 0:
                raise ValueError(f"seed: must be at least 0, got {seed}")
            self._seeded = True
        obs = self._env.reset(seed)
        return obs, {"dropped": False}

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        action = np.ascontiguousarray(action, dtype=np.float32).reshape(-1)
        return self._env.step(action)

    def get_state(self) -> dict[str, np.ndarray]:
        """The simulator state (``qpos``, ``qvel`` and, on Adroit, the task's own keys)."""
        return {k: np.asarray(v) for k, v in self._env.get_state().items()}

    def set_state(self, qpos: Any, qvel: Any, **extra: Any) -> np.ndarray:
        """Sets the state as Gymnasium's ``set_state`` does; returns its observation."""
        state = {"qpos": qpos, "qvel": qvel, **extra}
        return self._env.set_state(
            {k: [float(x) for x in np.asarray(v, np.float64).reshape(-1)] for k, v in state.items()}
        )


class VecEnv(_GymVectorEnv):
    """``num_envs`` copies of a task under frame drops, stepped together on native threads
    (the GIL released), as a ``gymnasium.vector.VectorEnv`` with next-step autoreset.

    Arrays in and out: ``step(actions [N, act_dim])`` returns observations [N, obs_dim]
    (float64; zeros where dropped), delivered rewards [N], terminations [N], truncations [N] and
    ``infos`` with arrays ``dropped``, ``true_reward``, ``true_return`` and ``autoreset`` (each
    with Gymnasium's ``_key`` mask). The step after an env's episode ends resets it and returns
    its reset observation, reward 0 and no flags (``AutoresetMode.NEXT_STEP``). ``reset(seed=s)``
    seeds env i with ``s + i``, as Gymnasium's vector envs do.

    Args: as :class:`D3DEnv`, plus ``num_envs`` and ``threads`` (default: every core).
    """

    metadata = {"autoreset_mode": AutoresetMode.NEXT_STEP, "render_modes": []}

    def __init__(
        self,
        env_id: str,
        num_envs: int,
        drop_rate: float = 0.0,
        burst_length: float | None = None,
        mask: Sequence[bool] | None = None,
        drop_seed: int = 0,
        use_contact_forces: bool | None = None,
        threads: int | None = None,
    ) -> None:
        _check_assets(env_id)
        self._env = _d3d.VecEnv(
            env_id,
            int(num_envs),
            drop_rate=float(drop_rate),
            burst_length=None if burst_length is None else float(burst_length),
            mask=None if mask is None else [bool(m) for m in mask],
            drop_seed=int(drop_seed),
            use_contact_forces=use_contact_forces,
            threads=threads,
        )
        self.num_envs = int(num_envs)
        low, high = self._env.action_bounds
        self.single_observation_space = spaces.Box(
            -np.inf, np.inf, shape=(self._env.obs_dim,), dtype=np.float64
        )
        self.single_action_space = spaces.Box(
            np.asarray(low, np.float32), np.asarray(high, np.float32), dtype=np.float32
        )
        self.observation_space = gymnasium.vector.utils.batch_space(
            self.single_observation_space, self.num_envs
        )
        self.action_space = gymnasium.vector.utils.batch_space(
            self.single_action_space, self.num_envs
        )
        self.env_id = env_id
        self._seeded = False

    @property
    def max_episode_steps(self) -> int:
        return self._env.max_episode_steps

    def reset(
        self,
        *,
        seed: int | Sequence[int | None] | None = None,
        options: dict[str, Any] | None = None,
    ) -> tuple[np.ndarray, dict[str, Any]]:
        if isinstance(seed, (int, np.integer)):
            self._np_random, _ = gymnasium.utils.seeding.np_random(int(seed))
            seeds: list[int | None] = [int(seed) + i for i in range(self.num_envs)]
        elif seed is None:
            if not self._seeded:
                rng = self.np_random
                seeds = [_seed_from(rng) for _ in range(self.num_envs)]
            else:
                seeds = [None] * self.num_envs
        else:
            seeds = [None if s is None else int(s) for s in seed]
            if len(seeds) != self.num_envs:
                raise ValueError(f"seed: {len(seeds)} seeds for {self.num_envs} envs")
        if any(s is not None and s < 0 for s in seeds):
            raise ValueError("seed: must be at least 0")
        self._seeded = True
        return self._env.reset(seeds), {}

    def step(
        self, actions: Any
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        actions = np.ascontiguousarray(actions, dtype=np.float32).reshape(
            self.num_envs, -1
        )
        obs, rewards, terminated, truncated, info = self._env.step(actions)
        for key in list(info):
            info["_" + key] = np.ones(self.num_envs, dtype=bool)
        return obs, rewards, terminated, truncated, info

    def close_extras(self, **kwargs: Any) -> None:
        self._env = None


def register_envs() -> None:
    """Registers every task as ``d3d/<ID>`` with Gymnasium (done on ``import d3d``)."""
    for env_id in _d3d.env_ids():
        name = PREFIX + env_id
        if name in gymnasium.registry:
            continue
        gymnasium.register(
            id=name,
            entry_point="d3d.envs:D3DEnv",
            kwargs={"env_id": env_id},
            vector_entry_point="d3d.envs:VecEnv",
        )
