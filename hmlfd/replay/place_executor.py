"""The place skill's execution, phase by phase (PLACE_PHASES), after a grasp skill lifted: the
learned place (places.json) carries the object above its target, in the world frame or over an
object or landmark found in the wrist depth image (where the hierarchy believes it is, else
where it stood in the demonstrations at this release, else where it started), lowers it, opens
and retreats; then the controller decides again. A frame found elsewhere than believed (someone
moved it) makes the controller decide again there: where the place may no longer be done (its
preconditions gone), the object is set down where it was taken instead. After a retreat, what
should lie in the object let go is checked in the depth image. Each function takes the plan
(`HierarchyState`) and returns the next."""

from dataclasses import replace

import numpy as np
from pydrake.math import RigidTransform

from hmlfd.learning.places import WORLD
from hmlfd.motion import primitives as motion
from hmlfd.replay.grasp_executor import missing_inside
from hmlfd.replay.skill_kit import SAME_GUESS, PLACE_PHASES, SKILL, HierarchyState, Senses, SkillKit
from hmlfd.replay.task_controller import SET_DOWN, decide
from hmlfd.replay.wrist_depth import find, locate
from hmlfd.world.task import load_shape

# m (x, y) of the tcp beside a prior guess of where the frame is, one look each: towards the
# robot first (the nearest to reach), then to either side
PRIOR_LOOK_OFFSETS = ((-0.2, 0.0), (0.0, 0.2), (0.0, -0.2))
BELIEVED_LOOK_OFFSETS = ((-0.1, 0.0), (0.0, 0.1))


def release_pose(st: HierarchyState, X_tcp: RigidTransform, p_object) -> RigidTransform:
    """The tcp pose, turned as it is now, that holds the object's origin at p_object."""
    p = np.asarray(p_object, float) + [-st.held_offset[0], -st.held_offset[1], st.hang]
    return RigidTransform(X_tcp.rotation(), p)


def frame_guesses(kit: SkillKit, st: HierarchyState) -> list[tuple[np.ndarray, float, bool, tuple]]:
    """[(xyz, reach, believed, tcp offset)] where the place's frame is looked for, in order: where
    the hierarchy believes it is (from view_height, BELIEVED_LOOK_OFFSETS beside it); where it
    stood in the demonstrations at this release, then where it started in them (as far off as
    `kit.prior_reach` says; from search_height, PRIOR_LOOK_OFFSETS beside it). Never
    from straight above: there the held object hides a cone of about 0.3 rad around the camera's
    axis, where the frame most likely is (measured: a nut held over the cup hid it)."""
    place = kit.places.places[st.place]
    guesses = []
    believed = st.beliefs.position(place.frame, st.held)
    if believed is not None:
        guesses += [(believed, kit.reach(place.frame), True, offset) for offset in BELIEVED_LOOK_OFFSETS]
    for prior, spread in ((place.frame_at, place.frame_spread),
                          (kit.places.start.get(place.frame), kit.places.start_spread.get(place.frame, 0.0))):
        if prior is not None and all(np.linalg.norm(np.asarray(prior)[:2] - g[0][:2]) > SAME_GUESS for g in guesses):
            guesses += [(np.asarray(prior, float), kit.prior_reach(place.frame, spread), False, offset)
                        for offset in PRIOR_LOOK_OFFSETS]
    return guesses


