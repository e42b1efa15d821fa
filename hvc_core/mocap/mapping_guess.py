"""A starting joint mapping for a BVH skeleton other than CMU's, guessed from the hierarchy's
structure (`hvc mocap mapping`).

Joints at one rest position (zero offsets) are one node; the joint mapped for a node is the
one whose bone leaves it (where several leave, the joint they part at). The pelvis is where
two legs and the spine part; up is from the feet to the pelvis; the chest is where the arms
leave the path from the pelvis to the top of the head; a leg's thigh and shin are its two
longest consecutive bones, an arm's upper arm and forearm likewise; left and right come from
the rest pose (the feet point forward, left = up × forward). Names are only compared with
the guess, never trusted alone: `LeftShoulder` is the clavicle in CMU files and the upper arm
in 3ds Max exports.
"""
from __future__ import annotations

import dataclasses
import re

import numpy as np

from hvc_core.mocap.bvh import Bvh
from hvc_core.mocap.mapping import MappingError

# The humanoid bodies a mapping can drive, in the order a mapping file lists them.
MAPPED_BODIES = ("root", "lfemur", "ltibia", "lfoot", "ltoes", "rfemur", "rtibia", "rfoot", "rtoes",
                 "upperback", "thorax", "upperneck", "head", "lhumerus", "lradius", "lwrist",
                 "rhumerus", "rradius", "rwrist")


@dataclasses.dataclass
class Guess:
    """One line of the mapping: the BVH joint for a humanoid body (None: not mapped), and why."""
    body: str
    joint: str | None
    why: str


@dataclasses.dataclass
class _Node:
    joints: list[int]  # joints at this rest position, ancestors first
    parent: int  # node index, -1 for the root's
    pos: np.ndarray
    children: list[int] = dataclasses.field(default_factory=list)
    exits: list[int] = dataclasses.field(default_factory=list)  # joints with a bone leaving the node
    tips: list[np.ndarray] = dataclasses.field(default_factory=list)  # end-site points


class _Skeleton:
    """The hierarchy as nodes of co-located joints, with rest positions in file units."""

    def __init__(self, bvh: Bvh):
        self.bvh = bvh
        offsets = np.array([j.offset for j in bvh.joints])
        rest = np.zeros_like(offsets)
        for j, joint in enumerate(bvh.joints):  # parents come before their children
            rest[j] = offsets[j] + (rest[joint.parent] if joint.parent >= 0 else 0.0)
        eps = 1e-4 * max(float(np.ptp(rest, axis=0).max()), 1e-9)
        self.nodes: list[_Node] = []
        self.node_of: list[int] = []
        for j, joint in enumerate(bvh.joints):
            p = joint.parent
            if p >= 0 and np.linalg.norm(joint.offset) <= eps:
                self.node_of.append(self.node_of[p])
                self.nodes[self.node_of[p]].joints.append(j)
                continue
            self.nodes.append(_Node([j], self.node_of[p] if p >= 0 else -1, rest[j].copy()))
            self.node_of.append(len(self.nodes) - 1)
            if p >= 0:
                self.nodes[self.node_of[p]].children.append(len(self.nodes) - 1)
        leaving = {joint.parent for k, joint in enumerate(bvh.joints)
                   if joint.parent >= 0 and self.node_of[k] != self.node_of[joint.parent]}
        for j, joint in enumerate(bvh.joints):
            node = self.nodes[self.node_of[j]]
            leaves = j in leaving
            if joint.end_site is not None and np.linalg.norm(joint.end_site) > eps:
                node.tips.append(rest[j] + joint.end_site)
                leaves = True
            if leaves:
                node.exits.append(j)

    def joint_of(self, n: int) -> int:
        """The joint mapped for node n: where the bones leaving it part (the one bone's joint
        when one leaves: a zero-offset joint at a hip, not the thigh joint above it)."""
        node, bvh = self.nodes[n], self.bvh
        if not node.exits:
            return node.joints[-1]
        chains = []
        for j in node.exits:
            chain = [j]
            while chain[-1] != node.joints[0]:
                chain.append(bvh.joints[chain[-1]].parent)
            chains.append(chain[::-1])
        common = node.joints[0]
        for step in zip(*chains):
            if len(set(step)) > 1:
                break
            common = step[0]
        return common

    def name(self, n: int) -> str:
        return self.bvh.joints[self.joint_of(n)].name

    def points(self, n: int) -> list[np.ndarray]:
        """Rest positions and end-site points of node n's subtree."""
        out, stack = [], [n]
        while stack:
            m = stack.pop()
            out += [self.nodes[m].pos, *self.nodes[m].tips]
            stack += self.nodes[m].children
        return out

    def size(self, n: int) -> int:
        return sum(len(self.nodes[m].joints) for m in self._subtree(n))

    def _subtree(self, n: int) -> list[int]:
        out, stack = [], [n]
        while stack:
            out.append(stack.pop())
            stack += self.nodes[out[-1]].children
        return out

    def path(self, start: int, score) -> tuple[list[int], np.ndarray]:
        """The node path from `start` down to the subtree point with the highest `score`,
        and that point (the end of a limb, the top of the head)."""
        best, best_path = None, [start]
        stack = [[start]]
        while stack:
            p = stack.pop()
            node = self.nodes[p[-1]]
            for pt in [node.pos, *node.tips]:
                if best is None or score(pt) > score(best):
                    best, best_path = pt, p
            stack += [p + [c] for c in node.children]
        return best_path, best

    def trim(self, path: list[int]) -> list[int]:
        """The path without trailing end markers (leaf joints no bone leaves, e.g. HeadTop_End)."""
        out = list(path)
        while len(out) > 1 and not self.nodes[out[-1]].children and not self.nodes[out[-1]].tips:
            out.pop()
        return out

    def length(self, a: int, b: int) -> float:
        return float(np.linalg.norm(self.nodes[a].pos - self.nodes[b].pos))


