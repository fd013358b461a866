"""Closed-loop evaluation resumes episode by episode from out_dir/episodes.jsonl (fake env and agent)."""

import json
import subprocess
import sys

import pytest
import torch
from agents.agent_fakes import CountingEnv, _agent
from torchrl.data import Unbounded
from torchrl.envs import InitTracker, TransformedEnv

from flip_rl.config import FlipConfig
from flip_rl.errors import BusyError, InputError
from flip_rl.evaluation.closed_loop import (
    EPISODES_FILE,
    evaluate_closed_loop,
    read_episode_log,
)

torch.set_num_threads(1)

# another process evaluating into the same out_dir: it holds the lock until killed
HOLD_LOCK = (
    "import fcntl, os, sys, time; fd = os.open(sys.argv[1], os.O_RDWR | os.O_CREAT); "
    "fcntl.flock(fd, fcntl.LOCK_EX); print('locked', flush=True); time.sleep(120)"
)


class SimulatorDied(RuntimeError):
    pass


class InitStateEnv(CountingEnv):
    """A CountingEnv that starts its episodes at ``init_ids`` in turn (stamped as ``group_id``); even init
    states succeed at step 5, odd ones run to the 12-step limit; ``crash`` = (episode k, step) raises."""

    def __init__(
        self, task_id: int, init_ids: list[int], started: list, crash: tuple[int, int] | None = None
    ):
        super().__init__(length=12)
        self.observation_spec["group_id"] = Unbounded(shape=(1,), dtype=torch.int64)
        self.task_id, self.init_ids, self.started, self.crash = task_id, list(init_ids), started, crash
        self.episode, self.init = -1, -1

    def _obs(self):
        out = super()._obs()
        out["group_id"] = torch.tensor([self.init])
        return out

    def _reset(self, td=None, **kwargs):
        self.episode += 1
        self.init = self.init_ids[self.episode % len(self.init_ids)]
        self.success_at = 5 if self.init % 2 == 0 else None
        return super()._reset(td, **kwargs)

    def _step(self, td):
        if self.t == 0:
            self.started.append((self.task_id, self.init))
        if self.crash is not None and (self.episode, self.t) == self.crash:
            raise SimulatorDied(f"simulator died in episode {self.episode}")
        return super()._step(td)


def _factory(started: list, crash: dict | None = None):
    def make_env(task_id: int, init_ids: list[int]):
        return TransformedEnv(
            InitStateEnv(task_id, init_ids, started, (crash or {}).get(task_id)), InitTracker()
        )

    return make_env


def _cfg(offset: int = 40, video: bool = False) -> FlipConfig:
    cfg = FlipConfig()
    cfg.eval.init_state_offset = offset
    cfg.eval.video = video
    cfg.policy.acting_threads = 0
    return cfg


def _eval(cfg, agent, out, started, crash=None, **kw):
    return evaluate_closed_loop(
        cfg,
        "no-checkpoint",
        suite="fake",
        tasks=[0, 1],
        episodes=5,
        out_dir=out,
        agent=agent,
        make_env=_factory(started, crash),
        num_init_states=lambda task_id: 50,
        **kw,
    )


def _keys(result):
    return {task: [r["init_state"] for r in rs] for task, rs in result["per_episode"].items()}


def test_interrupted_eval_reruns_only_the_missing_episodes(tmp_path):
    agent, _ = _agent()
    out = tmp_path / "eval"
    started: list = []
    with pytest.raises(SimulatorDied):  # task 1 dies in its third episode (init state 42), at step 3
        _eval(_cfg(), agent, out, started, crash={1: (2, 3)})
    header, done = read_episode_log(out / EPISODES_FILE)
    assert header["setting"]["init_state_offset"] == 40 and header["setting"]["tasks"] == [0, 1]
    assert [(r["task"], r["init_state"]) for r in done] == [("fake/0", i) for i in range(40, 45)] + [
        ("fake/1", 40),
        ("fake/1", 41),
    ]
    assert not (out / "closed_loop.json").exists()

    started.clear()
    result = _eval(_cfg(), agent, out, started)
    assert started == [(1, 42), (1, 43), (1, 44)]  # only the episodes the first run did not finish
    assert _keys(result) == {"fake/0": [40, 41, 42, 43, 44], "fake/1": [40, 41, 42, 43, 44]}
    assert result["resumed"] == 7 and result["episodes"] == 10
    assert result["successes"] == 6  # init states 40, 42, 44 of each task
    assert all(
        r["length"] == (5 if r["init_state"] % 2 == 0 else 12)
        for rs in result["per_episode"].values()
        for r in rs
    )
    _, every = read_episode_log(out / EPISODES_FILE)
    assert sorted((r["task"], r["init_state"]) for r in every) == sorted(
        (t, i) for t in ("fake/0", "fake/1") for i in range(40, 45)
    )  # each episode once in the file
    saved = json.loads((out / "closed_loop.json").read_text())
    assert saved["episodes"] == 10 and saved["resumed"] == 7

    started.clear()
    again = _eval(_cfg(), agent, out, started)  # everything done: nothing runs, the same pooled result
    assert started == [] and again["resumed"] == 10 and _keys(again) == _keys(result)


