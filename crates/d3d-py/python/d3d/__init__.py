"""d3d: decision-making under random frame drops, from Python.

The package is built from d3d's Rust crates: the tasks (Gymnasium-exact MuJoCo locomotion and
Adroit) behind the RDMDP frame-drop protocol, D4RL-layout datasets, the trained agents of every
algorithm in d3d's registry, and the evaluator the CLI runs.

>>> import gymnasium, d3d
>>> env = gymnasium.make("d3d/Hopper-v4", drop_rate=0.4)
>>> report = d3d.evaluate(my_policy, "Hopper-v4", drop_rates=[0, 0.4, 0.8], episodes=10)
>>> d3d.train("d3d", "Hopper-v4", "data/hopper-v4-expert.hdf5", "runs/d3d-hopper")
>>> d3d.train_online("rlrd", "Hopper-v4", "runs/rlrd-hopper", preset="cpu", drop_rate=0.4)

Import it with torch installed (``torch==2.13.*``): the extension runs on torch's own libtorch.
"""

from . import _native
from ._native import _d3d
from .agents import Agent, evaluate, load_agent
from .data import collect, load_dataset, qlearning_dataset
from .envs import D3DEnv, VecEnv, env_ids, register_envs
from .training import train, train_online

__version__ = _d3d.__version__

normalized_score = _d3d.normalized_score
set_threads = _d3d.set_threads

register_envs()

__all__ = [
    "Agent",
    "D3DEnv",
    "VecEnv",
    "collect",
    "env_ids",
    "evaluate",
    "load_agent",
    "load_dataset",
    "normalized_score",
    "qlearning_dataset",
    "register_envs",
    "set_threads",
    "train",
    "train_online",
]
