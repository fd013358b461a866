"""collect.backend=ray: TorchRL's RayCollector runs the LIBERO expert envs as Ray actors."""

from __future__ import annotations

import importlib.util
import sys

import h5py
import pytest

from flip_rl.config import CollectConfig, EnvConfig
from flip_rl.data.hdf5 import validate_libero_hdf5
from flip_rl.errors import InputError
from flip_rl.rollouts.demos import collect_task
from flip_rl.rollouts.ray_backend import ray_init_config

TASK = "LIVING_ROOM_SCENE2_put_both_the_alphabet_soup_and_the_tomato_sauce_in_the_basket"
HAS_RAY = importlib.util.find_spec("ray") is not None


def test_ray_backend_without_ray_is_a_clear_error(tmp_path, monkeypatch):
    import torchrl.collectors.distributed  # noqa: F401 - torchrl notes whether Ray exists once, at import

    monkeypatch.setitem(sys.modules, "ray", None)  # `import ray` now raises ImportError
    with pytest.raises(InputError, match=r"collect.backend=ray needs Ray.*pip install 'flip_rl\[ray\]'"):
        collect_task("libero_10", 0, 1, tmp_path, collect_cfg=CollectConfig(backend="ray"), progress=False)
    assert not list(tmp_path.iterdir())  # nothing was started or written


def test_unknown_backend_is_rejected(tmp_path):
    with pytest.raises(InputError, match=r"collect.backend must be one of \('mp', 'ray'\), got 'dask'"):
        collect_task("libero_10", 0, 1, tmp_path, collect_cfg=CollectConfig(backend="dask"), progress=False)


def test_local_ray_gets_a_logical_cpu_per_worker(monkeypatch):
    monkeypatch.delenv("RAY_ADDRESS", raising=False)
    assert ray_init_config(64)["num_cpus"] == 64
    monkeypatch.setenv("RAY_ADDRESS", "10.0.0.1:6379")
    assert "num_cpus" not in ray_init_config(64)  # a cluster has its own resources


@pytest.mark.slow
@pytest.mark.skipif(not HAS_RAY, reason="ray is not installed (pip install 'flip_rl[ray]')")
def test_ray_collector_collects_short_expert_episodes(tmp_path, one_thread):
    """Two Ray actors run the task-0 expert for 10 steps from init states 0 and 1 (step-limit failures:
    whole episodes, re-rendered and written to failures/ by this process)."""
    cfg = CollectConfig(max_steps=10, steps_after_finished=2, frames_per_batch=10, backend="ray")
    summary = collect_task(
        "libero_10",
        0,
        1,
        tmp_path,
        image_size=16,
        collect_cfg=cfg,
        env_cfg=EnvConfig(settle_steps=2),
        env_kwargs={"hard_reset": False},
        progress=False,
        workers=2,
    )
    assert summary["collector"] == "RayCollector"
    assert (summary["attempts"], summary["added"], summary["failures"]) == (2, 0, 2)
    fails = tmp_path / "failures" / f"{TASK}_failures.hdf5"
    s = validate_libero_hdf5(fails)
    assert s.num_samples == [10, 10] and s.image_size == 16
    with h5py.File(fails, "r") as f:
        ids = sorted(int(f["data"][d].attrs["init_state_id"]) for d in s.demos)
        assert ids == [0, 1]
        assert {f["data"][d].attrs["failure"] for d in s.demos} == {"step limit"}


def test_cli_collect_takes_collect_overrides(tmp_path, capsys):
    from flip_rl.cli import main

    assert main(["collect", "--task", "0", "--out", str(tmp_path), "collect.backend=dask"]) == 2
    assert "collect.backend must be one of" in capsys.readouterr().err