def start_place(kit: SkillKit, senses: Senses, st: HierarchyState, place: int, t: float) -> HierarchyState:
    st = replace(st, mode=SKILL, placing=True, phase=0, look=0, place=place, frame_xyz=None).tried(f"place {place}")
    p = kit.places.places[place]
    seg, cfg = st.segment, kit.cfg
    X_tcp = kit.kin.tcp_pose(seg.q1)
    believed = None if p.frame == WORLD else st.beliefs.position(p.frame, st.held)
    frame_xyz, how = None, ""
    if p.frame == WORLD:
        X_release = release_pose(st, X_tcp, p.offset)
        X_goal, what = motion.raised(X_release, cfg.motion.approach_height), "release"
    elif senses.blinded_by(kit.model(p.object), st.hang):  # nothing to see past the held object: go by the belief
        if believed is None:
            return kit.place_failed(st, t, f"the {p.object} hides the view, and where the {p.frame} is is not known")
        frame_xyz, how = tuple(believed), f", where the {p.frame} was seen (the {p.object} hides the view)"
        X_release = release_pose(st, X_tcp, believed + np.asarray(p.offset))
        X_goal, what = motion.raised(X_release, cfg.motion.approach_height), "release"
    else:
        X_release = None
        X_goal, what = _look_pose(kit, st, X_tcp, 0), "look"
        if X_goal is None:
            return kit.place_failed(st, t, f"nowhere to look for the {p.frame}")
    q_goal = kit.ik(X_goal, seg.q1)
    if q_goal is None:
        return kit.place_failed(st, t, f"{what} pose {np.round(X_goal.translation(), 3).tolist()} unreachable")
    return replace(st, segment=motion.free_move(seg, q_goal, t, cfg.motion.speed_fraction), X_release=X_release,
                   frame_xyz=frame_xyz,
                   events=kit.event(st, t, f"place {place + 1} ({p.object}, {p.frame} frame): skill takes over{how}"))


def taken_from(st: HierarchyState) -> np.ndarray:
    """World xyz of the held object's origin where the grasp took it."""
    return st.X_grasp.translation() + [st.held_offset[0], st.held_offset[1], -st.hang]


def start_set_down(kit: SkillKit, st: HierarchyState, t: float, why: str) -> HierarchyState:
    """The held object back where the grasp took it, the grasp undone (above it, lower, open,
    retreat): the controller has no place it may go to now."""
    st = replace(st, mode=SKILL, placing=True, setting_down=True, look=0, frame_xyz=None).tried(SET_DOWN)
    q_above = kit.ik(motion.raised(st.X_grasp, kit.cfg.motion.approach_height), st.segment.q1)
    if q_above is None:
        return kit.place_failed(st, t, f"setting the {st.held} down: above where it was taken, "
                                       f"{np.round(st.X_grasp.translation(), 3).tolist()}, unreachable")
    return replace(st, phase=PLACE_PHASES.index("look"), X_release=st.X_grasp,
                   segment=motion.free_move(st.segment, q_above, t, kit.cfg.motion.speed_fraction),
                   events=kit.event(st, t, f"{SET_DOWN}: the {st.held} back where it was taken ({why})"))


def _look_pose(kit: SkillKit, st: HierarchyState, X_tcp: RigidTransform, k: int):
    """The tcp pose of the k-th look at the frame: view_height above a believed one, search_height
    above a prior (it may be farther off), or None past the last guess."""
    guesses = frame_guesses(kit, st)
    if k >= len(guesses):
        return None
    xyz, _, believed, offset = guesses[k]
    height = kit.cfg.view_height if believed else kit.cfg.search_height
    top = xyz[2] + load_shape(kit.model(kit.places.places[st.place].frame)).height
    return RigidTransform(X_tcp.rotation(), [xyz[0] + offset[0], xyz[1] + offset[1],
                                             max(xyz[2] + height, top + st.hang + 0.05)])


