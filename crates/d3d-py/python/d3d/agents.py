"""The registry's agents and the evaluator under frame drops, from Python."""

from __future__ import annotations

import json as _json
import os
from typing import Any, Callable, Sequence

import numpy as np

from ._native import _d3d

__all__ = ["Agent", "load_agent", "evaluate"]

Agent = _d3d.Agent

DROP_RATES = (0.0, 0.2, 0.4, 0.6, 0.8)


def load_agent(
    source: str | os.PathLike[str],
    env: str | None = None,
    *,
    estimation: str | None = None,
    seed: int = 0,
    device: str = "cpu",
    target_return: float | None = None,
    sampler: str | None = None,
    warm_start: str | None = None,
    history: int | None = None,
) -> Agent:
    """An agent to run, batched: ``agent.reset(n)``, then ``agent.act(obs, dropped, rewards)``.

    ``source`` is a run folder of any registered algorithm (``d3d train``: D3D, DT, DeFog, BC,
    CQL; ``d3d train-online``: TD3, RLRD), or as the CLI's ``--policy``: ``expert`` / ``medium``
    (the shipped TD3 policies of ``env``), ``dapg`` / ``dapg-sample`` (an Adroit task's DAPG
    expert), ``random``, or a policy file. ``env`` is the task (a run's own by default).
    ``estimation`` is D3D's way of filling dropped frames (``iterative``, ``direct`` or ``hold``;
    every other agent holds the last received observation, RLRD counts a dropped frame as one
    more step of observation delay); ``seed`` seeds its sampler. D3D also takes the
    CLI's ``target_return``, ``sampler`` (``ddim:STEPS``), ``warm_start`` (``K0:STEPS`` or
    ``off``) and ``history`` (inpaint at most that many states, 1..=C).
    """
    return _d3d.load_agent(
        os.fspath(source),
        env,
        estimation=estimation,
        seed=int(seed),
        device=device,
        target_return=target_return,
        sampler=sampler,
        warm_start=warm_start,
        history=history,
    )


def evaluate(
    agent: Agent | Callable[[np.ndarray, np.ndarray], Any],
    env: str | None = None,
    *,
    drop_rates: Sequence[float] = DROP_RATES,
    episodes: int = 10,
    seed: int = 0,
    estimation: Sequence[str] | None = None,
    burst_length: float | None = None,
    hold_last: bool = False,
    label: str | None = None,
    dataset: str | None = None,
    json: str | os.PathLike[str] | None = None,
    threads: int | None = None,
    progress: bool = True,
) -> dict[str, Any]:
    """Evaluates under frame drops exactly as ``d3d eval`` does; returns its report as a dict.

    ``agent`` is a :func:`load_agent` agent or a callable ``(observations [n, obs_dim] float64,
    dropped [n] bool) -> actions [n, act_dim]``, called once per step for all ``n`` episodes of a
    setting (batched). A dropped row is zeros (eq. 1), or with ``hold_last=True`` the last
    received observation (the paper's baselines); the rows of episodes that are over come as
    dropped and their actions are ignored. A callable with a ``reset(n)`` method has it called
    as each batch of episodes starts. Episode i has seed ``seed + i`` and every setting
    (drop rate, estimation) its own derived seed, so the numbers equal the CLI's for the same
    arguments (with ``MKL_CBWR=COMPATIBLE`` set before Python starts, as the CLI sets it).

    ``drop_rates``: μ values; ``burst_length``: Gilbert–Elliott drops of that mean burst
    (default i.i.d.); ``estimation``: D3D's modes to run (default all three); ``label`` and
    ``dataset``: the report's names; ``json``: also write the report there (atomically);
    ``threads``: libtorch's threads for the agent's networks.
    """
    text = _d3d.evaluate(
        agent,
        env,
        drop_rates=[float(r) for r in drop_rates],
        episodes=int(episodes),
        seed=int(seed),
        estimation=None if estimation is None else list(estimation),
        burst_length=None if burst_length is None else float(burst_length),
        hold_last=bool(hold_last),
        label=label,
        dataset=dataset,
        json=None if json is None else os.fspath(json),
        threads=threads,
        progress=progress,
    )
    return _json.loads(text)
