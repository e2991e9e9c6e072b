"""The hierarchy's task controller: which skill comes next, chosen from the task state the
hierarchy perceives, by the examples learned from the demonstrations (learning/places.py).

What the hierarchy knows of the world is its `Beliefs`: where each object and landmark was last
seen or let go (world xyz, or unknown), and which objects lie inside another (the nut in the
cup), which move with their carrier. The skills update them: a grasp's looks and its lift, a
place's look at its frame and its release, a check that what should lie in an object still does,
and the fingers closing on nothing (the held object is gone).

`decide` turns the beliefs into the state the demonstrations were labelled in (which places hold,
what is held) and answers with the label of the nearest demonstrated state (Hamming distance over
the places, the held object equal; the most frequent label among the nearest, the earliest in the
demonstrated order on a tie): "pick K", "place K" or "done". Only a label whose preconditions hold
is chosen: the places that held in every demonstrated state it was given in (the nut goes into
the cup only while the cup is in the box). Holding an object none of whose labels may be chosen,
the answer is "set down" (where it was taken). No clock and no counter of grasps starts a skill,
so an object that slipped out, or that someone moved back, is picked again (`max_attempts`
grasps of one pick at most).

`fixed_next` is the hand-written stand-in it is measured against (mode fixed_order): the
demonstrated order, each grasp started `next_grasp_wait` after the last skill ended, a failed one
not tried again.
"""

from collections import Counter
from dataclasses import dataclass, replace

import numpy as np

from hmlfd.learning.places import DONE, WORLD, PlaceSkills, holds_vector

LEARNED, FIXED = "learned", "fixed"
SET_DOWN = "set down"


@dataclass(frozen=True)
class Beliefs:
    where: tuple = ()  # (name, xyz tuple) of each object or landmark whose position is known
    inside: tuple = ()  # (name, carrier, offset xyz from the carrier) of each object that lies in another

    def _where(self) -> dict:
        return dict(self.where)

    def carrier(self, name: str) -> str | None:
        return next((c for n, c, _ in self.inside if n == name), None)

    def position(self, name: str, held: str | None = None):
        """World xyz (array) of `name`, or None where unknown (or held, or in what is held)."""
        if name == held:
            return None
        for n, c, offset in self.inside:
            if n == name:
                p = self.position(c, held)
                return None if p is None else p + np.asarray(offset)
        p = self._where().get(name)
        return None if p is None else np.asarray(p, float)

    def at(self, name: str, xyz) -> "Beliefs":
        """`name` seen or let go at xyz (None: lost), out of whatever it lay in."""
        where = tuple((n, p) for n, p in self.where if n != name)
        if xyz is not None:
            where += ((name, tuple(float(v) for v in xyz)),)
        return Beliefs(where, tuple(i for i in self.inside if i[0] != name))

    def lost(self, names) -> "Beliefs":
        """Each of `names` no longer where it was believed to be (nor in anything)."""
        b = self
        for name in names:
            b = b.at(name, None)
        return b

    def put_in(self, name: str, carrier: str, offset) -> "Beliefs":
        """`name` lies in `carrier` at `offset` from it (and moves with it)."""
        b = self.at(name, None)
        return replace(b, inside=b.inside + ((name, carrier, tuple(float(v) for v in offset)),))


def perceived_holds(skills: PlaceSkills, beliefs: Beliefs, held: str | None) -> list[int]:
    """One 0/1 per learned place: whether its relation holds in the beliefs. An object believed
    to lie in its place's frame object holds there wherever the carrier is."""
    known = {n: p for n in skills.models if (p := beliefs.position(n, held)) is not None}
    holds = holds_vector(skills.places, known, held)
    for k, place in enumerate(skills.places):
        if place.frame != WORLD and place.object != held and beliefs.carrier(place.object) == place.frame:
            holds[k] = 1
    return holds


def preconditions(skills: PlaceSkills) -> dict[str, set[int]]:
    """label -> the places that held in every demonstrated state it was given in."""
    held_in: dict[str, np.ndarray] = {}
    for h, _, label in skills.decisions:
        h = np.asarray(h, bool)
        held_in[label] = held_in[label] & h if label in held_in else h
    return {label: set(np.flatnonzero(h).tolist()) for label, h in held_in.items()}


def decide(skills: PlaceSkills, beliefs: Beliefs, held: str | None) -> str:
    """The label of the nearest demonstrated task state whose preconditions hold now: "pick K",
    "place K", "done", or SET_DOWN where something is held and none may be chosen."""
    holds = np.array(perceived_holds(skills, beliefs, held))
    examples = [(np.array(h), label) for h, h_held, label in skills.decisions if h_held == held]
    if not examples:  # holding something no demonstration held: the place of its first release
        return next((f"place {k}" for k, p in enumerate(skills.places) if p.object == held), DONE)
    required = preconditions(skills)
    allowed = [(h, label) for h, label in examples if all(holds[k] for k in required[label])]
    if not allowed:
        if held is not None:
            return SET_DOWN
        allowed = examples  # nothing demonstrated fits: the nearest all the same
    distance = np.array([int(np.sum(h != holds)) for h, _ in allowed])
    nearest = Counter(label for (_, label), d in zip(allowed, distance) if d == distance.min())
    top = max(nearest.values())
    return min((label for label, c in nearest.items() if c == top), key=_order)


def _order(label: str) -> tuple:
    if label == DONE:
        return (1 << 30,)
    kind, k = label.split()
    return (2 * int(k) + (kind == "place"),)


def fixed_next(skills: PlaceSkills, started: int) -> str:
    """The stand-in's next pick: the demonstrated order, `started` picks begun so far."""
    return f"pick {started}" if started < len(skills.places) else DONE
