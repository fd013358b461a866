"""The recipe end to end on a very small override: every stage runs, every artifact is there and readable,
a rerun skips everything, a killed training stage resumes, and bad input is refused before long work."""

from __future__ import annotations

import importlib.util
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
RECIPE = ROOT / "recipes" / "flip_libero.py"

# One task, two demos (one train, one held out), a few steps of everything; the opencv tracker keeps the
# annotation to seconds (the default run uses the exact sim tracker).
SMALL = [
    "env.tasks=[0]",
    "collect.episodes_per_task=2",
    "annotate.tracker=opencv",
    "data.language_encoder=hash:32",
    "autoencoder.train.steps=3",
    "autoencoder.train.batch_size=4",
    "autoencoder.val_batches=1",
    "autoencoder.scale_batches=1",
    "action.train.steps=3",
    "action.train.batch_size=4",
    "action.val_batches=1",
    "action.eval_samples=2",
    "dynamics.train.steps=3",
    "dynamics.train.batch_size=2",
    "dynamics.eval_clips=2",
    "dynamics.eval_batch=2",
    "dynamics.num_inference_steps=2",
    "value.train.steps=3",
    "value.train.batch_size=4",
    "value.val_batches=1",
    "value.max_plot_episodes=1",
    "policy.train.steps=3",
    "policy.train.batch_size=4",
    "policy.eval_batches=1",
    "policy.eval_steps_sweep=[1]",
    "policy.inference_steps=1",
    "planner.num_inference_steps=2",
    "planner.steps=1",
    "planner.max_plan_steps=1",
    "eval.plan_episodes=1",
    "eval.episodes_per_task=1",
    "eval.max_episode_steps=16",
]
MODULES = ("autoencoder", "action", "dynamics", "value", "policy")


