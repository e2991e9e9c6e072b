"""The grasp skill's execution, phase by phase (SKILL_PHASES): survey for the frame of where the
object goes where that is not known, search from search_height over where the object should be,
look again from view_height over the best grasp found, then approach, descend, close and lift
through IK. Each function takes the plan (`HierarchyState`)
and returns the next; the controller keeps it in its context."""

from dataclasses import replace

import numpy as np
from pydrake.math import RigidTransform, RollPitchYaw, RotationMatrix

from hmlfd.learning.places import WORLD
from hmlfd.motion import primitives as motion
from hmlfd.replay.skill_kit import SAME_GUESS, SKILL, SKILL_PHASES, HierarchyState, Senses, SkillKit
from hmlfd.replay.wrist_depth import MIN_LOCATE_POINTS, find, locate, locate_band, support_height
from hmlfd.world.task import load_shape




def start_grasp(kit: SkillKit, senses: Senses, st: HierarchyState, place: int, t: float, why: str) -> HierarchyState:
    """The grasp skill of the pick before learned place `place` takes the arm: first, where that
    place's frame (an object or landmark) is not known, to a survey of where it should be (while
    the gripper is empty: a held cup hides everything below it), then to its first look."""
    st = replace(st, mode=SKILL, place=place, phase=0, placing=False, held=None, look=0).tried(f"pick {place}")
    obj = kit.object_of(st)
    st = replace(st, events=kit.event(st, t, f"pick {place + 1} ({obj}): skill takes over ({why})"))
    guesses = survey_guesses(kit, st)
    if guesses:
        started = _survey_move(kit, senses, st, guesses[0], t)
        if started is not None:
            return started
    return _search_move(kit, senses, replace(st, phase=1), t)


def survey_guesses(kit: SkillKit, st: HierarchyState) -> list:
    """[(xyz, reach)] where the frame of the pick's place is surveyed for, in order (none where it
    is the world, or known): where it stood at this release in the demonstrations, then where it
    started (as far off as `kit.prior_reach` says)."""
    place = kit.places.places[st.place]
    if place.frame == WORLD or place.frame == place.object or st.beliefs.position(place.frame) is not None:
        return []
    guesses = []
    for prior, spread in ((place.frame_at, place.frame_spread),
                          (kit.places.start.get(place.frame), kit.places.start_spread.get(place.frame, 0.0))):
        if prior is not None and all(np.linalg.norm(np.asarray(prior)[:2] - g[:2]) > SAME_GUESS for g, _ in guesses):
            guesses.append((np.asarray(prior, float), kit.prior_reach(place.frame, spread)))
    return guesses


def _survey_move(kit: SkillKit, senses: Senses, st: HierarchyState, guess, t: float):
    q, _ = kit.look_from(np.asarray(senses.joints if st.segment is None else st.segment.q1, float), guess[0][:2],
                         guess[0][2] + kit.cfg.search_height)
    if q is None:
        return None
    return replace(st, phase=0, segment=motion.free_move(st.segment, q, t, kit.cfg.motion.speed_fraction,
                                                         kit.openings[kit.model(kit.object_of(st))]))


def _surveyed(kit: SkillKit, senses: Senses, st: HierarchyState, t: float) -> HierarchyState:
    """The survey's segment ended: the frame found where the camera looks (believed from now on),
    else the next guess surveyed; then on to the search."""
    frame = kit.places.places[st.place].frame
    guesses = survey_guesses(kit, st)
    xyz, reach = guesses[st.look]
    found = find(senses.seen_points(), kit.model(frame), xyz[:2], xyz[2], reach)
    if found is not None:
        p = np.array([found[0][0], found[0][1], found[1] - load_shape(kit.model(frame)).height])
        st = replace(st, beliefs=st.beliefs.at(frame, p),
                     events=kit.event(st, t, f"pick {st.place + 1}: surveyed, the {frame} found at "
                                             f"{np.round(found[0], 3).tolist()}"))
    elif st.look + 1 < len(guesses):
        started = _survey_move(kit, senses, replace(st, look=st.look + 1), guesses[st.look + 1], t)
        if started is not None:
            return started
    return _search_move(kit, senses, replace(st, phase=1, look=0), t)


