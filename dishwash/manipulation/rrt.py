"""Joint-space path planning on a `PlanningModel` (paper step (k)): `rrt_connect`,
RRT-Connect (Kuffner & LaValle, ICRA 2000) in the seven arm joints, edges checked by the
model's `SceneGraphCollisionChecker`, then `shortcut` and `densify`.

Deterministic given the `rng`. No path is a result (None), never an exception; bad arguments
(wrong shapes) raise ValueError.
"""

from __future__ import annotations

import logging
import time
from contextlib import nullcontext
from dataclasses import dataclass

import numpy as np

from dishwash.manipulation.planning_model import PLANNING_MARGIN, PlanningModel, arm_vector, densify

logger = logging.getLogger(__name__)

_TRAPPED, _ADVANCED, _REACHED = 0, 1, 2
#: Fine resolution (rad) at which the edges of a returned path are checked.
CHECK_STEP = 0.005


@dataclass(frozen=True)
class Relaxed:
    """Where edges are checked at the model's own padding, not with the margin: within
    `radius` rad (Euclidean, joint space) of an end that is free only at the padding (an IK
    answer close to what the hand touches). Beyond it, the margin holds: an end beside the
    faucet does not let the whole edge from it graze the faucet."""

    ends: tuple = ()  # (7,) configurations
    radius: float = 0.0

    def pieces(self, q_a: np.ndarray, q_b: np.ndarray) -> list[tuple]:
        """The edge q_a-q_b cut where it enters or leaves a ball round an end:
        [(start, end, relaxed)] in order."""
        if not self.ends:  # most edges: one piece, checked with the margin
            return [(q_a, q_b, False)]
        d = q_b - q_a
        dd = float(d @ d)
        cuts = {0.0, 1.0}
        for c in self.ends:
            e = q_a - c
            b, gap = float(d @ e), float(e @ e) - self.radius ** 2
            disc = b * b - dd * gap
            if dd > 0.0 and disc > 0.0:
                cuts.update(s for s in ((-b - np.sqrt(disc)) / dd, (-b + np.sqrt(disc)) / dd)
                            if 0.0 < s < 1.0)
        cuts = sorted(cuts)
        out = []
        for s0, s1 in zip(cuts[:-1], cuts[1:], strict=True):
            mid = q_a + 0.5 * (s0 + s1) * d
            inside = any(np.linalg.norm(mid - c) < self.radius for c in self.ends)
            out.append((q_a + s0 * d, q_a + s1 * d, inside))
        return out

    def within(self, q: np.ndarray) -> bool:
        """q inside a ball (not on its surface)?"""
        return any(np.linalg.norm(q - c) < self.radius - 1e-9 for c in self.ends)


class _Tree:
    """Configurations and parent indices, grown in place. Nodes behind an edge that failed the
    fine check are dead (never nearest again)."""

    def __init__(self, root: np.ndarray, capacity: int):
        self.nodes = np.empty((capacity, root.size))
        self.parents = np.empty(capacity, dtype=int)
        self.alive = np.ones(capacity, dtype=bool)
        self.fine = np.zeros(capacity, dtype=bool)  # the edge to the parent passed fine checks
        self.nodes[0], self.parents[0], self.size = root, -1, 1

    def nearest(self, q: np.ndarray) -> int:
        d = np.sum((self.nodes[:self.size] - q) ** 2, axis=1)
        return int(np.argmin(np.where(self.alive[:self.size], d, np.inf)))

    def add(self, q: np.ndarray, parent: int) -> int:
        if self.size == len(self.nodes):
            grow = len(self.nodes)
            self.nodes = np.vstack([self.nodes, np.empty_like(self.nodes)])
            self.parents = np.concatenate([self.parents, np.empty(grow, dtype=int)])
            self.alive = np.concatenate([self.alive, np.ones(grow, dtype=bool)])
            self.fine = np.concatenate([self.fine, np.zeros(grow, dtype=bool)])
        self.nodes[self.size], self.parents[self.size] = q, parent
        self.size += 1
        return self.size - 1

    def kill(self, i: int) -> None:
        """Node i and its descendants (children come after their parents)."""
        self.alive[i] = False
        for n in range(i + 1, self.size):
            if not self.alive[self.parents[n]]:
                self.alive[n] = False

    def branch(self, i: int) -> list[int]:
        """Node indices from i up to the root."""
        out = []
        while i >= 0:
            out.append(i)
            i = self.parents[i]
        return out


