"""The grasp skill's execution, phase by phase (SKILL_PHASES): search from search_height over
where the object should be, look again from view_height over the best grasp found, then
approach, descend, close and lift through IK. Each function takes the plan (`HierarchyState`)
and returns the next; the switch keeps it in its context."""

from dataclasses import replace

import numpy as np
from pydrake.math import RigidTransform, RollPitchYaw, RotationMatrix

from hmlfd.motion import primitives as motion
from hmlfd.replay.place_executor import start_place
from hmlfd.replay.skill_kit import LSTM, SKILL, SKILL_PHASES, HierarchyState, Senses, SkillKit
from hmlfd.replay.wrist_depth import MIN_LOCATE_POINTS, locate_round, support_height


def start_grasp(kit: SkillKit, senses: Senses, st: HierarchyState, t: float, late: bool = False) -> HierarchyState:
    """The next grasp segment's skill takes the arm: to its first look (`late`: the hierarchy
    started it, the LSTM had not)."""
    cfg = kit.cfg
    st = replace(st, mode=SKILL, grasps_started=st.grasps_started + 1, armed=False, holding=False, phase=0,
                 handed_back_at=None)
    obj = kit.object_of(st)
    q0 = np.asarray(senses.joints, float)
    points = senses.seen_points()
    p = kit.kin.tcp_pose(q0).translation()
    # With no support below the tcp in sight (the camera looks up or sideways), search above
    # the surface the robot itself stands on.
    floor_z = support_height(points, cfg.support_bin) if len(points) else p[2]
    if floor_z >= p[2]:
        floor_z = float(kit.kin.X_WBase.translation()[2])
    centre, support = search_centre(kit, st, obj, p[:2])
    if support is not None:  # what the camera sees from here is not what is under the search
        floor_z = support
    q_search, X = kit.look_from(q0, centre, floor_z + cfg.search_height)
    if q_search is None:
        return kit.grasp_failed(st, t, f"search pose {np.round(X.translation(), 3).tolist()} unreachable")
    search = motion.free_move(motion.here(q0, senses.gripper_command, t), q_search, t, cfg.motion.speed_fraction,
                              kit.openings[obj])
    why = f" (no grasp segment from the LSTM in {cfg.next_grasp_wait:g} s)" if late else ""
    return replace(st, segment=search, floor_z=floor_z,
                   events=kit.event(st, t, f"grasp {st.grasps_started} ({obj}): skill takes over{why}"))


def search_centre(kit: SkillKit, st: HierarchyState, obj: str, tcp_xy):
    """(xy, support z or None) where the first look of a grasp is centred: where the hierarchy
    let go of this object last; else, with place skills, where the demonstrations' grasp took
    it; else under the tcp (the support there is what the camera sees)."""
    remembered = kit.remembered(st, obj)
    if remembered is not None:
        return remembered, None  # let go of in the air: the support is seen on the way
    if kit.places is not None and st.grasps_started <= len(kit.places.places):
        grasped_at = kit.places.places[st.grasps_started - 1].grasped_at
        if grasped_at is not None:
            return np.asarray(grasped_at[:2]), float(grasped_at[2] - kit.rest_height(obj))
    return np.asarray(tcp_xy), None


def search_reach(kit: SkillKit, st: HierarchyState, obj: str) -> float:
    """How far around the search's centre the GPN may look: near where the hierarchy let go of
    the object, if it did (another object's edge nearby must not outscore it), else search_reach."""
    if kit.remembered(st, obj) is not None:
        return min(kit.cfg.search_reach, 2 * kit.cfg.locate_reach[obj])
    return kit.cfg.search_reach


def located_grasp(kit: SkillKit, points, obj: str, X_tcp: RigidTransform, floor_z: float, reach: float):
    """A grasp of the object found nearest below the tcp, from straight above at its grasp
    points' height, or None: where the GPN proposes nothing, an object whose grasps are all
    diameters can still be taken across its located axis."""
    cfg = kit.cfg
    rising = points[points[:, 2] > floor_z + cfg.locate_rise[obj]]
    distance = np.linalg.norm(rising[:, :2] - X_tcp.translation()[:2], axis=1)
    if not np.any(distance < reach):
        return None
    nearest = rising[np.argmin(distance), :2]
    found = locate_round(points, nearest, cfg.locate_reach[obj], floor_z + cfg.locate_rise[obj])
    if found is None:
        return None
    yaw = float(RollPitchYaw(X_tcp.rotation()).yaw_angle())
    return RigidTransform(RotationMatrix.MakeZRotation(yaw) @ RotationMatrix.MakeXRotation(np.pi),
                          [found[0][0], found[0][1], floor_z + kit.rest_height(obj) + kit.axial[obj]])


def held_geometry(kit: SkillKit, points, obj: str, X_grasp: RigidTransform, floor_z: float):
    """(hang, held_offset) of a grasp about to be taken: how far the tcp will be above the
    object's origin, and where the object's centre lies from the tcp (x, y; zero where it is
    not found in the image)."""
    hang = float(X_grasp.translation()[2] - (floor_z + kit.rest_height(obj)))
    found = locate_round(points, X_grasp.translation()[:2], kit.cfg.locate_reach[obj], floor_z + kit.cfg.locate_rise[obj])
    offset = (0.0, 0.0) if found is None else tuple(float(v) for v in found[0] - X_grasp.translation()[:2])
    return hang, offset