def _search_move(kit: SkillKit, senses: Senses, st: HierarchyState, t: float) -> HierarchyState:
    """To the search's first look, search_height over where the object should be."""
    cfg = kit.cfg
    obj = kit.object_of(st)
    q0 = np.asarray(st.segment.q1, float)
    points = senses.seen_points()
    p = kit.kin.tcp_pose(q0).translation()
    # With no support below the tcp in sight (the camera looks up or sideways), search above
    # the surface the robot itself stands on.
    floor_z = support_height(points, cfg.support_bin) if len(points) else p[2]
    if floor_z >= p[2]:
        floor_z = float(kit.kin.X_WBase.translation()[2])
    centre, support, _ = search_guesses(kit, st, obj)[0]
    if support is not None:  # what the camera sees from here is not what is under the search
        floor_z = support
    q_search, X = kit.look_from(q0, centre, floor_z + cfg.search_height)
    if q_search is None:
        return kit.grasp_failed(st, t, f"search pose {np.round(X.translation(), 3).tolist()} unreachable", lost=False)
    search = motion.free_move(st.segment, q_search, t, cfg.motion.speed_fraction, kit.openings[kit.model(obj)])
    return replace(st, phase=1, segment=search, floor_z=floor_z)


def search_guesses(kit: SkillKit, st: HierarchyState, obj: str) -> list:
    """[(xy, support z or None, how far from xy the object may be)] where the search of a grasp
    looks, in order: where the hierarchy believes the object is (the support is seen on the way);
    else where this pick's grasp took it in the demonstrations, then where the object started in
    them (as far off as `kit.prior_reach` says: another instance of the model beyond that is not
    this one); then where each other instance of its model started, that is believed to lie in
    something (of two alike, the look inside cannot tell which one is gone)."""
    believed = st.beliefs.position(obj)
    if believed is not None:
        return [(believed[:2], None, kit.reach(obj))]
    place = kit.places.places[st.place]
    alike = [n for n in kit.places.start if n != obj and kit.model(n) == kit.model(obj) and st.beliefs.carrier(n)]
    guesses = []
    for xyz, spread in ((place.grasped_at, np.linalg.norm(place.grasped_spread[:2])),
                        (kit.places.start.get(obj), kit.places.start_spread.get(obj, 0.0)),
                        *((kit.places.start[n], kit.places.start_spread.get(n, 0.0)) for n in alike)):
        if xyz is not None and all(np.linalg.norm(np.asarray(xyz[:2]) - g[:2]) > SAME_GUESS for g, _, _ in guesses):
            guesses.append((np.asarray(xyz[:2], float), float(xyz[2] - kit.rest_height(obj)),
                            kit.prior_reach(obj, spread)))
    return guesses


def search_reach(kit: SkillKit, st: HierarchyState, obj: str) -> float:
    """How far around the search's centre the GPN may look: near where the hierarchy believes the
    object is, if it does (another object's edge nearby must not outscore it), else search_reach."""
    if st.beliefs.position(obj) is not None:
        return min(kit.cfg.search_reach, 2 * kit.reach(obj))
    return kit.cfg.search_reach


def located_grasp(kit: SkillKit, points, obj: str, X_tcp: RigidTransform, floor_z: float, reach: float):
    """A grasp of the object found nearest below the tcp, from straight above at its grasp
    points' height, or None: where the GPN proposes nothing, an object whose grasps are all
    diameters can still be taken across its located axis."""
    model = kit.model(obj)
    rise = locate_band(model)[0]
    rising = points[points[:, 2] > floor_z + rise]
    distance = np.linalg.norm(rising[:, :2] - X_tcp.translation()[:2], axis=1)
    if not np.any(distance < reach):
        return None
    found = locate(points, model, rising[np.argmin(distance), :2], floor_z)
    if found is None:
        return None
    yaw = float(RollPitchYaw(X_tcp.rotation()).yaw_angle())
    return RigidTransform(RotationMatrix.MakeZRotation(yaw) @ RotationMatrix.MakeXRotation(np.pi),
                          [found[0][0], found[0][1], floor_z + kit.rest_height(obj) + kit.axial[model]])


def held_geometry(kit: SkillKit, points, obj: str, X_grasp: RigidTransform, floor_z: float):
    """(hang, held_offset) of a grasp about to be taken: how far the tcp will be above the
    object's origin, and where the object's centre lies from the tcp (x, y; zero where it is
    not found in the image)."""
    hang = float(X_grasp.translation()[2] - (floor_z + kit.rest_height(obj)))
    found = locate(points, kit.model(obj), X_grasp.translation()[:2], floor_z)
    offset = (0.0, 0.0) if found is None else tuple(float(v) for v in found[0] - X_grasp.translation()[:2])
    return hang, offset


