"""DataSpec: a store's data shapes read once from its meta; the trainers' and planners' shapes derive from it."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from flip_rl.data.schema import ACTION, FLOW_POINTS, HISTORY_PIXELS, HISTORY_PROPRIO, LANGUAGE_EMBEDDING
from flip_rl.data.spec import DataSpec
from flip_rl.errors import InputError
from flip_rl.testing.stores import write_synthetic_store

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    return write_synthetic_store(
        tmp_path_factory.mktemp("store") / "s",
        tasks=2,
        episodes_per_task=2,
        length=8,
        image_size=32,
        views=2,
        grid=4,
        horizon=4,
        proprio_dim=9,
        history=3,
    )


def test_fields_equal_the_store_meta(store) -> None:
    spec = DataSpec.from_store(store, history=2)
    meta = store.meta
    assert spec.image_size == meta["image_size"] == 32
    assert spec.views == len(meta["views"]) == 2 and spec.view_names == tuple(meta["views"])
    assert spec.history == 2
    assert spec.horizon == meta["horizon"] and spec.grid == meta["grid"]
    assert spec.num_points == meta["num_points"] == meta["grid"] ** 2
    assert spec.embedding_dim == meta["embedding_dim"] == store.language_table.shape[-1]
    assert spec.proprio_dim == meta["proprio_dim"] == 9
    assert DataSpec.from_store(store).history == store.history == 3  # the h it was opened for
    assert DataSpec.from_store(store.path, history=2) == spec  # the path of a store reads the same


def test_fields_equal_a_sampled_batch(store) -> None:
    spec = DataSpec.from_store(store)
    batch = store.sample(2, split="train", generator=torch.Generator().manual_seed(0))
    assert batch[HISTORY_PIXELS].shape[1:] == (spec.history, spec.views, 3, spec.image_size, spec.image_size)
    assert batch[FLOW_POINTS].shape[1:] == (spec.views, spec.horizon, spec.num_points, 2)
    assert batch[LANGUAGE_EMBEDDING].shape[-1] == spec.embedding_dim
    assert batch[HISTORY_PROPRIO].shape[-1] == spec.proprio_dim
    assert batch[ACTION].shape[-1] == spec.action_dim


def test_frozen(store) -> None:
    spec = DataSpec.from_store(store)
    with pytest.raises(dataclasses.FrozenInstanceError):
        spec.image_size = 64  # type: ignore[misc]


@pytest.mark.parametrize("field", ["image_size", "views", "grid", "horizon", "embedding_dim"])
def test_a_missing_field_is_named(store, field: str) -> None:
    meta = {k: v for k, v in store.meta.items() if k != field}
    with pytest.raises(InputError, match=field):
        DataSpec.from_meta(meta, history=2)


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("image_size", 0),
        ("image_size", [32, 16]),
        ("views", []),
        ("grid", "4"),
        ("horizon", 2.5),
        ("embedding_dim", None),
        ("num_points", 15),
        ("proprio_dim", True),
    ],
)
def test_a_malformed_field_is_named(store, field: str, value) -> None:
    with pytest.raises(InputError, match=field):
        DataSpec.from_meta({**store.meta, field: value}, history=2)


def test_errors_name_the_store(store, tmp_path) -> None:
    with pytest.raises(InputError, match="history"):
        DataSpec.from_store(store, history=0)
    with pytest.raises(InputError, match="no store.json"):
        DataSpec.from_store(tmp_path / "nothing")
    with pytest.raises(InputError, match="give the history"):
        DataSpec.from_store(type("StoreLike", (), {"meta": store.meta})())


def test_a_view_count_and_square_size_list(store) -> None:
    meta = {**store.meta, "views": 2, "image_size": [32, 32]}
    spec = DataSpec.from_meta(meta, history=2)
    assert (spec.views, spec.view_names, spec.image_size) == (2, (), 32)
    assert DataSpec.from_meta({**store.meta, "proprio_dim": None}, history=2).proprio_dim is None


def test_the_trainers_and_planners_shapes_agree_with_the_spec(store) -> None:
    from flip_rl.planners.factory import WorldShapes
    from flip_rl.trainers.action import action_shapes

    spec = DataSpec.from_store(store)
    batch = store.sample(1, split="train")
    pixels, points = batch[HISTORY_PIXELS], batch[FLOW_POINTS]
    shapes = action_shapes(spec)  # what the action trainer builds its module for
    assert (shapes.history, shapes.horizon, shapes.views, shapes.embedding_dim, shapes.image_size) == (
        pixels.shape[1],
        points.shape[2],
        points.shape[1],
        batch[LANGUAGE_EMBEDDING].shape[-1],
        pixels.shape[-1],
    )
    world = WorldShapes.from_spec(spec)
    assert dataclasses.asdict(world) == {
        k: getattr(spec, k)
        for k in ("history", "views", "image_size", "horizon", "num_points", "embedding_dim")
    }


def test_an_episode_store_without_flows(store) -> None:
    meta = {k: v for k, v in store.meta.items() if k not in ("grid", "horizon", "num_points")}
    with pytest.raises(InputError, match="grid"):
        DataSpec.from_meta(meta, history=2)
    spec = DataSpec.from_meta(meta, history=2, flows=False)
    assert (spec.grid, spec.horizon, spec.num_points) == (None, None, None)
    assert (spec.image_size, spec.embedding_dim) == (32, store.meta["embedding_dim"])
    with pytest.raises(InputError, match="horizon"):  # flow fields present are still checked
        DataSpec.from_meta({**meta, "grid": 4}, history=2, flows=False)


def test_the_spec_of_a_policy_is_read_back_from_its_saved_dims(store) -> None:
    """DataSpec.from_policy_dims inverts PolicyDims.from_spec (less the view names, which dims do not
    keep), so code holding only a trained policy derives its world-model shapes from the one spec."""
    from flip_rl.modules.policy import PolicyDims
    from flip_rl.planners.factory import WorldShapes

    spec = DataSpec.from_store(store)
    dims = PolicyDims.from_spec(spec, action_horizon=8)
    back = DataSpec.from_policy_dims(dims)
    assert back == dataclasses.replace(spec, view_names=())
    assert PolicyDims.from_spec(back, action_horizon=8) == dims
    assert WorldShapes.from_spec(back) == WorldShapes.from_spec(spec)
    with pytest.raises(InputError, match=r"policy x: num_points=15; expected a square"):
        DataSpec.from_policy_dims(dataclasses.replace(dims, num_points=15), "policy x")
    with pytest.raises(InputError, match=r"policy dims: image_size=0"):
        DataSpec.from_policy_dims(dataclasses.replace(dims, image_size=0))
    with pytest.raises(InputError, match=r"policy dims: dict has no 'history'"):
        DataSpec.from_policy_dims({})