def _edge_free(model: PlanningModel, q_a: np.ndarray, q_b: np.ndarray, relaxed: Relaxed,
               check_step: float | None = None) -> bool:
    """The checker's edge check (and, with check_step, a sample every check_step rad), at the
    model's own padding within `relaxed`'s balls, else at whatever margin the caller set."""
    for a, b, inside in relaxed.pieces(np.asarray(q_a, float), np.asarray(q_b, float)):
        with model.margin(0.0) if inside else nullcontext():
            if not model.edge_free(a, b):
                return False
            if check_step is not None and not model.path_free([a, b], step=check_step):
                return False
    return True


def _branch_fine(model: PlanningModel, tree: _Tree, i: int, check_step: float,
                 relaxed: Relaxed) -> bool:
    """Checks the edges from node i to the root at fine resolution (each edge once); kills
    the nodes behind the first edge that fails."""
    for child in tree.branch(i)[:-1]:
        if tree.fine[child]:
            continue
        parent = tree.parents[child]
        if not _edge_free(model, tree.nodes[parent], tree.nodes[child], relaxed, check_step):
            tree.kill(child)
            return False
        tree.fine[child] = True
    return True


def _extend(model: PlanningModel, tree: _Tree, q_target: np.ndarray, step: float,
            relaxed: Relaxed):
    """One step of at most `step` rad from the tree's nearest node toward q_target:
    (status, index of the new node or -1)."""
    near = tree.nearest(q_target)
    q_near = tree.nodes[near]
    delta = q_target - q_near
    distance = float(np.linalg.norm(delta))
    if distance <= step:
        q_new, status = q_target, _REACHED
    else:
        q_new, status = q_near + delta * (step / distance), _ADVANCED
    if not _edge_free(model, q_near, q_new, relaxed):
        return _TRAPPED, -1
    if relaxed.ends and not relaxed.within(q_new) and not model.config_free(q_new):
        # a step from an end that stayed within its margin ends on the ball's surface, where
        # the margin holds: a node there would be a dead end nearest to much of the space
        return _TRAPPED, -1
    return status, tree.add(q_new, near)


def _connect(model: PlanningModel, tree: _Tree, q_target: np.ndarray, step: float,
             relaxed: Relaxed):
    while True:
        status, i = _extend(model, tree, q_target, step, relaxed)
        if status != _ADVANCED:
            return status, i


def rrt_connect(model: PlanningModel, q_start, q_goal, *, rng: np.random.Generator,
                max_iterations: int = 3000, step: float = 0.1, shortcut_iterations: int = 100,
                max_segment: float = 0.1, margin: float = PLANNING_MARGIN,
                check_step: float = CHECK_STEP, held_margin: float = 0.0,
                environment_margin: float = 0.0) -> np.ndarray | None:
    """A collision-free joint path (M, 7) from q_start to q_goal, or None.

    Tries the straight edge first. Otherwise RRT-Connect: a tree from each end; each
    iteration samples a configuration uniformly within the joint limits, extends one tree a
    step of at most `step` rad (Euclidean) toward it, then greedily connects the other tree to
    the new node; the trees swap roles every iteration. No goal bias: the connect step already
    pulls each tree toward the other. The path is then shortcut (`shortcut_iterations`) and
    densified so consecutive waypoints are at most `max_segment` rad apart. It starts exactly
    at q_start and ends exactly at q_goal.

    Collision checks: the trees grow and the path is shortcut on `model.edge_free` (the
    checker's samples every `EDGE_STEP` rad). Every edge of the returned path is also checked
    every `check_step` rad: the edges of a connection lazily (a failing edge's nodes are
    dropped and the search goes on), the shortcut path at the end (should an edge fail, the
    shortcutting is redone checking each shortcut so). All of it runs with the paddings raised by
    `margin` (m), which covers the dip in distance between check_step samples, so the path is
    free at the model's padding at any resolution (`path_free`); a held object's padding to
    the kitchen is raised by `held_margin` (m) more, and the robot's by `environment_margin`
    (m) more (`PlanningModel.margin`). An end that is free only without the margins (IK
    answers are clear of them) is left by edges checked at the model's padding up to `step`
    rad from it (`Relaxed`), with the margins beyond; so the tree steps from it only to
    configurations clear of the margins.

    None (logged) when q_start or q_goal is in collision, or no path was found in
    `max_iterations` iterations (an enclosed goal, or a narrow passage).
    """
    q_start = arm_vector(q_start, "rrt_connect: q_start")
    q_goal = arm_vector(q_goal, "rrt_connect: q_goal")
    if (min(step, max_segment, check_step) <= 0 or max_iterations < 0
            or min(margin, held_margin, environment_margin) < 0):
        raise ValueError("rrt_connect: step, max_segment and check_step must be positive, "
                         "max_iterations, margin, held_margin and environment_margin >= 0; "
                         f"got {step}, {max_segment}, {check_step}, {max_iterations}, "
                         f"{margin}, {held_margin}, {environment_margin}")
    for name, q in (("start", q_start), ("goal", q_goal)):
        if not model.config_free(q):
            logger.info("rrt_connect: the %s configuration is in collision", name)
            return None
    started = time.perf_counter()
    with model.margin(margin, held=held_margin, environment=environment_margin):
        relaxed = Relaxed(tuple(q for q in (q_start, q_goal) if not model.config_free(q)),
                          step)
        if _edge_free(model, q_start, q_goal, relaxed, check_step):
            return densify(np.vstack([q_start, q_goal]), max_segment)
        capacity = min(max_iterations, 1024) + 1
        tree_a = _Tree(q_start, capacity)
        tree_b = _Tree(q_goal, capacity)
        for iteration in range(max_iterations):
            q_rand = rng.uniform(model.lower, model.upper)
            status, i = _extend(model, tree_a, q_rand, step, relaxed)
            if status != _TRAPPED:
                status, j = _connect(model, tree_b, tree_a.nodes[i], step, relaxed)
                if (status == _REACHED and _branch_fine(model, tree_a, i, check_step, relaxed)
                        and _branch_fine(model, tree_b, j, check_step, relaxed)):
                    halves = tree_a.branch(i)[::-1], tree_b.branch(j)[1:]
                    path = np.vstack([tree_a.nodes[halves[0]], tree_b.nodes[halves[1]]])
                    if iteration % 2:  # tree_a grew from the goal
                        path = path[::-1]
                    logger.debug("rrt_connect: connected after %d iterations (%d + %d "
                                 "nodes), %.0f ms", iteration + 1, tree_a.size, tree_b.size,
                                 1e3 * (time.perf_counter() - started))
                    return densify(_shortcut_fine(model, path, rng, shortcut_iterations,
                                                  check_step, relaxed), max_segment)
            tree_a, tree_b = tree_b, tree_a
    logger.info("rrt_connect: no path in %d iterations (%d + %d nodes, %.0f ms)",
                max_iterations, tree_a.size, tree_b.size, 1e3 * (time.perf_counter() - started))
    return None


