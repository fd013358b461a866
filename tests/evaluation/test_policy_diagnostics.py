import pytest
import torch
from tensordict import TensorDict

from flip_rl.config import PolicyConfig
from flip_rl.data.schema import (
    ACTION,
    ACTION_MASK,
    EPISODE,
    FLOW_POINTS,
    FUTURE_PIXELS,
    HISTORY_PIXELS,
    HISTORY_PROPRIO,
    LANGUAGE_EMBEDDING,
    STEP,
)
from flip_rl.errors import InputError
from flip_rl.evaluation.policy_diagnostics import demo_model_samples, open_loop_errors
from flip_rl.modules.policy import PlanConditionedDiffusionPolicy, PolicyDims
from flip_rl.testing.stores import write_synthetic_store

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    return write_synthetic_store(
        tmp_path_factory.mktemp("diag") / "store", tasks=1, episodes_per_task=2, length=10, history=2
    )


def test_demo_samples_are_the_store_samples_of_those_frames(store):
    """Every frame's sample equals what ``ClipStore.sample`` builds for that frame (training = diagnosis)."""
    drawn = store.sample(40, split=None, generator=torch.Generator().manual_seed(0))
    per_episode = {}
    for i in range(drawn.shape[0]):
        eid, step = int(drawn[EPISODE][i]), int(drawn[STEP][i])
        if eid not in per_episode:
            per_episode[eid] = demo_model_samples(store, eid)
        mine = per_episode[eid][step]
        for key in (HISTORY_PIXELS, HISTORY_PROPRIO, FUTURE_PIXELS, FLOW_POINTS, LANGUAGE_EMBEDDING, ACTION):
            assert torch.equal(mine[key], drawn[key][i]), (key, eid, step)
        assert torch.equal(mine[ACTION_MASK], drawn[ACTION_MASK][i])


def test_demo_samples_align_history_and_actions(store):
    """Frame t's newest history frame is frame t and its first action is action t; the tail is masked."""
    eid = store.episode_ids("train")[0]
    rows = store.episode(eid)
    samples = demo_model_samples(store, eid)
    t_len = rows.shape[0]
    assert samples.shape[0] == t_len
    for t in (0, 3, t_len - 1):
        assert torch.equal(samples[HISTORY_PIXELS][t, -1], rows["obs", "pixels"][t])
        assert torch.equal(samples[HISTORY_PIXELS][t, 0], rows["obs", "pixels"][max(t - 1, 0)])
        assert torch.equal(samples[ACTION][t, 0], rows[ACTION][t])
    assert samples[ACTION_MASK][t_len - 1].sum() == 1


def _policy(store, **kw):
    probe = store.sample(1, generator=torch.Generator().manual_seed(0))
    cfg = PolicyConfig(variant="dp", hidden=32, depth=2, heads=2, inference_steps=4, **kw)
    return PlanConditionedDiffusionPolicy(cfg, PolicyDims.from_sample(probe))


def test_open_loop_errors_of_a_perfect_and_a_wrong_policy(store):
    """A policy whose output is the demo's own action scores 0 and full gripper agreement; a constant one
    does not."""
    policy = _policy(store)
    eid = store.episode_ids("train")[0]
    samples = demo_model_samples(store, eid)
    table = {
        int(h.sum()): a
        for h, a in zip(samples[HISTORY_PIXELS].flatten(1).long(), samples[ACTION], strict=True)
    }

    class Oracle(PlanConditionedDiffusionPolicy):
        def sample(self, td, steps=None, generator=None):
            return torch.stack([table[int(h.sum())] for h in td[HISTORY_PIXELS].flatten(1).long()])

    oracle = Oracle(policy.cfg, policy.dims, network=policy.network, normalizer=policy.normalizer)
    oracle.normalizer.set_stats(-torch.ones(7), torch.ones(7))
    perfect = open_loop_errors(oracle, store, [eid])
    assert perfect["mse"] == pytest.approx(0.0, abs=1e-10)
    assert perfect["gripper_agreement"] == 1.0
    assert perfect["frames"] == samples.shape[0]
    untrained = open_loop_errors(policy, store, [eid])
    assert untrained["mse"] > 0.01
    assert len(untrained["per_episode"][0]["mse_per_frame"]) == samples.shape[0]


def test_open_loop_errors_bad_input(store):
    policy = _policy(store)
    with pytest.raises(InputError, match="n_action_steps"):
        open_loop_errors(policy, store, [0], n_action_steps=99)
    with pytest.raises(InputError, match="no episodes"):
        open_loop_errors(policy, store, [])


