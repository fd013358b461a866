import pytest

from flip_rl.data.spec import DataSpec
from flip_rl.errors import InputError
from flip_rl.planners.factory import WorldShapes, load_world_model


def test_shapes_from_spec():
    meta = {"image_size": 64, "views": ["agentview", "eye"], "grid": 8, "horizon": 8, "embedding_dim": 384}
    assert WorldShapes.from_spec(DataSpec.from_meta(meta, 2)) == WorldShapes(2, 2, 64, 8, 64, 384)
    with pytest.raises(InputError, match="grid"):
        WorldShapes.from_spec(DataSpec.from_meta({k: v for k, v in meta.items() if k != "grid"}, 2))


def test_shapes_from_spec_of_a_store(tmp_path):
    from flip_rl.testing.stores import write_synthetic_store

    store = write_synthetic_store(tmp_path / "s", tasks=1, episodes_per_task=1, views=2, grid=3, horizon=5)
    shapes = WorldShapes.from_spec(DataSpec.from_store(store, history=2))
    assert shapes == WorldShapes(history=2, views=2, image_size=32, horizon=5, num_points=9, embedding_dim=16)


def test_load_world_model_names_the_missing_module(tmp_path):
    (tmp_path / "action").mkdir()
    pytest.importorskip("flip_rl.trainers.dynamics")
    with pytest.raises(InputError, match="no dynamics/"):
        load_world_model(tmp_path)
