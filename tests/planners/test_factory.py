import pytest

from flip_rl.errors import InputError
from flip_rl.planners.factory import WorldShapes, load_world_model


def test_shapes_from_store_meta():
    meta = {"image_size": 64, "views": ["agentview", "eye"], "grid": 8, "horizon": 8, "embedding_dim": 384}
    assert WorldShapes.from_store_meta(meta, history=2) == WorldShapes(2, 2, 64, 8, 64, 384)
    with pytest.raises(InputError, match="grid"):
        WorldShapes.from_store_meta({k: v for k, v in meta.items() if k != "grid"}, history=2)


def test_load_world_model_names_the_missing_module(tmp_path):
    (tmp_path / "action").mkdir()
    pytest.importorskip("flip_rl.trainers.dynamics")
    with pytest.raises(InputError, match="no dynamics/"):
        load_world_model(tmp_path)
