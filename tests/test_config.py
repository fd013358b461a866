import pytest

from flip_rl.config import PRESETS, ConfigError, load_config


def test_presets_and_overrides():
    tiny = load_config()
    assert tiny.preset == "tiny"
    paper = load_config("paper")
    assert paper.env.image_size == 128 and paper.annotate.grid == 23 and paper.annotate.horizon == 16
    assert paper.data.history == 16
    assert paper.collect.placements == "random" and paper.policy.labelled_episodes_per_task == 10
    assert tiny.policy.labelled_episodes_per_task == 0 and not tiny.eval.allow_train_states
    cfg = load_config("tiny", ["env.tasks=[0,5]", "action.train.steps=7"])
    assert cfg.env.tasks == [0, 5] and cfg.action.train.steps == 7
    assert set(PRESETS) >= {"tiny", "paper", "cpu_hour"}
    hour = load_config("cpu_hour")
    assert hour.policy.train.steps > tiny.policy.train.steps and hour.policy.train.lr == tiny.policy.train.lr
    assert hour.env.image_size == tiny.env.image_size  # same data shapes as tiny: only more data and steps


@pytest.mark.parametrize(
    "preset, overrides, match",
    [
        ("huge", [], "unknown preset 'huge'"),
        ("tiny", ["env.nope=1"], "unknown config key: 'env.nope'"),
        ("tiny", ["env.image_size=big"], "bad value for 'env.image_size'"),
        ("tiny", ["env.image_size"], "not of the form key=value"),
    ],
)
def test_bad_config_is_one_clear_error(preset, overrides, match):
    with pytest.raises(ConfigError, match=match):
        load_config(preset, overrides)
