"""The place skill's execution, phase by phase (PLACE_PHASES), after a grasp skill lifted: the
place of this release (places.json, learned from the demonstrations' release segments) carries
the object above its target, in the world frame or over an object the hierarchy placed before
(found again in the wrist depth image), lowers it, opens and retreats; then control returns to
the LSTM. Each function takes the plan (`HierarchyState`) and returns the next."""

from dataclasses import replace

import numpy as np
from pydrake.math import RigidTransform

from hmlfd.motion import primitives as motion
from hmlfd.replay.skill_kit import LSTM, PLACE_PHASES, HierarchyState, Senses, SkillKit
from hmlfd.replay.wrist_depth import locate_round


def release_pose(st: HierarchyState, X_tcp: RigidTransform, p_object) -> RigidTransform:
    """The tcp pose, turned as it is now, that holds the object's origin at p_object."""
    p = np.asarray(p_object, float) + [-st.held_offset[0], -st.held_offset[1], st.hang]
    return RigidTransform(X_tcp.rotation(), p)


def place_of(kit: SkillKit, st: HierarchyState):
    """The place skill of the object the last grasp skill took (one release per grasp)."""
    return kit.places.places[st.grasps_started - 1]


def start_place(kit: SkillKit, st: HierarchyState, t: float) -> HierarchyState:
    place = place_of(kit, st)
    st = replace(st, placing=True, phase=0)
    seg, cfg = st.segment, kit.cfg
    X_tcp = kit.kin.tcp_pose(seg.q1)
    if place.frame == "world":
        X_release = release_pose(st, X_tcp, place.offset)
        X_goal, what = motion.raised(X_release, cfg.motion.approach_height), "release"
    else:  # look at where the frame's object was let go, from view_height above it
        guess = kit.placed_at(st, place.frame)
        if guess is None:
            return kit.place_failed(st, t, f"its frame, the {place.frame}, was not placed by the hierarchy")
        X_release = None
        X_goal, what = RigidTransform(X_tcp.rotation(), [guess[0], guess[1], guess[2] + cfg.view_height]), "view"
    q_goal = kit.ik(X_goal, seg.q1)
    if q_goal is None:
        return kit.place_failed(st, t, f"{what} pose {np.round(X_goal.translation(), 3).tolist()} unreachable")
    return replace(st, segment=motion.free_move(seg, q_goal, t, cfg.motion.speed_fraction), X_release=X_release,
                   events=kit.event(st, t, f"place {st.grasps_started} ({place.object}, {place.frame} frame): "
                                           "skill takes over"))


def next_place_phase(kit: SkillKit, senses: Senses, st: HierarchyState, t: float) -> HierarchyState:
    """The plan once the current phase's segment has ended; retreated, back to the LSTM."""
    seg, phase, cfg = st.segment, st.phase + 1, kit.cfg
    place = place_of(kit, st)
    if phase >= len(PLACE_PHASES):  # retreated: the LSTM goes on to the next grasp
        p = st.X_release.translation() + [st.held_offset[0], st.held_offset[1], -st.hang]
        return replace(st, mode=LSTM, phase=-1, segment=None, placing=False, holding=False, armed=False,
                       placed=st.placed + ((place.object, tuple(float(v) for v in p)),), handed_back_at=t)
    name = PLACE_PHASES[phase]
    X_tcp = kit.kin.tcp_pose(seg.q1)
    if name == "look":
        if st.X_release is not None:  # a world-frame place: nothing to look at
            return replace(st, phase=phase, segment=motion.hold(seg, 0.0, t))
        points, floor_z = senses.look(st, cfg.support_bin)
        guess = kit.placed_at(st, place.frame)
        below_held = X_tcp.translation()[2] - st.hang - 0.01  # the held object itself is not the frame
        found = locate_round(points, guess[:2], cfg.locate_reach[place.frame],
                             floor_z + cfg.locate_rise[place.frame], below_held)
        if found is None:
            return kit.place_failed(st, t, f"the {place.frame} is not in sight")
        p_frame = np.array([found[0][0], found[0][1], guess[2]])
        X_release = release_pose(st, X_tcp, p_frame + np.asarray(place.offset))
        q_above = kit.ik(motion.raised(X_release, cfg.motion.approach_height), seg.q1)
        if q_above is None:
            return kit.place_failed(st, t, f"release over the {place.frame} at "
                                           f"{np.round(X_release.translation(), 3).tolist()} unreachable")
        return replace(st, phase=phase, segment=motion.free_move(seg, q_above, t, cfg.motion.speed_fraction),
                       X_release=X_release, events=kit.event(st, t, f"place {st.grasps_started}: the {place.frame} "
                                                                     f"found at {np.round(found[0], 3).tolist()}"))
    if name == "lower":
        q_release = kit.ik(st.X_release, seg.q1)
        if q_release is None:
            return kit.place_failed(st, t, f"release pose {np.round(st.X_release.translation(), 3).tolist()} unreachable")
        return replace(st, phase=phase, segment=motion.contact_move(seg, q_release, t, cfg.motion.speed_fraction))
    if name == "open":
        return replace(st, phase=phase, segment=motion.release(seg, kit.openings[place.object], t))
    # up to lift_height, not approach_height: the LSTM's first moves after a hand-back sank
    # the open fingers onto the cup the nut had just gone into, and knocked it over (traced)
    q_above = kit.ik(motion.raised(st.X_release, cfg.motion.lift_height), seg.q1)
    if q_above is None:  # let go already: stay, and hand back to the LSTM
        q_above = seg.q1
    return replace(st, phase=phase, segment=motion.contact_move(seg, q_above, t, cfg.motion.speed_fraction))
