import pytest
import torch

from flip_rl.data.schema import HISTORY_PIXELS, LANGUAGE_EMBEDDING
from flip_rl.errors import InputError
from flip_rl.planners.beam_search import (
    PLAN_FLOW,
    PLAN_FLOWS,
    PLAN_RETURN,
    PLAN_VALUES,
    PLAN_VIDEO,
    PLAN_VIDEOS,
    BeamSearchPlanner,
    replacement_sources,
)
from flip_rl.planners.loop_planner import LoopBeamSearchPlanner
from flip_rl.planners.rollout import autoregressive_rollout
from flip_rl.planners.seeds import ACTION_STREAM, DYNAMICS_STREAM
from flip_rl.planners.world_model import generators_from_seeds
from flip_rl.planners.world_model_env import CLIP_PIXELS, QUERY_POINTS

from .standins import SHAPES, make_env, make_start

PLAN_KEYS = (PLAN_FLOW, PLAN_FLOWS, PLAN_VIDEO, PLAN_VIDEOS, PLAN_VALUES, PLAN_RETURN)


def test_plan_layout():
    env = make_env()
    planner = BeamSearchPlanner(env, beams=2, candidates=3, steps=4)
    td = planner(env.reset(make_start(2)))
    v, length, k, s = SHAPES["views"], SHAPES["horizon"], SHAPES["num_points"], SHAPES["image_size"]
    assert td.get(PLAN_FLOWS).shape == (2, 4, v, length, k, 2)
    assert (
        td.get(PLAN_VIDEOS).shape == (2, 4, length, v, 3, s, s) and td.get(PLAN_VIDEOS).dtype == torch.uint8
    )
    assert td.get(PLAN_VALUES).shape == (2, 4) and td.get(PLAN_RETURN).shape == (2,)
    assert torch.equal(td.get("action"), td.get(PLAN_FLOWS)[:, 0])
    assert torch.equal(td.get(PLAN_FLOW), td.get(PLAN_FLOWS)[:, 0])
    assert torch.equal(td.get(PLAN_VIDEO), td.get(PLAN_VIDEOS)[:, 0])


def test_returns_the_candidate_the_value_prefers():
    """H = B = 1: the plan is the proposal whose clip has the highest value (recomputed independently)."""
    env = make_env()
    start = env.reset(make_start(1))
    planner = BeamSearchPlanner(env, beams=1, candidates=8, steps=1)
    plan = planner(start.clone())
    wm = env.world_model
    gens = generators_from_seeds(planner.seeds.candidates(0, 0, 1, 8, ACTION_STREAM))
    flows = wm.propose(
        start.get(HISTORY_PIXELS), start.get(QUERY_POINTS), start.get(LANGUAGE_EMBEDDING), 8, gens
    )
    gens_d = generators_from_seeds(planner.seeds.candidates(0, 0, 1, 8, DYNAMICS_STREAM))
    hist, lang = (
        start.get(HISTORY_PIXELS).expand(8, -1, -1, -1, -1, -1),
        start.get(LANGUAGE_EMBEDDING).expand(8, -1),
    )
    clips = wm.imagine(hist, flows[0], lang, gens_d)
    values = wm.score(clips, lang)
    best = int(values.argmax())
    assert values.unique().numel() == 8  # no ties: the preference is well defined
    assert torch.equal(plan.get("action")[0], flows[0, best])
    assert torch.equal(plan.get(PLAN_VIDEO)[0], clips[best])
    # the stand-in value prefers rightward motion: the pick moves right more than the average proposal
    du = (flows[0, :, :, -1, :, 0] - flows[0, :, :, 0, :, 0]).mean(dim=(1, 2))
    assert du[best] == du.max()


def test_score_is_the_discounted_return():
    env = make_env()
    planner = BeamSearchPlanner(env, beams=3, candidates=2, steps=4, gamma=0.5)
    td = planner(env.reset(make_start(2)))
    values = td.get(PLAN_VALUES)
    disc = 0.5 ** torch.arange(4, dtype=torch.float32)
    assert torch.allclose(td.get(PLAN_RETURN), (values * disc).sum(-1))
    # the plan returned is the beam of highest discounted return at the end
    final = planner.trace[-1]["returns"].view(2, 3)
    assert torch.allclose(td.get(PLAN_RETURN), final.max(-1).values)


def test_replacement_sources_rule():
    r = torch.tensor([[0.3, 0.1, 0.9, 0.5], [2.0, 2.0, 2.0, 2.0], [1.0, 3.0, 0.0, 3.0]])
    src = replacement_sources(r)
    assert src.tolist() == [[0, 2, 2, 3], [0, 1, 2, 3], [0, 1, 1, 3]]


@pytest.mark.parametrize("every", [1, 2, 3])
def test_replace_rule_in_the_planner(every):
    env = make_env()
    planner = BeamSearchPlanner(env, beams=3, candidates=2, steps=4, replace_every=every)
    planner(env.reset(make_start(1)))
    for t, step in enumerate(planner.trace):
        if (t + 1) % every == 0:
            src, before = step["source"][0], step["returns"]
            worst, best = int(before.argmin()), int(before.argmax())
            expected = list(range(3))
            expected[worst] = best
            assert src.tolist() == expected
        else:
            assert "source" not in step
        if t + 1 < len(planner.trace):
            # returns carried into the next step are the replaced ones
            nxt = planner.trace[t + 1]
            chosen = nxt["reward"][torch.arange(3), nxt["choice"]]
            carried = before[step["source"][0]] if "source" in step else step["returns"]
            assert torch.allclose(nxt["returns"], carried + 0.98 ** (t + 1) * chosen)


