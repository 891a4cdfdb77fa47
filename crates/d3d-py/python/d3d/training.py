"""Training through d3d's algorithm registry: offline as ``d3d train`` runs it, online as
``d3d train-online``."""

from __future__ import annotations

import os
from typing import Any

from ._native import _d3d

__all__ = ["train", "train_online"]


def train(
    algo: str,
    env: str,
    dataset: str | os.PathLike[str],
    out: str | os.PathLike[str],
    *,
    preset: str | None = None,
    config: str | os.PathLike[str] | None = None,
    steps: int | None = None,
    seed: int | None = None,
    resume: bool = False,
    train_drop_rate: float | None = None,
    train_drop_seed: int = 0,
    device: str = "cpu",
    threads: int | None = None,
    progress: bool = True,
) -> dict[str, Any]:
    """Trains ``algo`` offline on ``dataset`` into the run folder ``out``, as ``d3d train``.

    ``algo`` is ``d3d``, ``dt``, ``defog``, ``cql`` or ``bc``; ``dataset`` a D4RL file or a
    Minari dataset folder for task ``env``. The config comes from ``preset`` (``paper``,
    ``cpu`` — the default — or ``tiny``) or a ``config`` file (a run's ``config.toml``
    layout); ``steps`` and ``seed`` override it. ``resume=True`` continues the run in ``out``
    from its last checkpoint and repeats the uninterrupted run. ``train_drop_rate`` trains on
    the dataset masked at that drop rate (the paper's protocol for DT, CQL and BC). The run
    folder is what :func:`d3d.load_agent` and ``d3d eval --run`` read; with ``threads=1``
    (``MKL_CBWR=COMPATIBLE``) its weights equal the CLI's for the same arguments.

    Ctrl-C stops training after the current step with a checkpoint of that step and raises
    KeyboardInterrupt; ``resume=True`` goes on from it. Returns ``out``, ``algo``, ``steps``
    (the steps the model has) and ``summary`` (the CLI's last line). Bad input raises
    ValueError with one line naming the argument or file.
    """
    return _d3d.train(
        algo,
        env,
        os.fspath(dataset),
        os.fspath(out),
        preset=preset,
        config=None if config is None else os.fspath(config),
        steps=steps,
        seed=seed,
        resume=resume,
        train_drop_rate=train_drop_rate,
        train_drop_seed=train_drop_seed,
        device=device,
        threads=threads,
        progress=progress,
    )


def train_online(
    algo: str,
    env: str,
    out: str | os.PathLike[str],
    *,
    steps: int | None = None,
    seed: int = 0,
    resume: bool = False,
    preset: str | None = None,
    config: str | os.PathLike[str] | None = None,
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
    save_replay: str | os.PathLike[str] | None = None,
    device: str = "cpu",
    threads: int | None = None,
    progress: bool = True,
) -> dict[str, Any]:
    """Trains ``algo`` online on task ``env`` into the run folder ``out``, as
    ``d3d train-online ALGO``.

    ``algo`` is ``td3`` (TD3 with the reference's defaults: 1M ``steps``, 25k random
    ``start_steps``) or ``rlrd`` (DC/AC on the delay-augmented state). Every argument left at
    None takes the CLI flag's default. The run evaluates every ``eval_interval`` steps
    (``eval_episodes`` episodes) and saves a policy and its resume state every
    ``checkpoint_interval`` steps; ``resume=True`` continues from the last one.

    RLRD only: ``preset`` (``paper`` — the default, 1M steps — ``cpu`` or ``tiny``) or a
    ``config`` file (``[rlrd]`` / ``[delays]`` tables); ``drop_rate`` trains under frame drops
    (the D3D paper's protocol, observation delays capped at ``max_obs_delay``, 7 when μ > 0);
    ``random_delays=True`` the reference's random delays instead; ``backup`` is
    ``reference`` or ``n-step``. TD3 only: ``save_replay`` writes every transition of the run
    as a D4RL dataset after training (medium-replay's recipe).

    Ctrl-C stops the run after the current step with its resume state saved there, and raises
    KeyboardInterrupt; ``resume=True`` goes on from it (starting the episode in progress
    afresh, as after any checkpoint).
    Returns ``out``, ``algo``, ``steps`` (the last checkpoint's step), ``checkpoints`` (one
    dict per saved policy: ``step``, ``file``, ``eval_return_mean``, ``eval_return_ci95``,
    ``eval_normalized``, ``eval_success_rate``), ``summary`` (the CLI's line) and ``replay``
    (what ``save_replay`` wrote, else None). The run folder is what :func:`d3d.load_agent`
    and ``d3d eval --run`` read. Bad input raises ValueError with one line naming the
    argument or file.
    """
    return _d3d.train_online(
        algo,
        env,
        os.fspath(out),
        steps=steps,
        seed=seed,
        resume=resume,
        preset=preset,
        config=None if config is None else os.fspath(config),
        drop_rate=drop_rate,
        random_delays=random_delays,
        max_obs_delay=max_obs_delay,
        max_act_delay=max_act_delay,
        start_steps=start_steps,
        backup=backup,
        eval_interval=eval_interval,
        eval_episodes=eval_episodes,
        checkpoint_interval=checkpoint_interval,
        use_contact_forces=use_contact_forces,
        save_replay=None if save_replay is None else os.fspath(save_replay),
        device=device,
        threads=threads,
        progress=progress,
    )