_SIDE_WORDS = {"l": "l", "left": "l", "r": "r", "right": "r"}


def side_from_name(name: str) -> str | None:
    """'l' or 'r' where a joint's name says so (LeftUpLeg, LHipJoint, l_hip, Hip.R), else None."""
    words = re.findall(r"[A-Z]+(?![a-z])|[A-Z]?[a-z]+|\d+", name)
    sides = {_SIDE_WORDS[w.lower()] for w in words if w.lower() in _SIDE_WORDS}
    return sides.pop() if len(sides) == 1 else None


def _best_pair(sk: _Skeleton, chain: list[int]) -> int:
    """Index i where chain[i]→[i+1]→[i+2] are the longest two consecutive bones."""
    return max(range(len(chain) - 2), key=lambda i: sk.length(chain[i], chain[i + 1]) + sk.length(chain[i + 1], chain[i + 2]))


_LIMB_PARTS = {"femur": ("hip, where the thigh starts", "knee"), "tibia": ("knee, where the shin starts", "ankle"),
               "foot": ("ankle", "toes"), "toes": ("toes", "their end"),
               "humerus": ("shoulder, where the upper arm starts", "elbow"),
               "radius": ("elbow, where the forearm starts", "wrist"), "wrist": ("wrist", "hand")}


def _limb(sk: _Skeleton, chain: list[int], bodies: tuple[str, ...], side: str, how: str) -> list[Guess]:
    """Guesses for one leg (femur, tibia, foot, toes) or arm (humerus, radius, wrist): the
    first two at the two longest consecutive bones, the rest after them."""
    chain = sk.trim(chain)
    i = _best_pair(sk, chain) if len(chain) >= 3 else 0
    word = {"l": "left", "r": "right"}[side]
    out = []
    for k, body in enumerate(bodies):
        part, to = _LIMB_PARTS[body]
        n = i + k
        if n >= len(chain):
            out.append(Guess(side + body, None, f"the {word} chain ends before its {part.split(',')[0]}"))
            continue
        bone = f" ({sk.length(chain[n], chain[n + 1]):.3g} to the {to})" if n + 1 < len(chain) else ""
        out.append(Guess(side + body, sk.name(chain[n]), f"{word} {part}{bone}; {_side_note(sk, chain[n], side, how)}"))
    return out


def _side_note(sk: _Skeleton, n: int, side: str, how: str) -> str:
    said = side_from_name(sk.name(n))
    if said is None:
        return f"side {how}"
    if said == side:
        return f"side {how}, the name agrees"
    return f"side {how}, but the name says {dict(l='left', r='right')[said]}: check"