def _recipe(args: list[str], timeout: float = 900) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    return subprocess.run(
        [sys.executable, str(RECIPE), *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        env=env,
        cwd=ROOT,
    )


def _load_recipe():
    spec = importlib.util.spec_from_file_location("flip_libero_recipe", RECIPE)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def small_run(tmp_path_factory) -> tuple[Path, subprocess.CompletedProcess]:
    run_dir = tmp_path_factory.mktemp("recipe") / "run"
    proc = _recipe([f"run_dir={run_dir}", *SMALL])
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    return run_dir, proc


@pytest.mark.slow
def test_recipe_end_to_end_artifacts(small_run):
    from flip_rl.data.hdf5 import validate_libero_hdf5
    from flip_rl.data.store import ClipStore

    run_dir, proc = small_run
    stages = _load_recipe().ALL_STAGES
    for stage in stages:  # one line per stage saying what it made and where
        assert f"[{stage}] made " in proc.stdout, stage
        result = json.loads((run_dir / "stages" / f"{stage}.json").read_text())
        assert result["seconds"] >= 0
    cfg = json.loads((run_dir / "config.json").read_text())
    assert cfg["env"]["tasks"] == [0] and cfg["collect"]["episodes_per_task"] == 2

    demos = sorted((run_dir / "demos").glob("*_demo.hdf5"))
    assert len(demos) == 1
    summary = validate_libero_hdf5(demos[0])
    assert len(summary.demos) == 2

    store = ClipStore.open(run_dir / "store", history=cfg["data"]["history"])
    assert len(store.episode_ids()) == 2
    assert len(store.episode_ids("val")) == 1

    for name in MODULES:
        ckpt = run_dir / name / "ckpt"
        assert (ckpt / "latest").exists(), name
        assert (ckpt / (ckpt / "latest").read_text().strip() / "meta.json").exists(), name
    csvs = list(run_dir.rglob("*.csv"))
    assert csvs, "no TorchRL CSV logger output"

    # metric tables of every stage are in the report, pictures and videos are linked and readable
    report = (run_dir / "report.md").read_text()
    for heading in ("## Stages", "## Training curves", "## Metrics", "## Pictures", "## Videos"):
        assert heading in report, heading
    for stage in ("train_action", "evaluate_modules", "long_horizon", "eval"):
        assert f"### {stage}" in report, stage
    import imageio.v3 as iio

    from flip_rl.annotate.pipeline import read_video

    pngs = list(run_dir.rglob("*.png"))
    assert (run_dir / "training_curves.png") in pngs
    for png in pngs:
        assert f"]({png.relative_to(run_dir)})" in report or len(pngs) > 24
        img = iio.imread(png)
        assert img.ndim == 3 and img.shape[0] > 32 and img.std() > 1.0, png  # not blank
    mp4s = list(run_dir.rglob("*.mp4"))
    assert any("plan_eval" in str(p) for p in mp4s) and any("eval/videos" in str(p) for p in mp4s)
    for mp4 in mp4s:
        frames = read_video(mp4)
        assert frames.ndim == 4 and frames.shape[0] >= 2 and frames.std() > 1.0, mp4

    closed_loop = json.loads((run_dir / "eval" / "closed_loop.json").read_text())
    assert closed_loop["per_episode"] and all(
        r["length"] <= 16 for eps in closed_loop["per_episode"].values() for r in eps
    )


@pytest.mark.slow
def test_recipe_rerun_skips_finished_stages(small_run):
    run_dir, _ = small_run
    stages = _load_recipe().ALL_STAGES
    before = {s: (run_dir / "stages" / f"{s}.json").read_text() for s in stages}
    proc = _recipe([f"run_dir={run_dir}", *SMALL], timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    for stage in stages:
        assert f"[{stage}] done already, skipped" in proc.stdout, stage
        assert (run_dir / "stages" / f"{stage}.json").read_text() == before[stage]


@pytest.mark.slow
def test_recipe_refuses_checkpoint_of_another_config(small_run):
    run_dir, _ = small_run
    proc = _recipe([f"run_dir={run_dir}", *SMALL, "action.hidden=32"], timeout=120)
    assert proc.returncode == 2
    assert "checkpoint" in proc.stderr and "action.hidden" in proc.stderr and "32" in proc.stderr
    assert "Traceback" not in proc.stderr


@pytest.mark.slow
def test_recipe_killed_mid_training_resumes(small_run, tmp_path):
    """SIGKILL a training stage after its first checkpoint; the rerun continues from it to the end."""
    run_dir, _ = small_run
    args = [
        f"run_dir={tmp_path / 'run'}",
        *SMALL,
        f"data.store={run_dir / 'store'}",  # an absolute store, shared with the first run
        "stages=[train_action]",
        "action.train.steps=400",
        "action.train.ckpt_every=5",
    ]
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    proc = subprocess.Popen(
        [sys.executable, str(RECIPE), *args],
        cwd=ROOT,
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    ckpt = tmp_path / "run" / "action" / "ckpt"
    deadline = time.time() + 600
    try:
        while time.time() < deadline and not (ckpt / "latest").exists():
            time.sleep(0.5)
        time.sleep(2.0)  # let it train past the first checkpoint
        assert (ckpt / "latest").exists(), "no checkpoint was written"
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    assert not (tmp_path / "run" / "stages" / "train_action.json").exists()
    saved = int(json.loads((ckpt / (ckpt / "latest").read_text().strip() / "meta.json").read_text())["step"])
    assert 0 < saved < 400

    done = _recipe(args, timeout=900)
    assert done.returncode == 0, done.stderr[-2000:]
    result = json.loads((tmp_path / "run" / "stages" / "train_action.json").read_text())
    assert result["steps"] == 400
    assert result["steps_this_run"] <= 400 - saved


def test_recipe_bad_input_is_one_clear_line(tmp_path, capsys):
    """Bad input is refused before any stage runs, with one line naming what is wrong (no traceback)."""
    cases = {
        "preset=huge": "unknown preset 'huge'",
        "action.hiden=3": "action.hiden",
        "stages=[train_everything]": "unknown stage",
        f"data.hdf5={tmp_path / 'nope'}": "no such file or folder",
        f"dynamics.autoencoder_ckpt={tmp_path / 'nope'}": "dynamics.autoencoder_ckpt",
        "env.image_size=sixty": "env.image_size",
        "collect.episodes_per_task": "not of the form key=value",
        # tiny collects from fixed init states 0-5: evaluating from 0 would test on training states
        "eval.init_state_offset=0": "use collect.placements=random or eval.init_state_offset>=6",
    }
    recipe = _load_recipe()
    run_dir = tmp_path / "run"
    for arg, expected in cases.items():
        assert recipe.main([f"run_dir={run_dir}", arg]) == 2, arg
        err = capsys.readouterr().err
        assert expected in err, (arg, err)
        assert len(err.strip().splitlines()) == 1, err
        assert not run_dir.exists(), f"{arg}: the run directory was created before the input was checked"
    proc = _recipe([f"run_dir={run_dir}", "env.image_size=sixty"], timeout=120)  # the same from a shell
    assert proc.returncode == 2 and "env.image_size" in proc.stderr and "Traceback" not in proc.stderr


def test_recipe_refuses_store_of_another_shape(tmp_path):
    from flip_rl.testing.stores import write_synthetic_store

    store = tmp_path / "store"
    write_synthetic_store(store)
    meta = json.loads((store / "store.json").read_text())["meta"]
    recipe = _load_recipe()
    run_dir = tmp_path / "run"
    args = [
        f"run_dir={run_dir}",
        f"data.store={store}",
        f"env.image_size={meta['image_size']}",
        f"env.views={json.dumps(list(meta['views']))}",
        f"annotate.horizon={meta['horizon']}",
        f"annotate.grid={meta['grid'] + 1}",
    ]
    assert recipe.main(args) == 2
    assert not run_dir.exists()


def test_recipe_run_dir_of_another_config_is_refused(tmp_path, capsys):
    recipe = _load_recipe()
    run_dir = tmp_path / "run"
    assert recipe.main([f"run_dir={run_dir}", "stages=[]"]) == 0
    assert recipe.main([f"run_dir={run_dir}", "stages=[]", "action.hidden=32"]) == 2
    err = capsys.readouterr().err
    assert "action.hidden" in err and "another config" in err
    # a config field that did not exist when the run was made, at its default, is not a difference
    saved = json.loads((run_dir / "config.json").read_text())
    del saved["threads"]
    (run_dir / "config.json").write_text(json.dumps(saved))
    assert recipe.main([f"run_dir={run_dir}", "stages=[]"]) == 0


def test_recipe_refuses_the_old_stage_name_naming_the_new_one(tmp_path, capsys):
    """The stage ``plan`` is now ``long_horizon``: asking for it is one error line naming the new name."""
    recipe = _load_recipe()
    assert "long_horizon" in recipe.ALL_STAGES and "plan" not in recipe.ALL_STAGES
    run_dir = tmp_path / "run"
    assert recipe.main([f"run_dir={run_dir}", "stages=[plan,eval]"]) == 2
    err = capsys.readouterr().err
    assert "'plan' is now called 'long_horizon'" in err and len(err.strip().splitlines()) == 1, err
    assert not run_dir.exists()


def test_run_dir_of_the_old_stage_name_counts_it_finished(tmp_path, capsys):
    """A run dir written before the rename holds ``stages/plan.json``: the long_horizon stage is done there
    (not rerun), and a ``stages/long_horizon.json`` beside it wins."""
    recipe = _load_recipe()
    run_dir = tmp_path / "run"
    assert recipe.main([f"run_dir={run_dir}", "stages=[]"]) == 0  # the run dir of this config
    (run_dir / "stages").mkdir()
    old = {"where": str(run_dir / "plan_eval"), "made": "long-horizon plans of 1 held-out episode(s)"}
    (run_dir / "stages" / "plan.json").write_text(json.dumps(old))
    run = recipe.Run(recipe.parse_args([f"run_dir={run_dir}"])[0])
    assert run.done("long_horizon") == old and run.stage_file("long_horizon").name == "plan.json"
    assert run.done("eval") is None
    assert recipe.main([f"run_dir={run_dir}", "stages=[long_horizon]"]) == 0  # would fail: no world model
    out = capsys.readouterr().out
    assert "[long_horizon] done already, skipped" in out and "plan.json" in out
    assert not (run_dir / "stages" / "long_horizon.json").exists()
    new = {"where": "elsewhere", "made": "rerun"}
    (run_dir / "stages" / "long_horizon.json").write_text(json.dumps(new))
    assert run.done("long_horizon") == new


def test_the_ladder_stages_are_opt_in(tmp_path, capsys):
    """train_ladder_policies and ladder run only when named; the default run's stages stay as they were, and
    ladder settings given later are no difference of the run dir's config."""
    recipe = _load_recipe()
    default, stages = recipe.parse_args([f"run_dir={tmp_path / 'run'}"])
    assert "ladder" not in stages and "train_ladder_policies" not in stages
    assert list(stages) == list(recipe.ALL_STAGES) and stages[-1] == "report"
    _, named = recipe.parse_args(["stages=[train_ladder_policies,ladder]", "ladder.rows=[expert,dp]"])
    assert named == ["train_ladder_policies", "ladder"]
    assert set(recipe.OPTIONAL_STAGES) <= set(recipe.STAGES)
    run_dir = tmp_path / "run"
    assert recipe.main([f"run_dir={run_dir}", "stages=[]"]) == 0
    assert recipe.main([f"run_dir={run_dir}", "stages=[]", "ladder.episodes_per_task=5"]) == 0
    assert recipe.main([f"run_dir={run_dir}", "stages=[ladder]", "ladder.rows=[flip_x]"]) == 2
    err = capsys.readouterr().err
    assert "unknown ladder row 'flip_x'" in err and len(err.strip().splitlines()) == 1, err


def test_the_ladder_preset_runs_its_own_stages(tmp_path):
    """preset=ladder_task5 without stages= runs every stage up to the ladder and the report; stages= still
    overrides; the preset keeps demos (random placements) apart from the evaluated fixed states."""
    recipe = _load_recipe()
    cfg, stages = recipe.parse_args(["preset=ladder_task5", f"run_dir={tmp_path / 'run'}"])
    assert "train_ladder_policies" in stages and "ladder" in stages and stages[-1] == "report"
    assert stages.index("train_ladder_policies") < stages.index("ladder")
    assert "eval" not in stages and "train_policy" not in stages  # the ladder's rows are its evaluation
    assert set(stages) <= set(recipe.KNOWN_STAGES)
    assert cfg.env.tasks == [5] and cfg.collect.placements == "random" and cfg.eval.init_state_offset == 0
    assert cfg.ladder.episodes_per_task >= 20
    _, named = recipe.parse_args(["preset=ladder_task5", "stages=[collect]"])
    assert named == ["collect"]


def test_evaluate_modules_returns_each_modules_targets_line(tmp_path, monkeypatch):
    from flip_rl.config import load_config
    from flip_rl.evaluation.closed_loop import EPISODES_FILE, append_line, open_episode_log
    from flip_rl.metrics.targets import above_baseline, at_least_threshold, at_most_times_baseline
    from flip_rl.trainers import action, dynamics, policy, value

    figures = {
        action: {
            "ade_moving": 3.0,
            "targets": [at_most_times_baseline("ADE(moving)", 3.0, "static", 5.0, 0.7)],
        },
        dynamics: {"psnr_mean": 20.0, "targets": [above_baseline("SSIM", 0.5, "copy-last", 0.6)]},
        value: {
            "spearman": 0.9,
            "targets": [at_least_threshold("Spearman with time", 0.9, "time", 1.0, 0.8)],
        },
        policy: {"action_mse": 0.01},
    }
    for module, result in figures.items():
        monkeypatch.setattr(module, "evaluate", lambda *a, result=result, **k: result)
    recipe = _load_recipe()
    run = recipe.Run(load_config("tiny", [f"run_dir={tmp_path}"]))
    (tmp_path / "policy").mkdir()
    res = recipe.stage_evaluate_modules(run)
    assert res["made"].endswith("targets met: action 1/1, dynamics 0/1, value 1/1")
    assert res["target_lines"] == [
        "action: ADE(moving) 3.00 vs static 5.00 (target ≤ 0.7 × static: yes)",
        "dynamics: SSIM 0.50 vs copy-last 0.60 (target > copy-last: no)",
        "value: Spearman with time 0.90 vs time 1.00 (target ≥ 0.8: yes)",
    ]
    assert res["rollout_auc_skipped"].startswith("no ladder/")
    open_episode_log(tmp_path / "ladder" / "dp" / EPISODES_FILE, {"views": ["agentview"], "image_size": 32})
    append_line(tmp_path / "ladder" / "dp" / EPISODES_FILE, {"task": "libero_10/0", "success": False})
    res = recipe.stage_evaluate_modules(run)
    assert "got 0 successful and 0 failed (1 more without a video)" in res["rollout_auc_skipped"]
