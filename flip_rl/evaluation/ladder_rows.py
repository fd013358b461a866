"""The rows of the acting ladder: what acts in each, and which part of the agent it isolates.

Every row acts on the same task(s) of the same LIBERO init states (the ``eval`` ones from
``eval.init_state_offset``, or the ``train`` ones: the init states the policy's training demos started
from), so the rows differ only in what acts:

    expert          the scripted expert                       the task is solvable from these states
    oracle_<v>      the <v> policy on privileged plans        the low-level policy alone
    flip_<v>        the <v> policy on world-model plans       the world model
    flip_nv_fv      flip_fv without the value                 the value module
    dp              the diffusion policy without plans        the paper's baseline
    train_state_dp  dp on its training demos' init states     whether behaviour cloning fits at all
"""

from __future__ import annotations

from dataclasses import dataclass

from flip_rl.errors import InputError

PLANNERS = ("none", "oracle", "world_model")
INIT_STATES = ("eval", "train")


@dataclass(frozen=True)
class LadderRow:
    """One row of the ladder.

    ``variant``: the policy variant that acts (``dp`` / ``f`` / ``v`` / ``fv``; None: the scripted expert);
    ``planner``: where its plans come from (``none``, ``oracle``: :mod:`flip_rl.planners.oracle`,
    ``world_model``: the beam-search planner); ``use_value``: the planner scores plans with the value;
    ``init_states``: ``eval`` or ``train`` (module docstring)."""

    name: str
    acts: str
    variant: str | None
    planner: str
    isolates: str
    use_value: bool = True
    init_states: str = "eval"

    def __post_init__(self) -> None:
        if self.planner not in PLANNERS or self.init_states not in INIT_STATES:
            raise InputError(
                f"ladder row {self.name!r}: planner {self.planner!r} / init_states {self.init_states!r}"
            )


def _policy_rows(planner: str, prefix: str, plans: str, isolates: str) -> list[LadderRow]:
    return [
        LadderRow(f"{prefix}_{v}", f"the {v} policy on {plans}", v, planner, isolates)
        for v in ("f", "v", "fv")
    ]


# in the order of the ladder's table
LADDER_ROWS: dict[str, LadderRow] = {
    row.name: row
    for row in (
        LadderRow("expert", "the scripted expert", None, "none", "the task is solvable from these states"),
        *_policy_rows("oracle", "oracle", "privileged (oracle) plans", "the low-level policy alone"),
        *_policy_rows("world_model", "flip", "world-model plans", "the world model"),
        LadderRow(
            "flip_nv_fv",
            "the fv policy on world-model plans chosen without the value",
            "fv",
            "world_model",
            "the value module",
            use_value=False,
        ),
        LadderRow("dp", "the diffusion policy without plans", "dp", "none", "the paper's baseline"),
        LadderRow(
            "train_state_dp",
            "the dp policy on its training demos' init states",
            "dp",
            "none",
            "whether behaviour cloning fits at all",
            init_states="train",
        ),
    )
}


def get_row(name: str) -> LadderRow:
    """The row called ``name``; an unknown name raises :class:`InputError` listing the known ones."""
    if name not in LADDER_ROWS:
        raise InputError(f"unknown ladder row {name!r}; expected some of {list(LADDER_ROWS)}")
    return LADDER_ROWS[name]


def ordered_rows(names: list[str]) -> list[LadderRow]:
    """The rows called ``names`` (each known, see :func:`get_row`), once each, in the ladder's order."""
    wanted = {get_row(n).name for n in names}
    return [row for name, row in LADDER_ROWS.items() if name in wanted]


def row_variants(rows: list[LadderRow]) -> list[str]:
    """The policy variants ``rows`` need (one policy each), in the order of their first row."""
    out: list[str] = []
    for row in rows:
        if row.variant is not None and row.variant not in out:
            out.append(row.variant)
    return out
