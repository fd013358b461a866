"""action → dynamics → value as one ``TensorDictSequential``: the keys meet without a hand-written bridge."""

from __future__ import annotations

import pytest
import torch
from tensordict.nn import TensorDictSequential

from flip_rl.config import ActionConfig, AutoencoderConfig, DynamicsConfig, ValueConfig
from flip_rl.data.schema import (
    FLOW_POINTS,
    FLOW_VISIBLE,
    HISTORY_PIXELS,
    LANGUAGE_EMBEDDING,
    PRED_FLOW_DIRECTION,
    PRED_FLOW_POINTS,
    PRED_FLOW_SCALE,
    PRED_FLOW_VISIBLE,
    PRED_FUTURE_PIXELS,
    QUERY_POINTS,
    STATE_VALUE,
)
from flip_rl.errors import InputError
from flip_rl.modules.action import ActionShapes, FlowCVAE, make_action_module
from flip_rl.modules.autoencoder import LatentAutoencoder
from flip_rl.modules.dynamics import FlowConditionedVideoDiT
from flip_rl.modules.value import LIVValue
from flip_rl.testing.samples import make_synthetic_sample

from .test_dynamics import randomise

pytestmark = pytest.mark.usefixtures("one_thread")

S, H, L, V, E, GRID = 32, 2, 4, 2, 16, 4


def sample(b: int = 3):
    return make_synthetic_sample(b, history=H, horizon=L, views=V, image_size=S, grid=GRID, embedding_dim=E)


def modules(action_keys=None, action_out_keys=None, dynamics_keys=None):
    torch.manual_seed(0)
    action = make_action_module(
        ActionConfig(hidden=32, enc_layers=1, dec_layers=1, heads=2),
        ActionShapes(history=H, horizon=L, views=V, embedding_dim=E, image_size=S),
        in_keys=action_keys,
        out_keys=action_out_keys,
    )
    ae = LatentAutoencoder(AutoencoderConfig(block_out_channels=[8, 8], norm_num_groups=4), S)
    dynamics = FlowConditionedVideoDiT(
        DynamicsConfig(hidden=32, depth=2, heads=2, patch_size=4, num_inference_steps=2),
        ae,
        image_size=S,
        views=V,
        history=H,
        horizon=L,
        embedding_dim=E,
        in_keys=dynamics_keys or [HISTORY_PIXELS, PRED_FLOW_POINTS, PRED_FLOW_VISIBLE, LANGUAGE_EMBEDDING],
    )
    randomise(dynamics)  # AdaLN-Zero starts at zero: without this the flow would change nothing
    value = LIVValue(ValueConfig(conv_channels=[8, 8], frame_dim=16, embed_dim=16, language_hidden=16), S, E)
    return action.eval(), dynamics.eval(), value.eval()


def test_action_dynamics_value_chain_on_synthetic_samples():
    action, dynamics, value = modules()
    chain = TensorDictSequential(action, dynamics, value)
    assert set(chain.in_keys) == {HISTORY_PIXELS, FLOW_POINTS, LANGUAGE_EMBEDDING}
    td = sample()
    torch.manual_seed(1)
    out = chain(td.clone())
    assert out[PRED_FLOW_POINTS].shape == (3, V, L, GRID * GRID, 2)
    assert out[PRED_FLOW_VISIBLE].dtype == torch.bool
    assert (
        out[PRED_FUTURE_PIXELS].shape == (3, L, V, 3, S, S) and out[PRED_FUTURE_PIXELS].dtype == torch.uint8
    )
    assert out[STATE_VALUE].shape == (3, 1) and torch.isfinite(out[STATE_VALUE]).all()
    # the dynamics module generated from the predicted flow, not the sample's true one
    default = dynamics.with_keys(in_keys=[HISTORY_PIXELS, FLOW_POINTS, FLOW_VISIBLE, LANGUAGE_EMBEDDING])
    assert default.denoiser is dynamics.denoiser and dynamics.in_keys[1] == PRED_FLOW_POINTS  # a view
    torch.manual_seed(1)  # the chain's draws again: z, then the dynamics noise
    flows = action(td.clone())
    bridged = (
        flows.clone().set(FLOW_POINTS, flows[PRED_FLOW_POINTS]).set(FLOW_VISIBLE, flows[PRED_FLOW_VISIBLE])
    )
    assert torch.equal(default(bridged)[PRED_FUTURE_PIXELS], out[PRED_FUTURE_PIXELS])
    torch.manual_seed(1)
    action(td.clone())  # the same draws, then the sample's true flow
    assert not torch.equal(default(td.clone())[PRED_FUTURE_PIXELS], out[PRED_FUTURE_PIXELS])


def test_chain_from_world_model_env_observations():
    # the env's query points (B×V×K×2) feed the action module, which writes its flow where the dynamics
    # module reads by default
    action, dynamics, value = modules(
        action_keys=[HISTORY_PIXELS, QUERY_POINTS, LANGUAGE_EMBEDDING],
        action_out_keys=[FLOW_POINTS, PRED_FLOW_SCALE, PRED_FLOW_DIRECTION, FLOW_VISIBLE],
        dynamics_keys=[HISTORY_PIXELS, FLOW_POINTS, FLOW_VISIBLE, LANGUAGE_EMBEDDING],
    )
    td = sample(2)
    obs = td.select(HISTORY_PIXELS, LANGUAGE_EMBEDDING).set(QUERY_POINTS, td[FLOW_POINTS][:, :, 0])
    out = TensorDictSequential(action, dynamics, value)(obs)
    assert torch.equal(out[FLOW_POINTS][:, :, 0], obs[QUERY_POINTS])
    assert out[PRED_FUTURE_PIXELS].shape == (2, L, V, 3, S, S)
    assert out[STATE_VALUE].shape == (2, 1)


def test_with_keys_gives_a_shared_weight_view():
    action, _, _ = modules()
    view = action.with_keys(out_keys=[FLOW_POINTS, PRED_FLOW_SCALE, PRED_FLOW_DIRECTION, FLOW_VISIBLE])
    assert view.decoder is action.decoder and action.out_keys[0] == PRED_FLOW_POINTS
    td = sample(2)
    torch.manual_seed(2)
    a = action(td.clone())[PRED_FLOW_POINTS]
    torch.manual_seed(2)
    assert torch.equal(view(td.clone())[FLOW_POINTS], a)


def test_bad_key_lists_raise():
    shapes = ActionShapes(history=H, horizon=L, views=V, embedding_dim=E)
    with pytest.raises(InputError, match="expected 3 keys"):
        FlowCVAE(ActionConfig(hidden=32), shapes, in_keys=[HISTORY_PIXELS])
    with pytest.raises(InputError, match="expected 4 keys"):
        FlowCVAE(ActionConfig(hidden=32), shapes, out_keys=[PRED_FLOW_POINTS])