def guess_mapping(bvh: Bvh) -> list[Guess]:
    """A guess for every body of MAPPED_BODIES (joint None where the skeleton has none)."""
    sk = _Skeleton(bvh)
    pelvis = 0
    while len(sk.nodes[pelvis].children) == 1:  # e.g. a floor-level 'Reference' root above the hips
        pelvis = sk.nodes[pelvis].children[0]
    branches = sk.nodes[pelvis].children
    if len(branches) < 3:
        raise MappingError(f"{bvh.path}: cannot guess a mapping: no joint where two legs and a spine part "
                           f"(the chain from the root ends in {len(branches)} branches at {sk.name(pelvis)!r})")
    p0 = sk.nodes[pelvis].pos
    spine = max(branches, key=sk.size)
    reach = {b: max(np.linalg.norm(pt - p0) for pt in sk.points(b)) for b in branches if b != spine}
    legs = sorted(reach, key=lambda b: -reach[b])[:2]
    leg_paths = [sk.path(b, lambda pt: float(np.linalg.norm(pt - p0))) for b in legs]
    up = p0 - np.mean([end for _, end in leg_paths], axis=0)
    if np.linalg.norm(up) < 1e-9:
        raise MappingError(f"{bvh.path}: cannot guess a mapping: the legs do not reach below the pelvis in the rest pose")
    up /= np.linalg.norm(up)
    top_path, _ = sk.path(spine, lambda pt: float((pt - p0) @ up))
    on_path = set(top_path)
    sides = [(k, c) for k, n in enumerate(top_path) for c in sk.nodes[n].children if c not in on_path]
    reach_of = {c: max(np.linalg.norm(pt - sk.nodes[top_path[k]].pos) for pt in sk.points(c)) for k, c in sides}
    arms = sorted(sides, key=lambda kc: -reach_of[kc[1]])[:2]
    if len(arms) < 2:
        raise MappingError(f"{bvh.path}: cannot guess a mapping: fewer than two arms leave the spine")
    k_chest = min(k for k, _ in arms)
    chest = top_path[k_chest]
    guesses = [Guess("root", sk.name(pelvis), f"pelvis: the legs and the spine part here ({len(branches)} branches)")]

    forward, left, how = _forward(sk, leg_paths, up)
    leg_sides = _sides(sk, [b for b in legs], p0, left)
    arm_sides = _sides(sk, [c for _, c in arms], sk.nodes[chest].pos, left)
    for (path, _), side in zip(leg_paths, leg_sides):
        guesses += _limb(sk, path, ("femur", "tibia", "foot", "toes"), side, how)
    guesses += _spine(sk, top_path, k_chest, p0, up)
    for (k, c), side in zip(arms, arm_sides):
        path, _ = sk.path(c, lambda pt: float(np.linalg.norm(pt - sk.nodes[chest].pos)))
        guesses += _limb(sk, path, ("humerus", "radius", "wrist"), side, how)
    order = {b: i for i, b in enumerate(MAPPED_BODIES)}
    return sorted(guesses, key=lambda g: order[g.body])


def _forward(sk: _Skeleton, leg_paths, up: np.ndarray) -> tuple[np.ndarray | None, np.ndarray | None, str]:
    """Forward (where the feet point in the rest pose, across up) and left = up × forward;
    None where the feet do not point anywhere (then the names decide)."""
    pointing = np.zeros(3)
    for path, end in leg_paths:
        chain = sk.trim(path)
        ankle = sk.nodes[chain[_best_pair(sk, chain) + 2]].pos if len(chain) >= 3 else sk.nodes[chain[-1]].pos
        v = end - ankle
        pointing += v - (v @ up) * up
    leg = max(float(np.linalg.norm(end - sk.nodes[path[0]].pos)) for path, end in leg_paths)
    if np.linalg.norm(pointing) < 0.02 * leg:
        return None, None, "from the names (the feet point nowhere in the rest pose)"
    forward = pointing / np.linalg.norm(pointing)
    return forward, np.cross(up, forward), "from the rest pose (feet point forward)"


