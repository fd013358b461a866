"""Value-curve plot: a PNG with one panel per episode and one line per model; the ``viz values`` handler."""

from __future__ import annotations

import argparse

import pytest
import torch

import flip_rl.trainers.value as value_trainer
import flip_rl.viz.values as viz_values
from flip_rl.config import load_config
from flip_rl.errors import InputError
from flip_rl.testing.toy_episodes import make_toy_store
from flip_rl.viz.values import cli, plot_value_curves

pytestmark = pytest.mark.usefixtures("one_thread")


def test_plot_writes_a_png(tmp_path):
    curves = {"frame": [torch.randn(10), torch.randn(7)], "clip": [torch.arange(10.0), torch.arange(7.0)]}
    out = plot_value_curves(curves, tmp_path / "v.png", titles=["a", "b"], value_scale=50.0)
    assert out.read_bytes()[:4] == b"\x89PNG"
    with pytest.raises(InputError, match="same"):
        plot_value_curves({"a": [torch.zeros(3)], "b": []}, tmp_path / "w.png")


def test_cli_draws_several_checkpoints(tmp_path, monkeypatch):
    store = make_toy_store(tasks=2, episodes_per_task=1, val_per_task=1, length=8, image_size=32)
    runs = []
    for c in (1, 3):
        cfg = load_config(
            "tiny",
            [
                f"value.clip_length={c}",
                "value.train.steps=2",
                "value.train.batch_size=4",
                "value.train.logger=''",
            ]
            + [
                "value.conv_channels=[8,8]",
                "value.frame_dim=16",
                "value.embed_dim=8",
                "value.language_hidden=16",
            ],
        )
        value_trainer.train(cfg, store, tmp_path / f"c{c}")
        runs.append(str(tmp_path / f"c{c}"))
    monkeypatch.setattr(viz_values, "open_store", lambda path, cfg=None: store)
    out = tmp_path / "curves.png"
    args = argparse.Namespace(what="values", store=None, store_opt="toy", ckpt=",".join(runs), out=str(out))
    assert cli(args) == 0
    assert out.read_bytes()[:4] == b"\x89PNG"
    with pytest.raises(InputError, match="--ckpt"):
        cli(argparse.Namespace(what="values", store="toy", store_opt=None, ckpt=None, out=str(out)))
