"""Train/eval separation: no preset evaluates on the fixed init states its demos may come from, a config that
would is refused in one line naming both ranges, and a policy checkpoint's recorded training init states
refuse a closed loop there."""

from __future__ import annotations

import json

import pytest

from flip_rl.checkpoint import TRAIN_INIT_STATES
from flip_rl.config import PRESETS, load_config
from flip_rl.errors import InputError
from flip_rl.evaluation.closed_loop import evaluate_closed_loop
from flip_rl.evaluation.train_states import (
    check_policy_train_states,
    check_train_eval_states,
    collect_init_states,
    eval_init_states,
)


@pytest.mark.parametrize("preset", sorted(PRESETS))
def test_every_preset_evaluates_apart_from_its_demos(preset):
    cfg = load_config(preset)
    check_train_eval_states(cfg)
    assert not set(collect_init_states(cfg)) & set(eval_init_states(cfg))


def test_the_ranges_of_the_presets():
    tiny = load_config("tiny")
    assert collect_init_states(tiny) == range(0, 6) and eval_init_states(tiny) == range(40, 41)
    assert collect_init_states(load_config("cpu_hour")) == range(0, 32)
    paper = load_config("paper")
    assert paper.collect.placements == "random" and collect_init_states(paper) == range(0)
    assert eval_init_states(paper) == range(0, 50)
    # capped at the task's 50 fixed init states
    assert collect_init_states(load_config("paper", ["collect.placements=fixed"])) == range(0, 50)


def test_evaluating_on_the_demos_init_states_is_one_clear_line():
    cfg = load_config("tiny", ["eval.init_state_offset=4", "eval.episodes_per_task=3"])
    with pytest.raises(InputError) as e:
        check_train_eval_states(cfg)
    msg = str(e.value)
    assert len(msg.splitlines()) == 1
    assert "fixed init states 0-5" in msg and "evaluation starts from 4-6" in msg
    assert "collect.placements=random" in msg and "eval.init_state_offset>=6" in msg
    with pytest.raises(InputError, match="fixed init states 0-49 .* starts from 0-49"):
        check_train_eval_states(load_config("paper", ["collect.placements=fixed"]))


def test_what_lets_an_eval_start_where_demos_may():
    overlap = ["eval.init_state_offset=0"]
    for extra in ("collect.placements=random", "eval.init_state_offset=6", "eval.allow_train_states=true"):
        check_train_eval_states(load_config("tiny", [*overlap, extra]))
    check_train_eval_states(load_config("tiny", [*overlap, "data.hdf5=/official/libero_10"]))  # not collected


def _checkpoint(tmp_path, states):
    ckpt = tmp_path / "policy" / "ckpt" / "step_2"
    ckpt.mkdir(parents=True)
    (ckpt.parent / "latest").write_text("step_2")
    config = {"tasks": sorted(states)} | ({TRAIN_INIT_STATES: states} if states else {})
    (ckpt / "meta.json").write_text(json.dumps({"step": 2, "config": config}))
    return tmp_path / "policy"


def test_a_checkpoints_training_init_states_refuse_an_eval_there(tmp_path):
    policy = _checkpoint(tmp_path, {"libero_10/5": [3, 7, 1000000]})
    cfg = load_config("tiny", ["eval.init_state_offset=0", "collect.placements=random"])
    with pytest.raises(InputError) as e:
        check_policy_train_states(cfg, policy, "libero_10", [5], episodes=10)
    msg = str(e.value)
    assert len(msg.splitlines()) == 1
    assert "libero_10/5" in msg and "init states 3-7" in msg and "evaluation's 0-9" in msg
    # the same through the closed loop, before any agent is built
    with pytest.raises(InputError, match="libero_10/5 that start from init states 3-7"):
        evaluate_closed_loop(
            cfg, policy, suite="libero_10", tasks=[5], episodes=10, num_init_states=lambda t: 50
        )
    check_policy_train_states(cfg, policy, "libero_10", [5], episodes=3)  # 0-2: none of them
    check_policy_train_states(load_config("tiny", ["eval.init_state_offset=8"]), policy, "libero_10", [5], 10)
    allow = load_config("tiny", ["eval.init_state_offset=0", "eval.allow_train_states=true"])
    check_policy_train_states(allow, policy, "libero_10", [5], episodes=10)
    # explicit init states per task are what is checked, not the offset's range
    with pytest.raises(InputError, match="init states 1000000"):
        check_policy_train_states(cfg, policy, "libero_10", [5], 2, init_state_ids={5: [20, 1000000]})
    check_policy_train_states(cfg, policy, "libero_10", [5], 2, init_state_ids={5: [20, 1000001]})


def test_a_checkpoint_without_the_record_is_not_checked(tmp_path):
    cfg = load_config("tiny", ["eval.init_state_offset=0"])
    check_policy_train_states(cfg, _checkpoint(tmp_path, {}), "libero_10", [5], episodes=10)
    check_policy_train_states(cfg, tmp_path / "no-checkpoint", "libero_10", [5], episodes=10)