def test_replaced_beam_continues_from_the_best_one():
    env = make_env()
    planner = BeamSearchPlanner(env, beams=3, candidates=2, steps=2, replace_every=1)
    planner(env.reset(make_start(1)))
    src = planner.trace[0]["source"][0]
    worst = int(planner.trace[0]["returns"].argmin())
    # its step-0 clip was overwritten: all beams' prefixes now come from beams that exist after the rule
    assert worst not in src.tolist()


@pytest.mark.parametrize(
    "kw",
    [
        dict(beams=2, candidates=2, steps=3, replace_every=1),
        dict(beams=3, candidates=4, steps=3, replace_every=2),
        dict(beams=2, candidates=3, steps=2, use_value=False),
    ],
)
def test_batched_equals_loop(kw):
    env = make_env()
    start = env.reset(make_start(2))
    batched = BeamSearchPlanner(env, seed=5, **kw)(start.clone())
    looped = LoopBeamSearchPlanner(env, seed=5, **kw)(start.clone())
    for key in PLAN_KEYS:
        assert torch.equal(batched.get(key), looped.get(key)) or torch.allclose(
            batched.get(key), looped.get(key), equal_nan=True
        ), key


def test_one_beam_one_candidate_is_an_autoregressive_rollout():
    env = make_env()
    start = env.reset(make_start(2))
    plan = BeamSearchPlanner(env, beams=1, candidates=1, steps=3, seed=3)(start.clone())
    roll = autoregressive_rollout(env, start, 3, seed=3)
    assert torch.equal(plan.get(PLAN_FLOWS), roll.get("action"))
    assert torch.equal(plan.get(PLAN_VIDEOS), roll.get(("next", CLIP_PIXELS)))
    assert torch.equal(plan.get(PLAN_VALUES), roll.get(("next", "reward"))[..., 0])


def test_one_batched_call_per_module_per_step():
    env = make_env()
    planner = BeamSearchPlanner(env, beams=3, candidates=4, steps=2)
    planner(env.reset(make_start(2)))
    assert env.world_model.dynamics.calls == [2 * 3 * 4] * 2
    assert env.world_model.value.calls == [2 * 3 * 4] * 2
    assert env.world_model.calls["action"] == 2


def test_flip_nv_picks_at_random_without_the_value():
    env = make_env()
    start = env.reset(make_start(1))
    nv = BeamSearchPlanner(env, beams=1, candidates=8, steps=1, use_value=False)
    plans = []
    for _ in range(6):
        plans.append(nv(start.clone()).get("action"))
    assert env.world_model.value.calls == []
    assert torch.isnan(nv(start.clone()).get(PLAN_RETURN)).all()
    # same seed → same pick; different calls → (almost surely) different picks
    nv.reset_seed()
    assert torch.equal(nv(start.clone()).get("action"), plans[0])
    assert len({tuple(p.flatten().tolist()) for p in plans}) > 1
    # FLIP with the value beats FLIP-NV on the value of the first clip, on average over calls
    flip = BeamSearchPlanner(env, beams=1, candidates=8, steps=1)
    v_flip = torch.stack([flip(start.clone()).get(PLAN_VALUES) for _ in range(6)]).mean()
    v_nv = torch.stack(
        [
            env.world_model.score(nv(start.clone()).get(PLAN_VIDEO), start.get(LANGUAGE_EMBEDDING))
            for _ in range(6)
        ]
    ).mean()
    assert v_flip > v_nv


def test_planner_declares_its_keys_and_composes_in_a_sequence():
    from tensordict.nn import TensorDictSequential

    env = make_env()
    planner = BeamSearchPlanner(env, beams=2, candidates=2, steps=2)
    assert set(planner.in_keys) == {("history", "pixels"), ("query", "points"), "language_embedding"}
    assert set(PLAN_KEYS) <= set(planner.out_keys)
    seq = TensorDictSequential(planner)
    out = seq(make_start(1))  # a plain observation (no env.reset): what an acting agent passes
    assert out.get(PLAN_VIDEO).shape[0] == 1


def test_planner_is_a_policy_of_the_world_model_env():
    env = make_env()
    planner = BeamSearchPlanner(env, beams=2, candidates=2, steps=2)
    roll = env.rollout(2, planner, tensordict=env.reset(make_start(1)), auto_reset=False)
    assert roll.batch_size == (1, 2)
    assert torch.equal(roll.get("action"), roll.get(PLAN_FLOW))


def test_bad_settings_raise():
    env = make_env()
    with pytest.raises(InputError, match="beams"):
        BeamSearchPlanner(env, beams=0)
    with pytest.raises(InputError, match="unknown setting"):
        BeamSearchPlanner(env, beam=2)
    with pytest.raises(InputError, match="gamma"):
        BeamSearchPlanner(env, gamma=0.0)
    with pytest.raises(InputError, match="lacks"):
        BeamSearchPlanner(env)(make_start(1).exclude(QUERY_POINTS))