def _sides(sk: _Skeleton, starts: list[int], centre: np.ndarray, left: np.ndarray | None) -> list[str]:
    """'l'/'r' for two limbs: the one further towards `left`, else by name, else in file order."""
    if left is not None:
        a, b = ((sk.nodes[s].pos - centre) @ left for s in starts)
        return ["l", "r"] if a >= b else ["r", "l"]
    named = [next((side_from_name(sk.bvh.joints[j].name) for m in sk._subtree(s) for j in sk.nodes[m].joints
                   if side_from_name(sk.bvh.joints[j].name)), None) for s in starts]
    if named[0] and named[1] and named[0] != named[1]:
        return named
    if named[0] or named[1]:
        first = named[0] or ("r" if named[1] == "l" else "l")
        return [first, "r" if first == "l" else "l"]
    return ["l", "r"]


def _spine(sk: _Skeleton, top_path: list[int], k_chest: int, p0: np.ndarray, up: np.ndarray) -> list[Guess]:
    """upperback (the spine joint half way to the chest), thorax (where the arms leave),
    upperneck (half way from there to the head) and head (the last joint a bone leaves)."""
    chest = top_path[k_chest]
    height = lambda n: float((sk.nodes[n].pos - p0) @ up)  # noqa: E731
    out = []
    below = top_path[:k_chest]
    if below:
        n = min(below, key=lambda m: abs(height(m) / max(height(chest), 1e-9) - 0.5))
        out.append(Guess("upperback", sk.name(n), f"spine, half way from the pelvis to the chest "
                                                  f"({len(below)} spine joint(s) below the chest)"))
    else:
        out.append(Guess("upperback", None, "no spine joint between the pelvis and the chest"))
    out.append(Guess("thorax", sk.name(chest), "chest: the arms leave the spine here"))
    neck = sk.trim(top_path[k_chest + 1:]) if k_chest + 1 < len(top_path) else []
    if not neck:
        return out + [Guess("upperneck", None, "no joint above the chest"), Guess("head", None, "no joint above the chest")]
    head = neck[-1]
    between = neck[:-1]
    if between:
        mid = (height(chest) + height(head)) / 2
        n = min(between, key=lambda m: abs(height(m) - mid))
        out.append(Guess("upperneck", sk.name(n), "neck, between the chest and the head"))
    else:
        out.append(Guess("upperneck", None, "no joint between the chest and the head"))
    out.append(Guess("head", sk.name(head), "head: the top of the chain above the chest"))
    return out


def mapping_text(guesses: list[Guess], source: str) -> str:
    """The mapping file: a header on the format and what to do next, one commented line per
    guessed body, and a commented-out line for each body left unmapped."""
    head = [f"# hvc joint mapping for {source}, guessed from its hierarchy by `hvc mocap mapping`.",
            "# One 'bvh_joint humanoid_body' pair per line; '#' starts a comment. Every line below is a",
            "# guess: check each (the comment says what it was taken for), edit, then import with",
            f"#   hvc mocap import {source} --library <library.h5> --mapping <this file>",
            f"# Humanoid bodies: {', '.join(MAPPED_BODIES[:9])},",
            f"#   {', '.join(MAPPED_BODIES[9:])}.",
            "# The joint for a body is the one whose bone starts where the body does (the hip joint",
            "# for lfemur, the knee for ltibia); 'root' must be mapped, at least 6 bodies in all."]
    width = max([len(g.joint) + len(g.body) + 1 for g in guesses if _writable(g.joint)] + [0])
    lines = []
    for g in guesses:
        if _writable(g.joint):
            lines.append(f"{g.joint} {g.body}".ljust(width) + f"  # {g.why}")
        elif g.joint:
            lines.append(f"# {g.body}: not mapped (joint {g.joint!r} has a space or '#' a mapping file cannot hold)")
        else:
            lines.append(f"# {g.body}: not mapped ({g.why})")
    return "\n".join(head + lines) + "\n"


def _writable(joint: str | None) -> bool:
    """A joint name a mapping line can hold (one token, no comment sign)."""
    return bool(joint) and not re.search(r"[\s#]", joint)


def as_mapping(guesses: list[Guess]) -> dict[str, str]:
    """The guesses as a mapping, as its file reads back."""
    return {g.joint: g.body for g in guesses if _writable(g.joint)}
