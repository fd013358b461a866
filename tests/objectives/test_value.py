"""LIVLoss: terms, gradients, the VIP and InfoNCE pieces, clip-length checks, and that it decreases."""

from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F

from flip_rl.config import ValueConfig
from flip_rl.data.value_samples import LIVSubtrajectorySampler
from flip_rl.errors import InputError
from flip_rl.modules.value import LIVValue
from flip_rl.objectives.value import LIVLoss, distinct_info_nce, log_mean_exp, vip_loss
from flip_rl.testing.toy_episodes import make_toy_store

pytestmark = pytest.mark.usefixtures("one_thread")


def small_cfg(**kw) -> ValueConfig:
    base = dict(conv_channels=[8, 16, 16], frame_dim=32, embed_dim=16, language_hidden=32, clip_length=2)
    base.update(kw)
    return ValueConfig(**base)


@pytest.fixture(scope="module")
def store():
    return make_toy_store(tasks=2, episodes_per_task=3, length=12, image_size=32)


def test_loss_terms_are_finite_and_reach_every_part(store):
    torch.manual_seed(0)
    cfg = small_cfg()
    value = LIVValue(cfg, 32, 16)
    loss = LIVLoss(value, cfg)
    out = loss(LIVSubtrajectorySampler(store, "train", cfg).sample(8))
    assert {"loss_vip_image", "loss_vip_language", "loss_nce"} <= set(out.keys())
    assert {"value_start", "value_goal", "value_step", "nce_accuracy"} <= set(out.keys())
    total = sum(v for k, v in out.items() if k.startswith("loss_"))
    assert torch.isfinite(total)
    total.backward()
    assert all(p.grad is not None for p in value.parameters())


def test_zero_weights_drop_terms_and_all_zero_is_an_error(store):
    cfg = small_cfg(language_weight=0.0, nce_weight=0.0)
    out = LIVLoss(LIVValue(cfg, 32, 16), cfg)(LIVSubtrajectorySampler(store, "train", cfg).sample(4))
    assert [k for k in out.keys() if k.startswith("loss_")] == ["loss_vip_image"]
    bad = small_cfg(image_weight=0.0, language_weight=0.0, nce_weight=0.0)
    with pytest.raises(InputError, match="all 0"):
        LIVLoss(LIVValue(bad, 32, 16), bad)


def test_clip_length_mismatch_is_named(store):
    batch = LIVSubtrajectorySampler(store, "train", small_cfg(clip_length=1)).sample(4)
    cfg = small_cfg(clip_length=3)
    with pytest.raises(InputError, match="clip_length=3"):
        LIVLoss(LIVValue(cfg, 32, 16), cfg)(batch)


def test_log_mean_exp_is_stable():
    x = torch.tensor([1000.0, 1000.0, 1000.0 - math.log(2.0) * 0])
    assert log_mean_exp(x).item() == pytest.approx(1000.0)
    y = torch.randn(10)
    assert log_mean_exp(y).item() == pytest.approx(torch.log(torch.exp(y).mean()).item(), rel=1e-5)


def _unit(v):
    return F.normalize(torch.as_tensor(v, dtype=torch.float32), dim=-1)


def test_vip_prefers_states_that_approach_the_goal():
    goal = _unit([[1.0, 0.0]]).expand(4, 2)
    angles = torch.tensor([1.5, 1.0, 0.5, 0.0])  # progress towards the goal direction
    far = _unit(torch.stack([angles.cos(), angles.sin()], -1)[:1].expand(4, 2))
    s = _unit(torch.stack([(angles + 0.3).cos(), (angles + 0.3).sin()], -1))
    s_next = _unit(torch.stack([angles.cos(), angles.sin()], -1))
    forward, values = vip_loss(far, s, s_next, goal, gamma=0.9)
    backward, _ = vip_loss(far, s_next, s, goal, gamma=0.9)
    assert forward < backward
    assert torch.allclose(values["v_next"], (s_next * goal).sum(-1) / 0.1)