def missing_inside(kit: SkillKit, st: HierarchyState, points, obj: str, centre_xy, floor_z: float) -> list[str]:
    """The objects believed to lie in `obj` (standing at centre_xy on floor_z) that the close
    look does not see there: nothing rises within its opening to half the object's height above
    where it is believed to lie in it. (Of two alike, one on the other, the one on top is missed
    when either is gone: which is which, the search tells, search_guesses.)"""
    shape = load_shape(kit.model(obj))
    if shape.opening is None:
        return []
    ring = np.linalg.norm(points[:, :2] - np.asarray(centre_xy), axis=1) < 0.8 * shape.opening.extent
    missing = []
    for name, carrier, offset in st.beliefs.inside:
        if carrier != obj:
            continue
        bottom = max(offset[2] - kit.rest_height(name), shape.floor)  # of the object, above the carrier's origin
        low = floor_z + kit.rest_height(obj) + bottom + 0.5 * load_shape(kit.model(name)).height
        seen = points[ring & (points[:, 2] > low) & (points[:, 2] < floor_z + shape.height - 0.01)]
        if len(seen) < MIN_LOCATE_POINTS:
            missing.append(name)
    return missing


def next_grasp_phase(kit: SkillKit, senses: Senses, st: HierarchyState, t: float, learned: bool):
    """The plan once the current phase's segment has ended; lifted: (plan, True) for the
    controller to choose the place, else (plan, False)."""
    seg, phase = st.segment, st.phase + 1
    cfg = kit.cfg
    obj = kit.object_of(st)
    model = kit.model(obj)
    if phase >= len(SKILL_PHASES):  # lifted
        if st.backing_off:
            return kit.idle(st, t, f"pick {st.place + 1} ({obj}): backed off"), False
        if learned and senses.empty:
            return kit.grasp_failed(st, t, "the fingers closed on nothing"), False
        beliefs = st.beliefs.at(obj, None)
        return replace(st, held=obj, beliefs=beliefs, events=kit.event(st, t, f"pick {st.place + 1} ({obj}): lifted")), True
    name = SKILL_PHASES[phase]
    if name == "search":  # the survey ended
        return _surveyed(kit, senses, st, t), False
    skill = kit.skills[model]
    believed = st.beliefs.position(obj)
    if name == "view":
        points, floor_z = senses.look(st, cfg.support_bin)
        here, reach = kit.kin.tcp_pose(seg.q1), search_reach(kit, st, obj)
        centre = here.translation()[:2]
        if believed is None:  # nothing says where it is: find it among what rises here, by its shape
            guesses = search_guesses(kit, st, obj)
            found = find(points, model, guesses[st.look][0], floor_z, guesses[st.look][2])
            if found is None:
                if st.look + 1 < len(guesses):
                    xy, support, _ = guesses[st.look + 1]
                    q_next, X = kit.look_from(seg.q1, xy, support + cfg.search_height)
                    if q_next is not None:
                        return replace(st, phase=phase - 1, look=st.look + 1, segment=motion.free_move(
                            seg, q_next, t, cfg.motion.speed_fraction), events=kit.event(
                            st, t, f"pick {st.place + 1}: no {obj} seen near {np.round(centre, 3).tolist()}, "
                                   f"looking at {np.round(xy, 3).tolist()}")), False
            else:
                believed = np.array([found[0][0], found[0][1], found[1] - load_shape(model).height])
                st = replace(st, beliefs=st.beliefs.at(obj, believed),
                             events=kit.event(st, t, f"pick {st.place + 1}: the {obj} found at "
                                                     f"{np.round(found[0], 3).tolist()}"))
                centre, reach = believed[:2], min(cfg.search_reach, 2 * kit.reach(obj))
        X_found, score = skill.search(points, centre, floor_z, reach)
        fallback = ""
        if X_found is None and kit.axial[model] is not None:
            X_found = located_grasp(kit, points, obj, here, floor_z, reach)
            fallback = " (the GPN found none over its threshold: the object located nearest)"
        if X_found is None:
            return kit.grasp_failed(st, t, "the skill found no grasp"), False
        xy = found_xy = X_found.translation()[:2]
        where = ""
        if believed is not None:  # the GPN never saw a cup in a box: where the hierarchy let go of it is surer
            xy, where = believed[:2], f"; looking again where it is believed, {np.round(believed[:2], 3).tolist()}"
        q_view, X = kit.look_from(seg.q1, xy, floor_z + cfg.view_height)
        if q_view is None:
            return kit.grasp_failed(st, t, f"view pose {np.round(X.translation(), 3).tolist()} unreachable", lost=False), False
        return replace(st, phase=phase, segment=motion.free_move(seg, q_view, t, cfg.motion.speed_fraction),
                       floor_z=floor_z, X_grasp=X_found,
                       events=kit.event(st, t, f"pick {st.place + 1} ({obj}): found, score {score:.2f} at "
                                               f"{np.round(found_xy, 3).tolist()}{fallback}{where}")), False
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
        if kit.axial[model] is not None:
            reach = kit.reach(obj)
            found = locate(points, model, p[:2] if believed is None else believed[:2], floor_z)
            if found is not None:  # onto the axis, at the grasp points' height above the support around it
                ring = np.linalg.norm(points[:, :2] - found[0], axis=1)
                ring = points[(ring > reach) & (ring < 1.5 * reach)]
                floor_z = support_height(ring, cfg.support_bin) if len(ring) >= MIN_LOCATE_POINTS else floor_z
                centred = f", centred {np.linalg.norm(found[0] - p[:2]) * 100:.1f} cm onto the {obj}'s axis"
                p = np.array([found[0][0], found[0][1], floor_z + kit.rest_height(obj) + kit.axial[model]])
                if learned and (gone := missing_inside(kit, st, points, obj, found[0], floor_z)):
                    return kit.idle(st, t, f"pick {st.place + 1} ({obj}): the {', '.join(gone)} no longer in it",
                                    beliefs=st.beliefs.lost(gone)), False
        X_grasp = RigidTransform(X_grasp.rotation(), [p[0], p[1], max(p[2], floor_z + cfg.motion.min_tcp_height)])
        best = motion.top_down_joints(kit.ik, X_grasp, seg.q1, cfg.motion.approach_height)
        if best is None:
            return kit.grasp_failed(st, t, f"grasp at {np.round(X_grasp.translation(), 3).tolist()} unreachable",
                                    lost=False), False
        q_pre, q_grasp = best
        hang, held_offset = held_geometry(kit, points, obj, X_grasp, floor_z)
        return replace(st, phase=phase, segment=motion.free_move(seg, q_pre, t, cfg.motion.speed_fraction),
                       floor_z=floor_z, q_grasp=q_grasp, X_grasp=X_grasp, hang=hang, held_offset=held_offset,
                       events=kit.event(st, t, f"pick {st.place + 1} ({obj}): score {score:.2f} at "
                                               f"{np.round(X_grasp.translation(), 3).tolist()}{centred}")), False
    if name == "descend":
        return replace(st, phase=phase, segment=motion.contact_move(seg, st.q_grasp, t, cfg.motion.speed_fraction)), False
    if name == "close":
        # the last look before the fingers close: what should lie in it may have been taken out since
        if learned and (gone := missing_inside(kit, st, senses.seen_points(), obj, st.X_grasp.translation()[:2],
                                               st.floor_z)):
            q_up = kit.ik(motion.raised(st.X_grasp, cfg.motion.approach_height), seg.q1)
            return replace(st, phase=SKILL_PHASES.index("lift"), backing_off=True, beliefs=st.beliefs.lost(gone),
                           segment=motion.contact_move(seg, seg.q1 if q_up is None else q_up, t,
                                                       cfg.motion.speed_fraction),
                           events=kit.event(st, t, f"pick {st.place + 1} ({obj}): the {', '.join(gone)} no longer in "
                                                   f"it, backing off")), False
        return replace(st, phase=phase, segment=motion.close(seg, t)), False
    q_lift = kit.ik(motion.raised(st.X_grasp, cfg.motion.lift_height), seg.q1)
    if q_lift is None:
        return kit.grasp_failed(st, t, "lift pose unreachable", lost=False), False
    return replace(st, phase=phase, segment=motion.contact_move(seg, q_lift, t, cfg.motion.speed_fraction)), False