def test_a_record_cut_short_by_a_kill_is_dropped_and_rerun(tmp_path):
    agent, _ = _agent()
    out = tmp_path / "eval"
    started: list = []
    with pytest.raises(SimulatorDied):
        _eval(_cfg(), agent, out, started, crash={0: (1, 0)})  # after one episode of task 0
    with open(out / EPISODES_FILE, "ab") as f:
        f.write(b'{"task": "fake/0", "init_state": 41, "succ')  # an append a kill cut short
    started.clear()
    result = _eval(_cfg(), agent, out, started)
    assert started[:4] == [(0, 41), (0, 42), (0, 43), (0, 44)] and len(started) == 9
    assert _keys(result)["fake/0"] == [40, 41, 42, 43, 44]
    lines = (out / EPISODES_FILE).read_text().splitlines()
    assert len(lines) == 11 and all(json.loads(line) for line in lines)  # header + 10 whole lines


def test_more_episodes_later_continue_the_same_file(tmp_path):
    agent, _ = _agent()
    out, started = tmp_path / "eval", []
    evaluate_closed_loop(
        _cfg(video=True),
        "no-checkpoint",
        suite="fake",
        tasks=[0],
        episodes=2,
        out_dir=out,
        agent=agent,
        make_env=_factory(started),
        num_init_states=lambda task_id: 50,
    )
    assert len(started) == 2
    # the same setting with more episodes: tasks are part of the setting, the episode count is not
    result = evaluate_closed_loop(
        _cfg(video=True),
        "no-checkpoint",
        suite="fake",
        tasks=[0],
        episodes=4,
        out_dir=out,
        agent=agent,
        make_env=_factory(started),
        num_init_states=lambda task_id: 50,
    )
    assert started == [(0, 40), (0, 41), (0, 42), (0, 43)]
    assert _keys(result) == {"fake/0": [40, 41, 42, 43]} and result["resumed"] == 2
    videos = [r["video"] for r in result["per_episode"]["fake/0"]]
    assert videos[0].endswith("task0_init40_ok.mp4") and videos[1].endswith("task0_init41_fail.mp4")
    assert all((out / "videos" / v.split("/")[-1]).exists() for v in videos)


def test_a_file_of_another_setting_is_refused_or_replaced(tmp_path):
    agent, _ = _agent()
    out, started = tmp_path / "eval", []
    _eval(_cfg(), agent, out, started)
    with pytest.raises(InputError, match="init_state_offset: the file has 40, now 41") as e:
        _eval(_cfg(offset=41), agent, out, started)
    assert "\n" not in str(e.value) and "another out_dir" in str(e.value)
    other, _ = _agent()  # other weights: another policy checkpoint
    with pytest.raises(InputError, match="policy_weights_crc32"):
        _eval(_cfg(), other, out, started)
    cfg = _cfg()
    cfg.eval.max_episode_steps = 300
    with pytest.raises(InputError, match="max_episode_steps: the file has 400, now 300"):
        _eval(cfg, agent, out, started)
    agent.policy.cfg.inference_steps = 5
    with pytest.raises(InputError, match="inference_steps"):
        _eval(_cfg(), agent, out, started)
    started.clear()
    result = _eval(_cfg(), agent, out, started, restart=True)  # asked: the old file moves aside
    assert len(started) == 10 and result["resumed"] == 0
    assert len(list(out.glob(f"{EPISODES_FILE}.replaced-*"))) == 1
    header, _ = read_episode_log(out / EPISODES_FILE)
    assert header["setting"]["inference_steps"] == 5


def test_a_second_eval_of_the_same_out_dir_is_refused(tmp_path):
    agent, _ = _agent()
    out = tmp_path / "eval"
    out.mkdir()
    holder = subprocess.Popen(
        [sys.executable, "-c", HOLD_LOCK, str(out / f".{EPISODES_FILE}.lock")],
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert holder.stdout.readline().strip() == "locked"
        with pytest.raises(BusyError, match="held by"):
            _eval(_cfg(), agent, out, [])
    finally:
        holder.kill()
        holder.wait()


def test_more_episodes_than_init_states_is_refused_before_any_work(tmp_path):
    started: list = []
    with pytest.raises(
        InputError,
        match=r"11 episodes per task from init state 40 need init states 40-50, "
        r"but fake/0 has 50 \(0-49\): ask for at most 10",
    ):
        evaluate_closed_loop(
            _cfg(),
            "no-checkpoint",
            suite="fake",
            tasks=[0],
            episodes=11,
            out_dir=tmp_path / "eval",
            make_env=_factory(started),
            num_init_states=lambda task_id: 50,
        )
    assert started == [] and not (tmp_path / "eval").exists()


def test_libero_init_state_count_is_checked():
    pytest.importorskip("libero")
    with pytest.raises(InputError, match="libero_10/5 has 50"):
        evaluate_closed_loop(_cfg(offset=45), "no-checkpoint", suite="libero_10", tasks=[5], episodes=6)
