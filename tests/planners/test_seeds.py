import torch

from flip_rl.planners.seeds import ACTION_STREAM, DYNAMICS_STREAM, PlanSeeds


def test_seeds_are_deterministic_and_distinct():
    s = PlanSeeds(0)
    a = s.candidates(0, 0, 4, 3, ACTION_STREAM)
    assert a.shape == (4, 3) and a.dtype == torch.int64 and (a >= 0).all()
    assert torch.equal(a, PlanSeeds(0).candidates(0, 0, 4, 3, ACTION_STREAM))
    others = [
        s.candidates(0, 0, 4, 3, DYNAMICS_STREAM),
        s.candidates(1, 0, 4, 3, ACTION_STREAM),
        s.candidates(0, 1, 4, 3, ACTION_STREAM),
        PlanSeeds(1).candidates(0, 0, 4, 3, ACTION_STREAM),
    ]
    every = torch.cat([a.flatten()] + [o.flatten() for o in others])
    assert every.unique().numel() == every.numel()
    # a sub-block has the same seeds as the whole: rows do not depend on how many there are
    assert torch.equal(s.candidates(0, 0, 2, 3, ACTION_STREAM), a[:2])
