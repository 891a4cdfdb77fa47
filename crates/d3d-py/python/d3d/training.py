"""Offline training through d3d's algorithm registry, as ``d3d train`` runs it."""

from __future__ import annotations

import os
from typing import Any

from ._native import _d3d

__all__ = ["train"]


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