def next_place_phase(kit: SkillKit, senses: Senses, st: HierarchyState, t: float, learned: bool) -> HierarchyState:
    """The plan once the current phase's segment has ended; retreated, idle (the controller
    decides again)."""
    seg, phase, cfg = st.segment, st.phase + 1, kit.cfg
    place = kit.places.places[st.place]
    obj = place.object
    if learned and phase <= PLACE_PHASES.index("open") and senses.empty:  # not opened yet: the fingers hold nothing
        return kit.idle(st, t, f"place {st.place + 1} ({obj}): the fingers closed on nothing, the {obj} is lost",
                        held=None, beliefs=st.beliefs.at(obj, None))
    if phase >= len(PLACE_PHASES):  # retreated
        if st.setting_down:
            return kit.idle(st, t, f"{SET_DOWN}: the {obj} let go", held=None, beliefs=st.beliefs.at(obj, taken_from(st)))
        p_frame = np.zeros(3) if place.frame == WORLD else np.asarray(st.frame_xyz)
        rest = p_frame + np.asarray(place.settled)
        beliefs = (st.beliefs.put_in(obj, place.frame, place.settled) if place.frame in kit.places.rest_height
                   else st.beliefs.at(obj, rest))
        message = f"place {st.place + 1} ({obj}): let go"
        # what was carried in it may have been taken out on the way (the held object hid it)
        at = beliefs.position(obj)
        if learned and at is not None and (gone := missing_inside(
                kit, replace(st, beliefs=beliefs), senses.seen_points(), obj, at[:2], at[2] - kit.rest_height(obj))):
            beliefs = beliefs.lost(gone)
            message += f"; the {', '.join(gone)} no longer in it"
        return kit.idle(st, t, message, held=None, beliefs=beliefs)
    name = PLACE_PHASES[phase]
    X_tcp = kit.kin.tcp_pose(seg.q1)
    if name == "look":
        if st.X_release is not None:  # a world-frame place, or one going by the belief: nothing to look at
            return replace(st, phase=phase, segment=motion.hold(seg, 0.0, t))
        points = senses.seen_points()
        xyz, reach, believed, _ = frame_guesses(kit, st)[st.look]
        below_held = X_tcp.translation()[2] - st.hang - 0.01  # the held object itself is not the frame
        # on its believed base; where only a prior says where it is, among what rises there, by its shape
        found = (locate if believed else find)(points, kit.model(place.frame), xyz[:2], xyz[2], reach, below_held)
        if found is None:
            X_next = _look_pose(kit, st, X_tcp, st.look + 1)
            q_next = None if X_next is None else kit.ik(X_next, seg.q1)
            if q_next is None:
                beliefs = st.beliefs.at(place.frame, None)
                return kit.place_failed(replace(st, beliefs=beliefs), t, f"the {place.frame} is not in sight")
            # look from the next guess: this phase again
            return replace(st, phase=phase - 1, look=st.look + 1,
                           segment=motion.free_move(seg, q_next, t, cfg.motion.speed_fraction),
                           events=kit.event(st, t, f"place {st.place + 1}: no {place.frame} at "
                                                   f"{np.round(xyz[:2], 3).tolist()}, looking elsewhere"))
        shape = load_shape(kit.model(place.frame))
        p_frame = np.array([found[0][0], found[0][1], found[1] - shape.height])
        X_release = release_pose(st, X_tcp, p_frame + np.asarray(place.offset))
        q_above = kit.ik(motion.raised(X_release, cfg.motion.approach_height), seg.q1)
        if q_above is None:
            return kit.place_failed(st, t, f"release over the {place.frame} at "
                                           f"{np.round(X_release.translation(), 3).tolist()} unreachable")
        beliefs = st.beliefs if place.frame in kit.places.rest_height and st.beliefs.carrier(place.frame) \
            else st.beliefs.at(place.frame, p_frame)
        if learned and not believed:  # not where it was believed to be: may it still go there?
            label = decide(kit.places, beliefs, st.held)
            if label != f"place {st.place}":
                return start_set_down(kit, replace(st, beliefs=beliefs), t, f"the {place.frame} found at "
                                      f"{np.round(found[0], 3).tolist()}: decided {label}")
        return replace(st, phase=phase, segment=motion.free_move(seg, q_above, t, cfg.motion.speed_fraction),
                       X_release=X_release, frame_xyz=tuple(p_frame), beliefs=beliefs,
                       events=kit.event(st, t, f"place {st.place + 1}: the {place.frame} found at "
                                               f"{np.round(found[0], 3).tolist()}"))
    if name == "lower":
        q_release = kit.ik(st.X_release, seg.q1)
        if q_release is None:
            return kit.place_failed(st, t, f"release pose {np.round(st.X_release.translation(), 3).tolist()} unreachable")
        return replace(st, phase=phase, segment=motion.contact_move(seg, q_release, t, cfg.motion.speed_fraction))
    if name == "open":
        return replace(st, phase=phase, segment=motion.release(seg, kit.openings[kit.model(obj)], t))
    # up to lift_height, not approach_height: moving off low after a release sank the open
    # fingers onto the cup the nut had just gone into, and knocked it over (traced)
    q_above = kit.ik(motion.raised(st.X_release, cfg.motion.lift_height), seg.q1)
    if q_above is None:  # let go already: stay
        q_above = seg.q1
    return replace(st, phase=phase, segment=motion.contact_move(seg, q_above, t, cfg.motion.speed_fraction))