def _shortcut_fine(model: PlanningModel, path: np.ndarray, rng: np.random.Generator,
                   iterations: int, check_step: float, relaxed: Relaxed) -> np.ndarray:
    """Shortcuts taken on the checker's edge check, then every edge checked at check_step;
    if one fails (rare, with the margin), shortcutting again checking each at check_step."""
    short = shortcut(model, path, rng, iterations, relaxed=relaxed)
    if all(_edge_free(model, short[k], short[k + 1], relaxed, check_step)
           for k in range(len(short) - 1)):
        return short
    logger.debug("rrt_connect: a shortcut failed the fine check; shortcutting finely")
    return shortcut(model, path, rng, iterations, check_step=check_step, relaxed=relaxed)


def shortcut(model: PlanningModel, path, rng: np.random.Generator, iterations: int = 100, *,
             check_step: float | None = None,
             relaxed: Relaxed = Relaxed()) -> np.ndarray:
    """Random shortcutting: `iterations` times, pick two random points along the path (by arc
    length) on different segments and replace the stretch between them by the straight edge
    if it is free: `model.edge_free` and, with `check_step`, a sample every check_step rad
    (at whatever margin the caller has set; at the model's padding within `relaxed`'s
    balls). Keeps the end points exactly; returns a new (K, 7) array."""
    path = np.atleast_2d(np.array(path, dtype=float))
    end = path[-1].copy()
    for _ in range(iterations):
        if len(path) < 3:
            break
        lengths = np.linalg.norm(np.diff(path, axis=0), axis=1)
        cumulative = np.concatenate([[0.0], np.cumsum(lengths)])
        s = np.sort(rng.uniform(0.0, cumulative[-1], size=2))
        k = np.clip(np.searchsorted(cumulative, s, side="right") - 1, 0, len(path) - 2)
        if k[0] == k[1]:
            continue
        t = (s - cumulative[k]) / np.maximum(lengths[k], 1e-12)
        q_a, q_b = path[k] + t[:, None] * (path[k + 1] - path[k])
        if _edge_free(model, q_a, q_b, relaxed, check_step):
            path = np.vstack([path[:k[0] + 1], q_a, q_b, path[k[1] + 1:]])
            keep = np.concatenate([[True], np.linalg.norm(np.diff(path, axis=0), axis=1) > 1e-9])
            path = path[keep]
            path[-1] = end
    return path
