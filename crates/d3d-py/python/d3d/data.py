"""Offline datasets as D4RL's dict of numpy arrays."""

from __future__ import annotations

import os
from typing import Any, Sequence

import numpy as np

from ._native import _d3d

__all__ = ["collect", "load_dataset", "qlearning_dataset"]


def load_dataset(path: str | os.PathLike[str]) -> dict[str, Any]:
    """Reads a dataset as ``env.get_dataset()`` of D4RL returns it.

    ``path`` is a D4RL HDF5 file, a Minari dataset (its folder or its ``main_data.hdf5``) or one of
    d3d's own. The keys are D4RL's: ``observations`` [N, obs_dim] float32, ``actions`` [N,
    act_dim] float32, ``rewards`` [N] float32, ``terminals`` and ``timeouts`` [N] bool,
    ``next_observations`` where the file has them, every ``infos/...`` array in its own dtype,
    and the ``metadata/...`` scalars. Raises FileNotFoundError for a missing path, OSError for a
    file that is not readable HDF5 and ValueError for one whose contents are wrong, each with
    one line naming the file and the problem.
    """
    data, _format = _d3d.load_dataset(os.fspath(path))
    return data


def collect(
    env: str,
    out: str | os.PathLike[str],
    *,
    policy: str = "expert",
    mix: Sequence[str] | None = None,
    transitions: int = 1_000_000,
    seed: int = 0,
    noise: float = 0.0,
    envs: int = 16,
    use_contact_forces: bool | None = None,
    threads: int | None = None,
    progress: bool = True,
) -> dict[str, Any]:
    """Makes a D4RL-layout dataset by rolling a policy out, as ``d3d collect`` does.

    ``policy`` is ``expert`` / ``medium`` (the shipped TD3 policies of ``env``), ``random``,
    ``dapg`` / ``dapg-sample`` (an Adroit task's DAPG expert) or a policy file; ``mix`` lists
    several whose datasets are concatenated (``["medium", "expert"]`` makes medium-expert; a
    part ``"dataset:PATH"`` repeats an existing dataset's transitions), each contributing
    ``transitions``. ``noise``: Gaussian action noise σ as a fraction of the action half-range.
    ``envs`` are stepped together on every core (``RAYON_NUM_THREADS`` limits them); ``threads``
    sets libtorch's threads for the policy (the arrays depend on neither). Ctrl-C stops it and
    writes nothing. The file is written atomically; the statistics are returned. The arrays
    equal the CLI's for the same arguments when ``MKL_CBWR=COMPATIBLE`` is set (see
    :func:`d3d.evaluate`).
    """
    return _d3d.collect(
        env,
        os.fspath(out),
        policy=policy,
        mix=None if mix is None else list(mix),
        transitions=int(transitions),
        seed=int(seed),
        noise=float(noise),
        envs=int(envs),
        use_contact_forces=use_contact_forces,
        threads=threads,
        progress=progress,
    )


def qlearning_dataset(
    dataset: dict[str, Any] | str | os.PathLike[str], terminate_on_end: bool = False
) -> dict[str, np.ndarray]:
    """Transitions (s, a, s', r, done) as ``d4rl.qlearning_dataset`` builds them.

    ``dataset`` is a dict from :func:`load_dataset` or a path. As D4RL does: s' of row i is row
    i + 1's observation, the last row is left out, and so is every row that ends an episode by
    a timeout (its s' is the next episode's start) unless ``terminate_on_end``.
    """
    if not isinstance(dataset, dict):
        dataset = load_dataset(dataset)
    obs = dataset["observations"]
    n = len(obs)
    if n < 2:
        raise ValueError(f"dataset: {n} rows; transitions need at least 2")
    keep = np.ones(n - 1, dtype=bool)
    if not terminate_on_end:
        keep &= ~np.asarray(dataset["timeouts"][: n - 1], dtype=bool)
    return {
        "observations": obs[:-1][keep],
        "actions": dataset["actions"][:-1][keep],
        "next_observations": obs[1:][keep],
        "rewards": dataset["rewards"][:-1][keep],
        "terminals": dataset["terminals"][:-1][keep],
    }
