import argparse

import pytest

from flip_rl.testing.benchmark_args import check_work_dir, resolve_store


def test_resolve_store_takes_a_store_or_a_run_dir_and_names_a_bad_path(tmp_path, capsys):
    p = argparse.ArgumentParser(prog="bench")
    (tmp_path / "run" / "store").mkdir(parents=True)
    (tmp_path / "run" / "store" / "store.json").write_text("{}")
    assert resolve_store(p, str(tmp_path / "run")) == tmp_path / "run" / "store"
    assert resolve_store(p, str(tmp_path / "run" / "store")) == tmp_path / "run" / "store"
    with pytest.raises(SystemExit):
        resolve_store(p, str(tmp_path / "nothing"))
    assert "nothing: neither a clip store" in capsys.readouterr().err


def test_check_work_dir_refuses_a_run_dir_or_a_store(tmp_path, capsys):
    p = argparse.ArgumentParser(prog="bench")
    assert check_work_dir(p, str(tmp_path / "new")) == tmp_path / "new"
    (tmp_path / "run" / "stages").mkdir(parents=True)
    with pytest.raises(SystemExit):
        check_work_dir(p, str(tmp_path / "run"))
    assert "a recipe run directory or a store" in capsys.readouterr().err
