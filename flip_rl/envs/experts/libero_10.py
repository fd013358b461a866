"""Plans for the ten LIBERO-10 (LIBERO-LONG) tasks, composed from skills and read from the scene."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from functools import partial

import numpy as np

from flip_rl.envs.experts.controller import reachable_yaw, rot_z
from flip_rl.envs.experts.door import close_door
from flip_rl.envs.experts.drawer import close_drawer
from flip_rl.envs.experts.grasps import body_axis_grasp, bowl_rim_grasp, box_grasp, mug_rim_grasp
from flip_rl.envs.experts.knob import turn_knob
from flip_rl.envs.experts.motion import Actions, Motion
from flip_rl.envs.experts.pick_place import pick_and_place
from flip_rl.envs.experts.placements import into_region, onto_object, onto_site
from flip_rl.envs.experts.plan_expert import PlanExpert
from flip_rl.envs.experts.scene import Scene
from flip_rl.envs.experts.side_entry import put_through_opening

Run = Callable[[Motion], Actions]


@dataclass(frozen=True)
class Skill:
    """One step of a task's plan: ``run`` drives the motion; ``done`` (None: never) says from the scene that
    the step is achieved already, and the expert then skips it when its turn comes (an expert restarted
    mid-task, e.g. the oracle planner's, does not redo what the scene shows done)."""

    run: Run
    done: Callable[[Scene], bool] | None = None


def placed(name: str) -> Callable[[Scene], bool]:
    """Done test of a skill that puts ``name`` somewhere: the task's goal about it holds and it is released."""
    return lambda s: s.goal_met(name) and not s.holds(name)


class SkillSequenceExpert(PlanExpert):
    """Runs ``skills`` one after the other, skipping those the scene shows done when their turn comes."""

    def __init__(self, task_name: str, skills: list[Skill | Run]):
        super().__init__(task_name)
        self.skills = [s if isinstance(s, Skill) else Skill(s) for s in skills]

    def plan(self) -> Actions:
        for skill in self.skills:
            if skill.done is not None and skill.done(self.scene):
                continue
            yield from skill.run(self.motion)


def put_in(
    name: str,
    region: str,
    offset_xy=(0.0, 0.0),
    grasp=box_grasp,
    exclude=(),
    palm_above_rim: bool = True,
    spread: tuple[float, float] | None = None,
) -> Skill:
    off = np.asarray(offset_xy, dtype=np.float64)

    def placement(s):
        return into_region(s, region, off, palm_above_rim=palm_above_rim, held=name, spread=spread)

    return Skill(lambda m: pick_and_place(m, name, placement, grasp, exclude), placed(name))


def put_on(name: str, support: str, grasp=box_grasp, exclude=()) -> Skill:
    return Skill(
        lambda m: pick_and_place(m, name, lambda s: onto_object(s, support), grasp, exclude), placed(name)
    )


def put_on_site(name: str, site: str, offset_xy=(0.0, 0.0), grasp=box_grasp, exclude=()) -> Skill:
    off = np.asarray(offset_xy, dtype=np.float64)
    return Skill(
        lambda m: pick_and_place(m, name, lambda s: onto_site(s, site, off), grasp, exclude), placed(name)
    )


def put_in_centred(name: str, region: str, grasp=box_grasp) -> Skill:
    """Into a region that fits the object closely (the caddy's back compartment, 5.6 × 12.4 cm, for
    the 2.9 × 11 cm book): its *box centre*, not its body origin, goes to the region's centre.

    The book's origin sits 1.2 cm from its box centre along its long side; aimed at the centre, the
    origin pushed the book's end against the compartment's wall during the descent (init states 40,
    47). The shift is the held object's centre-to-origin vector turned by the yaw ``place`` will turn
    the hand by. The carry also clears the container: left out of the travel height, the caddy's rim
    (6 mm above the hanging book) caught the book on the way and turned it in the grasp (init 15).
    """

    def skill(m: Motion) -> Actions:
        def placement(s):
            target = into_region(s, region, held=name)
            box = s.box(name)
            (narrow_yaw, _), _ = box.horizontal_axes()
            aligned = narrow_yaw if target.align_yaw is None else target.align_yaw
            turn = reachable_yaw(m.yaw + (aligned - narrow_yaw), near=m.yaw) - m.yaw
            origin_from_centre = (s.pos(name) - box.center)[:2]
            target.origin_xy = target.origin_xy + rot_z(turn)[:2, :2] @ origin_from_centre
            return target

        yield from pick_and_place(m, name, placement, grasp)

    return Skill(skill, placed(name))


BASKET = "basket_1_contain_region"
# two objects in the basket: the first towards one corner, the second as far from it as the fingers
# (closing along y, inside the rim) allow
FIRST_IN_BASKET = (-0.03, -0.018)
BASKET_SPREAD = (0.032, 0.018)
# grasped near the top, cans hang low: released with the palm above the basket rim they drop little
CAN_GRASP = partial(box_grasp, depth=0.025)
BOOK_GRASP = partial(box_grasp, avoid=False)
# the moka pot (8.2 cm) is wider than the open gripper: grasped near its narrower top (a weak attempt)
MOKA_GRASP = body_axis_grasp
COOK = "flat_stove_1_cook_region"
STOVE_ON = 0.5  # LIBERO's FlatStove.turn_on: knob qpos >= 0.5 rad


def _task_skills() -> dict[int, list[Skill]]:
    return {
        0: [
            put_in("alphabet_soup_1", BASKET, FIRST_IN_BASKET, CAN_GRASP),
            put_in("tomato_sauce_1", BASKET, (0.03, 0.018), CAN_GRASP, spread=BASKET_SPREAD),
        ],
        1: [
            put_in("cream_cheese_1", BASKET, FIRST_IN_BASKET),
            put_in("butter_1", BASKET, (0.03, 0.018), spread=BASKET_SPREAD),
        ],
        4: [
            put_on("porcelain_mug_1", "plate_1", grasp=mug_rim_grasp),
            put_on("white_yellow_mug_1", "plate_2", grasp=mug_rim_grasp),
        ],
        5: [put_in_centred("black_book_1", "desk_caddy_1_back_contain_region", BOOK_GRASP)],
        6: [
            put_on("porcelain_mug_1", "plate_1", grasp=mug_rim_grasp),
            put_on_site("chocolate_pudding_1", "living_room_table_plate_right_region"),
        ],
        2: [
            lambda m: turn_knob(m, "flat_stove_1_button", until=STOVE_ON),
            put_on_site("moka_pot_1", COOK, grasp=MOKA_GRASP),
        ],
        3: [
            put_in(
                "akita_black_bowl_1",
                "white_cabinet_1_bottom_region",
                # centred on the drawer's exposed part (between its front wall and the cabinet): further
                # out, the bowl tilts on the front wall and jams under the drawer above when closing
                (0.0, -0.012),
                grasp=bowl_rim_grasp,
                exclude=("white_cabinet_1", "wine_rack_1"),
                palm_above_rim=False,
            ),
            lambda m: close_drawer(m, "white_cabinet_1_bottom_level"),
        ],
        8: [
            put_on_site("moka_pot_1", COOK, (-0.035, -0.055), grasp=MOKA_GRASP),
            put_on_site("moka_pot_2", COOK, (0.035, 0.055), grasp=MOKA_GRASP),
        ],
        9: [
            # through the open front (the microwave's ceiling is too low for the hand): by the handle,
            # centred on the cavity (the region is wider than it), pushed in past the closing door
            put_through_opening(
                "white_yellow_mug_1",
                "microwave_1_heating_region",
                offset_xy=(-0.035, 0.0),
                must_clear=-0.01,
                exclude=("microwave_1",),
            ),
            lambda m: close_door(m, "microwave_1_microjoint"),
        ],
        7: [
            put_in("alphabet_soup_1", BASKET, FIRST_IN_BASKET, CAN_GRASP),
            put_in("cream_cheese_1", BASKET, (0.03, 0.018), spread=BASKET_SPREAD),
        ],
    }


def libero_10_expert(task_id: int, task_name: str) -> PlanExpert:
    """The expert for LIBERO-10 task ``task_id``."""
    skills = _task_skills()
    if task_id not in skills:
        raise NotImplementedError(f"no scripted expert for libero_10 task {task_id} yet")
    return SkillSequenceExpert(task_name, skills[task_id])