def next_grasp_phase(kit: SkillKit, senses: Senses, st: HierarchyState, t: float) -> HierarchyState:
    """The plan once the current phase's segment has ended. Lifted, the object's place skill
    carries it, or (with no place skills) the LSTM, the gripper held closed."""
    seg, phase = st.segment, st.phase + 1
    cfg = kit.cfg
    if phase >= len(SKILL_PHASES):  # lifted: a place skill carries the object, or the LSTM (gripper closed)
        if kit.places is not None and st.grasps_started <= len(kit.places.places):
            return start_place(kit, st, t)
        return replace(st, mode=LSTM, phase=-1, segment=None, holding=True)
    name = SKILL_PHASES[phase]
    obj = kit.object_of(st)
    skill = kit.skills[obj]
    if name == "view":
        points, floor_z = senses.look(st, cfg.support_bin)
        here, reach = kit.kin.tcp_pose(seg.q1), search_reach(kit, st, obj)
        X_found, score = skill.search(points, here.translation()[:2], floor_z, reach)
        fallback = ""
        if X_found is None and kit.axial[obj] is not None:
            X_found = located_grasp(kit, points, obj, here, floor_z, reach)
            fallback = " (the GPN found none over its threshold: the object located nearest)"
        if X_found is None:
            return kit.grasp_failed(st, t, "the skill found no grasp")
        xy = found_xy = X_found.translation()[:2]
        remembered, where = kit.remembered(st, obj), ""
        if remembered is not None:  # the GPN never saw a cup in a box: where the hierarchy let go of it is surer
            xy, where = remembered, f"; looking again where it was let go, {np.round(remembered, 3).tolist()}"
        q_view, X = kit.look_from(seg.q1, xy, floor_z + cfg.view_height)
        if q_view is None:
            return kit.grasp_failed(st, t, f"view pose {np.round(X.translation(), 3).tolist()} unreachable")
        return replace(st, phase=phase, segment=motion.free_move(seg, q_view, t, cfg.motion.speed_fraction),
                       floor_z=floor_z, X_grasp=X_found,
                       events=kit.event(st, t, f"grasp {st.grasps_started} ({obj}): found, score {score:.2f} at "
                                               f"{np.round(found_xy, 3).tolist()}{fallback}{where}"))
    if name == "approach":
        points, floor_z = senses.look(st, cfg.support_bin)
        image, X_WV = skill.virtual_view(points, kit.kin.tcp_pose(seg.q1).translation()[:2], floor_z)
        X_grasp, score = skill.propose(image, X_WV)
        if X_grasp is None:  # the close look found nothing: go for what the search found
            X_grasp, score = st.X_grasp, 0.0
        p = X_grasp.translation()
        centred = ""
        # onto the axis of the object located there, for objects whose grasps are all diameters
        # (cup and nut): the GPN's proposal is a few cm off, and a cup pinched by its wall swings
        # and is set down tilted
        if kit.axial[obj] is not None:
            reach = cfg.locate_reach[obj]
            remembered = kit.remembered(st, obj)
            found = locate_round(points, p[:2] if remembered is None else remembered, reach,
                                 floor_z + cfg.locate_rise[obj])
            if found is not None:  # onto the axis, at the grasp points' height above the support around it
                ring = np.linalg.norm(points[:, :2] - found[0], axis=1)
                ring = points[(ring > reach) & (ring < 1.5 * reach)]
                floor_z = support_height(ring, cfg.support_bin) if len(ring) >= MIN_LOCATE_POINTS else floor_z
                centred = f", centred {np.linalg.norm(found[0] - p[:2]) * 100:.1f} cm onto the {obj}'s axis"
                p = np.array([found[0][0], found[0][1], floor_z + kit.rest_height(obj) + kit.axial[obj]])
        X_grasp = RigidTransform(X_grasp.rotation(), [p[0], p[1], max(p[2], floor_z + cfg.motion.min_tcp_height)])
        best = motion.top_down_joints(kit.ik, X_grasp, seg.q1, cfg.motion.approach_height)
        if best is None:
            return kit.grasp_failed(st, t, f"grasp at {np.round(X_grasp.translation(), 3).tolist()} unreachable")
        q_pre, q_grasp = best
        hang, held_offset = held_geometry(kit, points, obj, X_grasp, floor_z)
        return replace(st, phase=phase, segment=motion.free_move(seg, q_pre, t, cfg.motion.speed_fraction),
                       floor_z=floor_z, q_grasp=q_grasp, X_grasp=X_grasp, hang=hang, held_offset=held_offset,
                       events=kit.event(st, t, f"grasp {st.grasps_started} ({obj}): score {score:.2f} at "
                                               f"{np.round(X_grasp.translation(), 3).tolist()}{centred}"))
    if name == "descend":
        return replace(st, phase=phase, segment=motion.contact_move(seg, st.q_grasp, t, cfg.motion.speed_fraction))
    if name == "close":
        return replace(st, phase=phase, segment=motion.close(seg, t))
    q_lift = kit.ik(motion.raised(st.X_grasp, cfg.motion.lift_height), seg.q1)
    if q_lift is None:
        return kit.grasp_failed(st, t, "lift pose unreachable")
    return replace(st, phase=phase, segment=motion.contact_move(seg, q_lift, t, cfg.motion.speed_fraction))

