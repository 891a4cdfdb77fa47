"""`d3d.load_dataset` against h5py on a D4RL-layout file h5py wrote, its errors, and
`d3d.qlearning_dataset` against D4RL's loop."""

from __future__ import annotations

import h5py
import numpy as np
import pytest

import d3d
from conftest import cli


def write_d4rl(path, n=57, seed=0):
    rng = np.random.default_rng(seed)
    timeouts = np.zeros(n, bool)
    terminals = np.zeros(n, bool)
    terminals[20] = True
    timeouts[40] = True
    timeouts[-1] = True
    with h5py.File(path, "w") as f:
        f["observations"] = rng.normal(size=(n, 5)).astype(np.float32)
        f["actions"] = rng.uniform(-1, 1, size=(n, 2)).astype(np.float32)
        f["rewards"] = rng.normal(size=n).astype(np.float32)
        f["terminals"] = terminals
        f["timeouts"] = timeouts
        f["infos/qpos"] = rng.normal(size=(n, 4))
        f["infos/goal/xy"] = rng.normal(size=(n, 2)).astype(np.float32)
        f["infos/step"] = np.arange(n, dtype=np.int64)
        f["metadata/algorithm"] = "SAC"
        f["metadata/seed"] = np.int64(7)
    return path


def test_load_dataset_gives_the_arrays_h5py_reads(tmp_path):
    path = write_d4rl(tmp_path / "d.hdf5")
    data = d3d.load_dataset(path)
    with h5py.File(path) as f:
        for key in ["observations", "actions", "rewards", "terminals", "timeouts",
                    "infos/qpos", "infos/goal/xy", "infos/step"]:
            ref = f[key][()]
            assert data[key].dtype == ref.dtype, key
            assert data[key].shape == ref.shape, key
            assert np.array_equal(data[key], ref), key
    assert data["metadata/algorithm"] == "SAC"
    assert data["metadata/seed"] == 7


def test_qlearning_dataset_matches_d4rls_loop(tmp_path):
    data = d3d.load_dataset(write_d4rl(tmp_path / "d.hdf5"))
    q = d3d.qlearning_dataset(data)
    # d4rl.qlearning_dataset: rows 0..N-2, s' = row i+1, timeouts skipped
    keep = [i for i in range(len(data["rewards"]) - 1) if not data["timeouts"][i]]
    assert np.array_equal(q["observations"], data["observations"][keep])
    assert np.array_equal(q["next_observations"], data["observations"][[i + 1 for i in keep]])
    assert np.array_equal(q["actions"], data["actions"][keep])
    assert np.array_equal(q["rewards"], data["rewards"][keep])
    assert np.array_equal(q["terminals"], data["terminals"][keep])
    assert len(d3d.qlearning_dataset(data, terminate_on_end=True)["rewards"]) == 56


def test_a_collected_dataset_loads(hopper_data):
    data = d3d.load_dataset(hopper_data)
    assert data["observations"].shape == (1500, 11)
    assert data["actions"].dtype == np.float32
    ends = data["terminals"] | data["timeouts"]
    assert ends.any()


def test_bad_files_raise_the_right_exceptions(tmp_path):
    with pytest.raises(FileNotFoundError, match="no such file"):
        d3d.load_dataset(tmp_path / "missing.hdf5")
    text = tmp_path / "notes.hdf5"
    text.write_text("not hdf5")
    with pytest.raises(OSError, match="not a readable HDF5 file"):
        d3d.load_dataset(text)
    broken = tmp_path / "broken.hdf5"
    with h5py.File(broken, "w") as f:
        f["observations"] = np.zeros((3, 2), np.float32)
    with pytest.raises(ValueError, match="missing"):
        d3d.load_dataset(broken)


def test_collect_writes_the_clis_arrays(tmp_path):
    args = dict(transitions=700, seed=1, noise=0.1, envs=4)
    ours = tmp_path / "py.hdf5"
    stats = d3d.collect("Hopper-v4", ours, mix=["medium", "expert"], threads=1, progress=False,
                        **args)
    theirs = tmp_path / "cli.hdf5"
    cli("collect", "--env", "Hopper-v4", "--mix", "medium,expert", "--transitions", "700",
        "--seed", "1", "--noise", "0.1", "--envs", "4", "--threads", "1", "--out", str(theirs))
    a, b = d3d.load_dataset(ours), d3d.load_dataset(theirs)
    assert sorted(a) == sorted(b)
    for key in a:
        if isinstance(a[key], np.ndarray):
            assert np.array_equal(a[key], b[key]), key
        else:
            assert a[key] == b[key], key
    assert stats["transitions"] == 1400 and stats["episodes"] >= 2
    with pytest.raises(ValueError, match="is a folder, not a file path"):
        d3d.collect("Hopper-v4", tmp_path, transitions=10, progress=False)
    with pytest.raises(ValueError, match="--policy nobody.safetensors"):
        d3d.collect("Hopper-v4", tmp_path / "x.hdf5", policy="nobody.safetensors",
                    transitions=10, progress=False)
    assert not (tmp_path / "x.hdf5").exists()
