import json

import pytest
import torch

pytest.importorskip("flip_rl.modules.dynamics")
pytest.importorskip("flip_rl.data.store")

from flip_rl.cli import main  # noqa: E402
from flip_rl.data.spec import DataSpec  # noqa: E402
from flip_rl.planners.factory import WorldShapes  # noqa: E402
from flip_rl.planners.long_horizon import compare, evaluate_long_horizon, format_summary  # noqa: E402
from flip_rl.testing.stores import write_synthetic_store  # noqa: E402
from flip_rl.testing.world_models import random_world_model  # noqa: E402

from .test_real_modules import tiny_config  # noqa: E402


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    return write_synthetic_store(
        tmp_path_factory.mktemp("store") / "s", tasks=1, episodes_per_task=2, length=9, image_size=32, views=2
    )


def test_long_horizon_eval_writes_metrics_and_videos(store, tmp_path):
    torch.set_num_threads(1)
    cfg = tiny_config()
    cfg.planner.beams, cfg.planner.candidates = 2, 2
    shapes = WorldShapes.from_spec(DataSpec.from_store(store, history=cfg.data.history))
    wm = random_world_model(shapes, cfg)
    res = evaluate_long_horizon(wm, store, cfg, episodes=1, out_dir=tmp_path, progress=False)
    ep = res["episodes"][0]
    # the plan covers the demo: ceil((T - 1) / L) steps, every real frame after the first compared
    assert ep["steps"] == -(-(ep["length"] - 1) // shapes.horizon)
    for method in ("flip", "flip_nv", "rollout"):
        m = ep["methods"][method]
        assert m["frames"] == ep["length"] - 1
        assert len(m["per_step"]["psnr"]) == ep["steps"] and len(m["values"]) == ep["steps"]
        assert set(m["overall"]) == {"psnr", "ssim", "latent_l2"}
        assert (tmp_path / f"episode{ep['episode']}_{method}.mp4").stat().st_size > 1000
    assert json.loads((tmp_path / "metrics.json").read_text())["summary"].keys() == {
        "flip",
        "flip_nv",
        "rollout",
    }
    assert "flip_nv" in format_summary(res["summary"])


def test_compare_is_perfect_on_the_real_video():
    from flip_rl.testing.world_models import random_world_model as rwm

    shapes = WorldShapes(history=2, views=1, image_size=16, horizon=3, num_points=4, embedding_dim=16)
    wm = rwm(shapes, tiny_config())
    real = torch.randint(0, 255, (7, 1, 3, 16, 16), dtype=torch.uint8)
    videos = torch.cat([real, real[-1:].expand(2, -1, -1, -1, -1)]).view(3, 3, 1, 3, 16, 16)
    out = compare(wm, videos, real)
    assert out["frames"] == 7 and len(out["per_step"]["psnr"]) == 3
    assert out["overall"]["psnr"] == 100.0 and out["overall"]["latent_l2"] == 0.0


def test_cli_long_horizon_reports_a_missing_checkpoint_dir(tmp_path, store, capsys):
    code = main(
        ["long-horizon", "--ckpt-dir", str(tmp_path / "nope"), "--store", str(store.path), "--episodes", "1"]
    )
    assert code == 2 and "--ckpt-dir" in capsys.readouterr().err
    (tmp_path / "run").mkdir()
    code = main(
        ["long-horizon", "--ckpt-dir", str(tmp_path / "run"), "--store", str(store.path), "--episodes", "1"]
    )
    assert code == 2 and "action/" in capsys.readouterr().err
