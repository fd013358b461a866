"""Algorithm 1 as written: a literal loop over env rows, beams and candidates, one module call each.

The reference the batched :class:`~flip_rl.planners.beam_search.BeamSearchPlanner` is checked and
benchmarked against. Same seeds per (call, step, row, candidate), same choice and replace rules, so for
batch-invariant modules both return the same plan; each candidate is one ``propose`` call and one
``env.step`` of a single row.
"""

from __future__ import annotations

import torch
from tensordict import TensorDict

from flip_rl.data.schema import HISTORY_PIXELS, LANGUAGE_EMBEDDING
from flip_rl.planners.beam_search import (
    BEAM_KEYS,
    PLAN_FLOW,
    PLAN_FLOWS,
    PLAN_RETURN,
    PLAN_VALUES,
    PLAN_VIDEO,
    PLAN_VIDEOS,
    BeamSearchPlanner,
    replacement_sources,
)
from flip_rl.planners.seeds import ACTION_STREAM, DYNAMICS_STREAM
from flip_rl.planners.world_model import generators_from_seeds
from flip_rl.planners.world_model_env import CLIP_PIXELS, QUERY_POINTS, REWARD, SEED


class LoopBeamSearchPlanner(BeamSearchPlanner):
    """Beam search with one module call per candidate (slow reference; same interface and output)."""

    def _search(self, start: TensorDict, call: int) -> TensorDict:
        cfg, env, wm = self.config, self.env, self.world_model
        n, nb_, a = start.shape[0], cfg.beams, cfg.candidates
        nan = float("nan")
        # beam state, as plain Python lists: state[i][b] = dict(obs, ret, flows, clips, values)
        state = [
            [
                {
                    "obs": start[i : i + 1].clone(),
                    "ret": torch.zeros(()),
                    "flows": [],
                    "clips": [],
                    "values": [],
                }
                for _ in range(nb_)
            ]
            for i in range(n)
        ]
        self.trace = []
        for t in range(cfg.steps):
            seeds_a = self.seeds.candidates(call, t, n * nb_, a, ACTION_STREAM)
            seeds_d = self.seeds.candidates(call, t, n * nb_, a, DYNAMICS_STREAM)
            rewards = torch.full((n * nb_, a), nan)
            for i in range(n):
                for b in range(nb_):
                    beam, r = state[i][b], i * nb_ + b
                    cands = []
                    for c in range(a):
                        obs = beam["obs"]
                        flow = wm.propose(
                            obs.get(HISTORY_PIXELS),
                            obs.get(QUERY_POINTS),
                            obs.get(LANGUAGE_EMBEDDING),
                            1,
                            generators_from_seeds(seeds_a[r, c : c + 1], wm.device),
                        )[:, 0]
                        td = obs.select(*BEAM_KEYS).clone()
                        td.set(env.flow_key, flow)
                        td.set(SEED, seeds_d[r, c : c + 1])
                        nxt = env.step(td).get("next")
                        value = float(nxt.get(REWARD)[0, 0]) if cfg.use_value else nan
                        rewards[r, c] = value
                        cands.append((flow, nxt))
                    beam["cands"] = cands
            choice = self._choose(rewards, call, t)
            for i in range(n):
                for b in range(nb_):
                    beam, r = state[i][b], i * nb_ + b
                    c = int(choice[r])
                    flow, nxt = beam.pop("cands")[c]
                    beam["obs"] = nxt.select(*BEAM_KEYS)
                    beam["ret"] = beam["ret"] + cfg.gamma**t * rewards[r, c]
                    beam["flows"].append(flow[0])
                    beam["clips"].append(nxt.get(CLIP_PIXELS)[0])
                    beam["values"].append(float(rewards[r, c]))
            returns = torch.stack([torch.stack([beam["ret"] for beam in row]) for row in state])
            step_trace = {"reward": rewards, "choice": choice, "returns": returns.reshape(-1)}
            if cfg.use_value and nb_ > 1 and (t + 1) % cfg.replace_every == 0:
                src = replacement_sources(returns)
                for i in range(n):
                    old = state[i]
                    state[i] = [_copy_beam(old[int(src[i, b])]) for b in range(nb_)]
                step_trace["source"] = src
            self.trace.append(step_trace)
        returns = torch.stack([torch.stack([beam["ret"] for beam in row]) for row in state])
        best = self._final_beam(returns, call)
        chosen = [state[i][int(best[i])] for i in range(n)]
        flows = torch.stack([torch.stack(beam["flows"]) for beam in chosen])
        clips = torch.stack([torch.stack(beam["clips"]) for beam in chosen])
        return TensorDict(
            {
                PLAN_FLOW: flows[:, 0],
                PLAN_FLOWS: flows,
                PLAN_VIDEO: clips[:, 0],
                PLAN_VIDEOS: clips,
                PLAN_VALUES: torch.tensor([beam["values"] for beam in chosen], dtype=torch.float32),
                PLAN_RETURN: torch.stack([beam["ret"] for beam in chosen]),
            },
            batch_size=[n],
        )


def _copy_beam(beam: dict) -> dict:
    return {
        "obs": beam["obs"],
        "ret": beam["ret"],
        "flows": list(beam["flows"]),
        "clips": list(beam["clips"]),
        "values": list(beam["values"]),
    }