class _PlaybackEnv:
    """Plays a stored episode's observations back, whatever the actions (records the actions it is given)."""

    def __init__(self, rows):
        self.rows, self.t, self.actions = rows, 0, []

    def observation(self):
        td = TensorDict(
            {
                "obs": {
                    "pixels": self.rows["obs", "pixels"][self.t],
                    "proprio": self.rows["obs", "proprio"][self.t],
                }
            },
            batch_size=[],
        )
        td["is_init"] = torch.tensor([self.t == 0])
        return td

    def step(self, action):
        self.actions.append(action.clone())
        self.t += 1


def test_acting_input_and_executed_actions_match_training(store):
    """Fed a demo's observations step by step, the agent hands its policy exactly the training sample of the
    frame it replans at, and executes that sample's actions in order (history, proprio and chunk aligned)."""
    from flip_rl.agents.agent import ActingAgent

    policy = _policy(store)
    eid = store.episode_ids("train")[0]
    rows = store.episode(eid)
    samples = demo_model_samples(store, eid)
    seen = []

    class Oracle(PlanConditionedDiffusionPolicy):
        def sample(self, td, steps=None, generator=None):
            t = int(torch.nonzero((samples[HISTORY_PROPRIO] == td[HISTORY_PROPRIO][0]).flatten(1).all(1))[-1])
            assert torch.equal(td[HISTORY_PIXELS][0], samples[HISTORY_PIXELS][t])
            seen.append(t)
            return samples[ACTION][t : t + 1]

    oracle = Oracle(policy.cfg, policy.dims, network=policy.network, normalizer=policy.normalizer)
    agent = ActingAgent(oracle, n_action_steps=4, language_embedding=torch.zeros(policy.dims.embedding_dim))
    env = _PlaybackEnv(rows)
    for _ in range(rows.shape[0]):
        env.step(agent(env.observation())[ACTION])
    assert seen == list(range(0, rows.shape[0], 4))
    assert torch.equal(torch.stack(env.actions), rows[ACTION])


def test_between_demo_agreement_tells_a_seeing_policy_from_an_averaging_one(tmp_path):
    """Demos whose actions differ: a policy returning each demo's own actions correlates 1 with RMSE 0; one
    returning the demos' average chunk has RMSE equal to the demos' spread and no correlation."""
    from flip_rl.evaluation.policy_diagnostics import between_demo_agreement

    store = write_synthetic_store(tmp_path / "store", tasks=1, episodes_per_task=5, length=8, history=2)
    policy = _policy(store)
    ids = store.episode_ids()
    chunks = {int(e): demo_model_samples(store, e) for e in ids}
    by_pixels = {
        int(h.sum()): a
        for s in chunks.values()
        for h, a in zip(s[HISTORY_PIXELS].flatten(1).long(), s[ACTION], strict=True)
    }
    average = torch.stack([chunks[int(e)][ACTION][0] for e in ids]).mean(0)

    class Seeing(PlanConditionedDiffusionPolicy):
        def sample(self, td, steps=None, generator=None):
            return torch.stack([by_pixels[int(h.sum())] for h in td[HISTORY_PIXELS].flatten(1).long()])

    class Averaging(PlanConditionedDiffusionPolicy):
        def sample(self, td, steps=None, generator=None):
            return average.expand(td.shape[0], -1, -1).clone()

    args = (policy.cfg, policy.dims)
    kw = {"network": policy.network, "normalizer": policy.normalizer}
    seeing = between_demo_agreement(Seeing(*args, **kw), store, ids, frames=(0, 3))
    assert sorted(seeing["frames"]) == [0, 3]
    for row in seeing["frames"].values():
        assert row["demos"] == len(ids)
        assert max(row["rmse"]) == pytest.approx(0.0, abs=1e-6)
        varying = [c for c, s in zip(row["correlation"], row["spread"], strict=True) if s > 1e-6]
        assert varying and all(c == pytest.approx(1.0, abs=1e-6) for c in varying)
    # the whole chunk is the demos' average, so over all its steps the mean is the average of the means
    row = between_demo_agreement(Averaging(*args, **kw), store, ids, frames=(0,), n_action_steps=16)[
        "frames"
    ][0]
    assert max(row["spread"]) > 1e-3
    assert row["rmse"] == pytest.approx(row["spread"], abs=1e-5)
    assert all(c != c for c in row["correlation"]), row  # a constant prediction has no correlation (NaN)
    with pytest.raises(InputError, match="at least 3"):
        between_demo_agreement(policy, store, ids[:2])
