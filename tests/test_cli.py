import pytest

from flip_rl import cli


def test_overrides_before_or_after_options(monkeypatch):
    seen = {}

    def fake(args):
        seen["overrides"] = list(args.overrides)
        seen["store"] = args.store
        return 0

    monkeypatch.setattr(cli, "_resolve", lambda spec: fake)
    assert cli.main(["train", "value", "--store", "S", "value.train.steps=3", "seed=1"]) == 0
    assert seen == {"overrides": ["value.train.steps=3", "seed=1"], "store": "S"}
    assert cli.main(["train", "value", "seed=2", "--store", "T"]) == 0
    assert seen == {"overrides": ["seed=2"], "store": "T"}


def test_unknown_flag_is_an_argparse_error(capsys):
    with pytest.raises(SystemExit):
        cli.main(["train", "value", "--store", "S", "--bogus"])
    assert "unrecognized arguments: --bogus" in capsys.readouterr().err


def test_bad_input_is_one_line_without_traceback(tmp_path, capsys):
    code = cli.main(["train", "value", "--store", str(tmp_path / "missing")])
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1 and "no such clip store" in err


def test_eval_shorthands_become_config(monkeypatch, tmp_path):
    from flip_rl.trainers import dispatch

    seen = {}

    class FakeModule:
        @staticmethod
        def evaluate(cfg, store, ckpt, out_dir=None):
            seen.update(tasks=cfg.env.tasks, episodes=cfg.eval.episodes_per_task, suite=cfg.env.suite)
            return {}

    monkeypatch.setattr(dispatch.importlib, "import_module", lambda name: FakeModule)
    args = cli.build_parser().parse_args(
        [
            "eval",
            "policy",
            "--ckpt",
            str(tmp_path),
            "--tasks",
            "0",
            "5",
            "--episodes",
            "3",
            "--suite",
            "libero_90",
        ]
    )
    assert dispatch.cli_eval(args) == 0
    assert seen == {"tasks": [0, 5], "episodes": 3, "suite": "libero_90"}
