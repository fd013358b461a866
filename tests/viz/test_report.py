import json

from torchrl.record.loggers import get_logger

from flip_rl.viz.report import read_scalar_logs, write_report


def test_report_has_tables_curves_and_media(tmp_path):
    (tmp_path / "stages").mkdir()
    (tmp_path / "config.json").write_text(
        json.dumps({"preset": "tiny", "env": {"tasks": [0], "image_size": 64}})
    )
    (tmp_path / "stages" / "train_action.json").write_text(
        json.dumps({"where": "x", "seconds": 1.5, "steps": 7})
    )
    table = {"summary": {"flip": {"psnr": 20.5, "ssim": 0.7}, "flip_nv": {"psnr": 19.0, "ssim": 0.6}}}
    (tmp_path / "stages" / "long_horizon.json").write_text(json.dumps({"where": "p", **table}))
    logger = get_logger("csv", logger_name=str(tmp_path / "action" / "logs"), experiment_name="action")
    for i in range(5):
        logger.log_scalar("train/loss", 1.0 / (i + 1), step=i)
    (tmp_path / "plan_eval").mkdir()
    (tmp_path / "plan_eval" / "ep0.mp4").write_bytes(b"\0")
    assert read_scalar_logs(tmp_path / "action" / "logs")["action/train/loss"].shape == (5, 2)
    text = write_report(tmp_path).read_text()
    assert "| flip | 20.5 | 0.7 |" in text
    assert "| steps | 7 |" in text
    assert "![training curves](training_curves.png)" in text and (tmp_path / "training_curves.png").exists()
    assert "plan_eval/ep0.mp4" in text


def test_report_includes_the_acting_ladder(tmp_path):
    assert "## Acting ladder" not in write_report(tmp_path).read_text()
    row = {
        "name": "dp",
        "acts": "the diffusion policy without plans",
        "isolates": "the paper's baseline",
        "tasks": {
            "libero_10/0": {"episodes": 20, "successes": 7, "success_rate": 0.35, "ci95": [0.181, 0.567]}
        },
        "episodes": 20,
        "successes": 7,
        "success_rate": 0.35,
        "ci95": [0.181, 0.567],
        "mean_length": 250.0,
        "shares": {"planner": 0.0, "policy": 0.1, "simulator": 0.9},
    }
    (tmp_path / "ladder").mkdir()
    (tmp_path / "ladder" / "ladder.json").write_text(json.dumps({"tasks": ["libero_10/0"], "rows": [row]}))
    text = write_report(tmp_path).read_text()
    assert "## Acting ladder" in text
    assert "| dp | 7/20 = 35 % [18, 57] | 7/20 = 35 % [18, 57] |" in text


def test_report_shows_the_world_model_targets_beside_the_sample_pictures(tmp_path):
    import imageio.v3 as iio
    import numpy as np

    from flip_rl.metrics.targets import above_baseline, at_least_baseline_plus, at_least_threshold

    dynamics = [
        at_least_baseline_plus("PSNR", 18.63, "copy-last", 19.61, 1.5, " dB"),
        above_baseline("SSIM", 0.61, "copy-last", 0.58),
    ]
    value = [at_least_threshold("Spearman with time", 0.85, "time", 1.0, 0.8)]
    (tmp_path / "stages").mkdir()
    result = {
        "where": "w",
        "made": "m",
        "dynamics": {"psnr_mean": 18.63, "targets": dynamics},
        "value": {"targets": value},
    }
    (tmp_path / "stages" / "evaluate_modules.json").write_text(json.dumps(result))
    for module, name in (("dynamics", "samples.png"), ("value", "value_curves.png"), ("policy", "other.png")):
        (tmp_path / module).mkdir()
        iio.imwrite(tmp_path / module / name, np.zeros((8, 8, 3), dtype=np.uint8))
    text = write_report(tmp_path).read_text()
    section = text.split("## World-model targets")[1].split("## Metrics")[0]
    assert "### dynamics" in section and "### value" in section and "### action" not in section
    assert "| PSNR 18.6 dB | copy-last 19.6 dB | ≥ copy-last + 1.5 dB | no |" in section
    assert "| SSIM 0.61 | copy-last 0.58 | > copy-last | yes |" in section
    assert "| Spearman with time 0.85 | time 1.00 | ≥ 0.8 | yes |" in section
    assert section.index("| PSNR") < section.index("(dynamics/samples.png)") < section.index("### value")
    pictures = text.split("## Pictures")[1]  # the pictures shown beside the targets are not shown twice
    assert "dynamics/samples.png" not in pictures and "policy/other.png" in pictures
    assert text.count("(value/value_curves.png)") == 1