def test_info_nce_ignores_same_task_duplicates():
    lang = torch.eye(4)[[0, 0, 1, 1, 2]]  # 3 distinct instructions, two tasks twice
    loss, acc = distinct_info_nce(lang.clone(), lang, temperature=0.01)
    assert loss.item() < 1e-3 and acc.item() == 1.0
    swapped, acc2 = distinct_info_nce(lang[[2, 3, 0, 1, 4]], lang, temperature=0.01)
    assert swapped.item() > 10 and acc2.item() == pytest.approx(1 / 5)
    single, _ = distinct_info_nce(torch.randn(3, 4), lang[[0, 0, 0]], temperature=0.1)
    assert single.item() == pytest.approx(0.0, abs=1e-6)  # one instruction: nothing to contrast


def test_loss_decreases_on_a_tiny_store(store):
    torch.manual_seed(0)
    cfg = small_cfg(clip_length=2)
    value = LIVValue(cfg, 32, 16)
    loss = LIVLoss(value, cfg)
    sampler = LIVSubtrajectorySampler(store, "train", cfg, augment=False)
    fixed = sampler.sample(16)
    opt = torch.optim.Adam(value.parameters(), lr=1e-3)

    def total(batch):
        return sum(v for k, v in loss(batch).items() if k.startswith("loss_"))

    with torch.no_grad():
        before = float(total(fixed))
    for _ in range(20):
        opt.zero_grad()
        total(sampler.sample(8)).backward()
        opt.step()
    with torch.no_grad():
        after = float(total(fixed))
    assert after < 0.5 * before


def test_step_stride_is_read_by_the_loss(store):
    cfg = small_cfg(clip_length=2, step_stride=3, pairing="one_step")
    out = LIVLoss(LIVValue(cfg, 32, 16), cfg)(LIVSubtrajectorySampler(store, "train", cfg).sample(4))
    assert torch.isfinite(out["loss_vip_image"])
    with pytest.raises(InputError, match="pairing='one_step': 1 frames"):
        other = small_cfg(clip_length=2, pairing="one_step")
        LIVLoss(LIVValue(other, 32, 16), other)(LIVSubtrajectorySampler(store, "train", cfg).sample(4))


def test_next_segment_pairs_are_two_whole_clips(store):
    cfg = small_cfg(clip_length=3)
    batch = LIVSubtrajectorySampler(store, "train", cfg).sample(4)
    assert batch["liv", "pair"].shape[1] == 6
    out = LIVLoss(LIVValue(cfg, 32, 16), cfg)(batch)
    assert torch.isfinite(out["loss_vip_image"])
    one_step = small_cfg(clip_length=3, pairing="one_step")
    with pytest.raises(InputError, match="pairing='one_step'"):
        LIVLoss(LIVValue(one_step, 32, 16), one_step)(batch)
    bad = small_cfg(pairing="adjacent")
    with pytest.raises(InputError, match="pairing='adjacent'"):
        LIVLoss(LIVValue(bad, 32, 16), bad)


def test_language_vip_and_nce_switch_off_with_their_weights(store):
    torch.manual_seed(0)
    cfg = small_cfg()
    value = LIVValue(cfg, 32, 16)
    batch = LIVSubtrajectorySampler(store, "train", cfg, augment=False).sample(8)

    def terms(**kw):
        with torch.no_grad():
            out = LIVLoss(value, small_cfg(**kw))(batch)
        return {k: float(v) for k, v in out.items() if k.startswith("loss_")}

    full = terms()
    no_language = terms(language_weight=0.0)
    no_nce = terms(nce_weight=0.0)
    assert set(full) - set(no_language) == {"loss_vip_language"}
    assert set(full) - set(no_nce) == {"loss_nce"}
    assert sum(no_language.values()) == pytest.approx(
        sum(full.values()) - full["loss_vip_language"], rel=1e-5
    )
    assert sum(no_nce.values()) == pytest.approx(sum(full.values()) - full["loss_nce"], rel=1e-5)
    assert sum(no_language.values()) != pytest.approx(sum(full.values()))
    assert sum(no_nce.values()) != pytest.approx(sum(full.values()))
    # the temperature scales the InfoNCE logits: a hotter softmax gives another loss
    assert terms(nce_temperature=1.0)["loss_nce"] != pytest.approx(full["loss_nce"])
