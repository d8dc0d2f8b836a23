"""Exact tabular MaxEnt / maximum-causal-entropy IRL: the discrete reference of docs/irl.md.

The continuous, sample-based estimator (:mod:`narrowpass.irl.maxent`) must recover what this
module computes *exactly* on a discretized problem: a lattice of robot positions with
deterministic moves, a fixed horizon ``T`` and an absorbing goal.

Model
-----
A finite MDP with states ``s``, actions ``a`` and *deterministic* dynamics ``s' = next(s, a)``
(stored as an index table, ``-1`` = action unavailable). A trajectory is
``zeta = (s_0, s_1, ..., s_T)`` with ``s_0`` the start and each step taken by an available
action. The reward is a function of the state, received on *entering* each state::

    R(zeta) = sum_{t=1..T} r(s_t)            (the start s_0 is given and not rewarded)

The goal is absorbing: its only available action stays there, so a trajectory that reaches it
early keeps collecting ``r(goal)`` for the rest of the horizon, and every trajectory, reaching or
not, has the same length ``T``.

MaxEnt IRL (Ziebart et al., 2008) models the demonstrations as::

    P(zeta) = exp(R(zeta)) / Z,      Z = sum_{feasible zeta from s_0} exp(R(zeta)).

Maximum-causal-entropy IRL (Ziebart, 2010) models them with the soft-optimal policy of the
finite-horizon soft Bellman recursion (backward, ``t = T-1 .. 0``)::

    V_T(s)      = 0
    Q_t(s, a)   = r(s') + V_{t+1}(s'),               s' = next(s, a)   (-inf if unavailable)
    V_t(s)      = log sum_a exp Q_t(s, a)
    pi_t(a | s) = exp(Q_t(s, a) - V_t(s)).

With deterministic dynamics the two coincide: unrolling the recursion gives
``prod_t pi_t(a_t | s_t) = exp(R(zeta) - V_0(s_0))``, so ``log Z = V_0(s_0)`` and the causal
policy induces exactly the MaxEnt trajectory distribution (over action sequences; here distinct
available actions of a state always lead to distinct states, so this is also the distribution over
state sequences).

Learning a linear reward ``r = features @ theta`` by maximum likelihood::

    L(theta)      = mean_n [R_theta(zeta_n)] - log Z(theta) - l2/2 |theta|^2
    grad L(theta) = mean_n sum_{t=1..T} f(s_t^n)  -  sum_{t=1..T} sum_s D_t(s) f(s)  -  l2 theta

where ``D_t(s) = P(s_t = s)`` is the state-visitation distribution of the soft-optimal policy,
computed by a forward pass from ``D_0 = onehot(s_0)``. ``L`` is concave (a log-linear model), so
L-BFGS with this exact gradient finds the global maximum; at the optimum (``l2 = 0``) the model's
expected feature counts equal the demonstrations' (the MaxEnt moment-matching condition).

A constant feature is *not identifiable* here: every trajectory has exactly ``T`` rewarded steps,
so a constant reward shifts ``R(zeta)`` and ``log Z`` by the same amount and its gradient is zero.

Memory: :func:`soft_value_iteration` returns the full ``(T, S, A)`` log-policy (``8 T S A``
bytes). The likelihood, its gradient and :func:`mce_irl` never materialize it (they recompute the
policy of one step at a time from ``V``), so they scale to the ~1e5-state two-robot lattices.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np
from scipy import optimize

from narrowpass.world.geometry import CollisionModel, h2h_collision

__all__ = [
    "MOVES",
    "TabularMDP",
    "empirical_feature_counts",
    "exact_log_likelihood_and_gradient",
    "expected_visitation",
    "feasible",
    "feature_expectations",
    "mce_irl",
    "sample_trajectories",
    "soft_value_iteration",
    "soft_values",
    "trajectory_log_prob",
]

# Lattice moves (dx, dy) in units of the lattice step; action 0 is "stay".
MOVES = np.array([(0, 0), (1, 0), (1, 1), (0, 1), (-1, 1), (-1, 0), (-1, -1), (0, -1), (1, -1)], dtype=np.int64)
STAY = 0


# ---------------------------------------------------------------------------------------------
# The MDP
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class TabularMDP:
    """A deterministic finite MDP given by its next-state index table.

    Parameters
    ----------
    next_state:
        ``int64 (S, A)``: ``next_state[s, a]`` is the state reached by action ``a`` in ``s``,
        ``-1`` when ``a`` is unavailable in ``s``. Every state has at least one available action,
        and distinct available actions of a state lead to distinct states.
    goal:
        The absorbing goal state: exactly one action is available there and it loops.
    start:
        The start state ``s_0``.
    positions:
        Optional world coordinates of the states: ``(S, 2)`` for one robot, ``(S, 4)`` =
        ``(x1, y1, x2, y2)`` for two.
    moves:
        Optional world displacement of each action, ``(A, 2)`` or ``(A, 4)`` (metres).
    step:
        The lattice step (metres), when built from a map.
    """

    next_state: np.ndarray
    goal: int
    start: int
    positions: np.ndarray | None = None
    moves: np.ndarray | None = None
    step: float | None = None

    def __post_init__(self) -> None:
        ns = self.next_state
        if not (isinstance(ns, np.ndarray) and ns.dtype == np.int64 and not ns.flags.writeable):
            ns = np.array(ns, dtype=np.int64)  # a private, read-only copy
        if ns.ndim != 2 or ns.shape[0] < 1 or ns.shape[1] < 1:
            raise ValueError(f"next_state must be a non-empty (S, A) table, got shape {ns.shape}")
        S = ns.shape[0]
        if ns.min() < -1 or ns.max() >= S:
            raise ValueError(f"next_state entries must lie in [-1, {S}), got [{ns.min()}, {ns.max()}]")
        goal, start = int(self.goal), int(self.start)
        for name, s in (("goal", goal), ("start", start)):
            if not 0 <= s < S:
                raise ValueError(f"{name} = {s} is not a state index in [0, {S})")
        valid = ns >= 0
        dead = np.flatnonzero(~valid.any(axis=1))
        if dead.size:
            raise ValueError(f"{dead.size} states have no available action (first: {dead[:5].tolist()})")
        srt = np.sort(ns, axis=1)
        dup = (srt[:, 1:] == srt[:, :-1]) & (srt[:, 1:] >= 0)
        if dup.any():
            s = int(np.flatnonzero(dup.any(axis=1))[0])
            raise ValueError(f"state {s}: two available actions lead to the same state ({ns[s].tolist()})")
        if valid[goal].sum() != 1 or ns[goal][valid[goal]][0] != goal:
            raise ValueError(f"the goal {goal} must be absorbing: exactly one available action, looping "
                             f"(got next_state[goal] = {ns[goal].tolist()})")
        ns.flags.writeable = False
        object.__setattr__(self, "next_state", ns)
        object.__setattr__(self, "goal", goal)
        object.__setattr__(self, "start", start)
        for name in ("positions", "moves"):
            v = getattr(self, name)
            if v is not None:
                v = np.array(v, dtype=np.float64)
                v.flags.writeable = False
                object.__setattr__(self, name, v)
        if self.positions is not None and self.positions.shape[0] != S:
            raise ValueError(f"positions must have one row per state ({S}), got {self.positions.shape}")
        if self.moves is not None and self.moves.shape[0] != ns.shape[1]:
            raise ValueError(f"moves must have one row per action ({ns.shape[1]}), got {self.moves.shape}")

    @property
    def n_states(self) -> int:
        return int(self.next_state.shape[0])

    @property
    def n_actions(self) -> int:
        return int(self.next_state.shape[1])

    @property
    def valid(self) -> np.ndarray:
        """``bool (S, A)``: which actions are available."""
        return self.next_state >= 0

    # Derived arrays of the backward / forward passes, computed once per MDP.
    @cached_property
    def _successor(self) -> np.ndarray:
        """``next_state`` with unavailable entries pointing at state 0 (masked by :attr:`_mask`)."""
        return np.maximum(self.next_state, 0)

    @cached_property
    def _mask(self) -> np.ndarray:
        """``0`` for available actions, ``-inf`` for unavailable ones, ``(S, A)``."""
        return np.where(self.next_state >= 0, 0.0, -np.inf)

    @cached_property
    def _flat_valid(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Flat indices into ``(S, A)`` of the available actions, their states and the states they lead to."""
        idx = np.flatnonzero(self.next_state >= 0)
        return idx, idx // self.n_actions, self.next_state.ravel()[idx]

    def __repr__(self) -> str:
        return (f"TabularMDP(S={self.n_states}, A={self.n_actions}, start={self.start}, goal={self.goal}, "
                f"available actions={int(self.valid.sum())})")

    # --- constructors from a map ----------------------------------------------------------
    @classmethod
    def single_robot(cls, model: CollisionModel, step: float, start_xy: np.ndarray, goal_xy: np.ndarray,
                     anchor: np.ndarray | None = None) -> TabularMDP:
        """One robot on the lattice ``(ax + j*step, ay + i*step)`` of positions where it fits.

        ``anchor = (ax, ay)`` is a point the lattice passes through (default: ``start_xy``, so
        the start is exactly a node). Nine actions: stay (0) and the 8 neighbours in the order of
        :data:`MOVES`; a move is available iff the straight motion is collision-free
        (``model.sweep_collides``). Start and goal snap to the nearest lattice node; the goal is
        made absorbing. ``positions`` is ``(S, 2)``, states in row-major lattice order.
        """
        anchor = start_xy if anchor is None else anchor
        pos, ns = _robot_lattice(model, step, anchor)
        start = _snap(pos, start_xy, "start_xy")
        goal = _snap(pos, goal_xy, "goal_xy")
        ns[goal] = -1
        ns[goal, STAY] = goal
        return cls(ns, goal=goal, start=start, positions=pos, moves=MOVES * float(step), step=float(step))

    @classmethod
    def two_robots(cls, model: CollisionModel, step: float, starts: np.ndarray, goals: np.ndarray,
                   anchor: np.ndarray | None = None, max_states: int = 2_000_000) -> TabularMDP:
        """Two robots on one shared lattice: joint states are ordered pairs of nodes that do not overlap.

        The single-robot lattice is that of :meth:`single_robot` (anchored at ``anchor``, default
        robot 0's start). Joint action ``a = 9 * a0 + a1`` (``a_i`` in :data:`MOVES`, so action 0
        is "both stay"); it is available iff the synchronized straight joint motion is valid
        (``model.joint_motion_valid``: obstacles, walls and robot-robot, exactly). Only the joint
        goal ``(goal0, goal1)`` is absorbing. ``positions`` is ``(S, 4) = (x1, y1, x2, y2)``.

        Raises ``ValueError`` when there would be more than ``max_states`` joint states.
        """
        starts = np.asarray(starts, dtype=np.float64).reshape(2, 2)
        goals = np.asarray(goals, dtype=np.float64).reshape(2, 2)
        anchor = starts[0] if anchor is None else anchor
        pos1, ns1 = _robot_lattice(model, step, anchor)
        n1 = pos1.shape[0]
        # 1. Joint states: non-overlapping ordered pairs, counted block by block so that an
        #    oversized lattice is refused before anything of size n1^2 is allocated.
        a_idx, b_idx, count = [], [], 0
        block = max(1, 2_000_000 // n1)
        for lo in range(0, n1, block):
            hi = min(lo + block, n1)
            ok = ~h2h_collision(pos1[lo:hi, None, :], pos1[None, :, :], model.robot_size, model.margin)
            ia, ib = np.nonzero(ok)
            count += ia.size
            if count > max_states:
                raise ValueError(f"two_robots: more than max_states = {max_states} joint states "
                                 f"({n1} lattice nodes at step {step:g} m, ~{n1 * n1} ordered pairs); "
                                 "use a coarser step or raise max_states")
            a_idx.append(ia + lo)
            b_idx.append(ib)
        A0 = np.concatenate(a_idx)
        B0 = np.concatenate(b_idx)
        S = A0.size
        pair_to_joint = np.full((n1, n1), -1, dtype=np.int64)
        pair_to_joint[A0, B0] = np.arange(S)
        positions = np.concatenate([pos1[A0], pos1[B0]], axis=1)
        start = _snap_pair(pos1, pair_to_joint, starts, "starts")
        goal = _snap_pair(pos1, pair_to_joint, goals, "goals")
        # 2. Candidate successors: both single moves available and the end pair a joint state.
        #    The robot-robot part of the motion is then checked exactly, in batches.
        ns = np.full((S, 81), -1, dtype=np.int64)
        chunk = max(1, 4_000_000 // 81)
        for lo in range(0, S, chunk):
            hi = min(lo + chunk, S)
            n_a = ns1[A0[lo:hi]]  # (C, 9)
            n_b = ns1[B0[lo:hi]]
            both = (n_a[:, :, None] >= 0) & (n_b[:, None, :] >= 0)
            cand = np.where(both, pair_to_joint[np.maximum(n_a, 0)[:, :, None], np.maximum(n_b, 0)[:, None, :]], -1)
            cand = cand.reshape(hi - lo, 81)
            rows, acts = np.nonzero(cand >= 0)
            q0 = positions[lo + rows]
            q1 = positions[cand[rows, acts]]
            ok = model.joint_motion_valid(q0, q1)
            block_ns = np.full((hi - lo, 81), -1, dtype=np.int64)
            block_ns[rows[ok], acts[ok]] = cand[rows[ok], acts[ok]]
            ns[lo:hi] = block_ns
        ns[goal] = -1
        ns[goal, STAY] = goal
        ns.flags.writeable = False
        moves = np.concatenate([np.repeat(MOVES, 9, axis=0), np.tile(MOVES, (9, 1))], axis=1) * float(step)
        return cls(ns, goal=goal, start=start, positions=positions, moves=moves, step=float(step))


def _robot_lattice(model: CollisionModel, step: float, anchor: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Free lattice nodes ``(n, 2)`` (row-major, rows = y) and their raw 9-action table (no goal)."""
    step = float(step)
    if not np.isfinite(step) or step <= 0:
        raise ValueError(f"step must be a positive number of metres, got {step!r}")
    ax, ay = (float(v) for v in np.asarray(anchor, dtype=np.float64).reshape(2))
    xmin, xmax, ymin, ymax = model.grid.extent
    half = 0.5 * model.robot_size
    j = np.arange(np.ceil((xmin + half - ax) / step - 1e-9), np.floor((xmax - half - ax) / step + 1e-9) + 1)
    i = np.arange(np.ceil((ymin + half - ay) / step - 1e-9), np.floor((ymax - half - ay) / step + 1e-9) + 1)
    if i.size == 0 or j.size == 0:
        raise ValueError(f"no lattice node fits a {model.robot_size:g} m robot in the map at step {step:g} m")
    lat_rows, lat_cols = np.meshgrid(i.astype(np.int64), j.astype(np.int64), indexing="ij")
    xy = np.stack([ax + lat_cols.ravel() * step, ay + lat_rows.ravel() * step], axis=1)
    free = ~model.footprint_collides(xy)
    if not free.any():
        raise ValueError(f"no lattice node at step {step:g} m is free for a {model.robot_size:g} m robot")
    node = np.full(lat_rows.shape, -1, dtype=np.int64)
    node.ravel()[np.flatnonzero(free)] = np.arange(int(free.sum()))
    pos = xy[free]
    ri, ci = np.divmod(np.flatnonzero(free), lat_rows.shape[1])  # lattice row / column of each node
    n = pos.shape[0]
    ns = np.full((n, MOVES.shape[0]), -1, dtype=np.int64)
    ns[:, STAY] = np.arange(n)
    for a in range(1, MOVES.shape[0]):
        dx, dy = MOVES[a]
        r2, c2 = ri + dy, ci + dx
        inside = (r2 >= 0) & (r2 < lat_rows.shape[0]) & (c2 >= 0) & (c2 < lat_rows.shape[1])
        tgt = np.full(n, -1, dtype=np.int64)
        tgt[inside] = node[r2[inside], c2[inside]]
        cand = np.flatnonzero(tgt >= 0)
        ok = ~model.sweep_collides(pos[cand], pos[tgt[cand]])
        ns[cand[ok], a] = tgt[cand[ok]]
    return pos, ns


def _snap(pos: np.ndarray, xy: np.ndarray, name: str) -> int:
    xy = np.asarray(xy, dtype=np.float64).reshape(2)
    if not np.all(np.isfinite(xy)):
        raise ValueError(f"{name} must be finite, got {xy}")
    return int(np.argmin(((pos - xy) ** 2).sum(axis=1)))


def _snap_pair(pos1: np.ndarray, pair_to_joint: np.ndarray, xy: np.ndarray, name: str) -> int:
    a, b = _snap(pos1, xy[0], f"{name}[0]"), _snap(pos1, xy[1], f"{name}[1]")
    s = int(pair_to_joint[a, b])
    if s < 0:
        raise ValueError(f"{name} snap to lattice nodes {pos1[a].tolist()} and {pos1[b].tolist()}, where the robots overlap")
    return s


# ---------------------------------------------------------------------------------------------
# Soft value iteration (backward) and state visitation (forward)
# ---------------------------------------------------------------------------------------------
def _check(mdp: TabularMDP, reward: np.ndarray, T: int) -> np.ndarray:
    reward = np.asarray(reward, dtype=np.float64)
    if reward.shape != (mdp.n_states,):
        raise ValueError(f"reward must have shape ({mdp.n_states},), got {reward.shape}")
    if not np.all(np.isfinite(reward)):
        raise ValueError("reward must be finite")
    if int(T) != T or T < 1:
        raise ValueError(f"horizon T must be a positive integer, got {T!r}")
    return reward


def _q(mdp: TabularMDP, reward: np.ndarray, v_next: np.ndarray) -> np.ndarray:
    """``Q(s, a) = r(s') + V_{t+1}(s')`` with ``-inf`` for unavailable actions."""
    q = (reward + v_next)[mdp._successor]
    q += mdp._mask
    return q


def _logsumexp_rows(q: np.ndarray) -> np.ndarray:
    """Stable ``log sum_a exp q[s, a]`` (every row has a finite entry)."""
    m = q.max(axis=1)
    e = q - m[:, None]
    np.exp(e, out=e)
    return m + np.log(e.sum(axis=1))


def soft_values(mdp: TabularMDP, reward: np.ndarray, T: int) -> np.ndarray:
    """The soft values ``V (T+1, S)`` only (``V_T = 0``); see :func:`soft_value_iteration`."""
    reward = _check(mdp, reward, T)
    V = np.zeros((T + 1, mdp.n_states))
    for t in range(T - 1, -1, -1):
        V[t] = _logsumexp_rows(_q(mdp, reward, V[t + 1]))
    return V


def soft_value_iteration(mdp: TabularMDP, reward: np.ndarray, T: int) -> tuple[np.ndarray, np.ndarray]:
    """Finite-horizon soft value iteration.

    Returns ``(log_policy, V)``: ``log_policy[t, s, a] = Q_t(s, a) - V_t(s)`` of shape
    ``(T, S, A)`` (``-inf`` for unavailable actions) and ``V`` of shape ``(T+1, S)`` with
    ``V_T = 0``, ``Q_t(s, a) = r(s') + V_{t+1}(s')``, ``V_t = logsumexp_a Q_t``. ``V_t(s)`` is the
    log-sum over feasible continuations ``s_{t+1..T}`` of ``exp(sum_{k=t+1..T} r(s_k))``, so
    ``log Z = V[0, mdp.start]`` with ``R(zeta) = sum_{t=1..T} r(s_t)``.
    """
    reward = _check(mdp, reward, T)
    V = np.zeros((T + 1, mdp.n_states))
    log_policy = np.empty((T, mdp.n_states, mdp.n_actions))
    for t in range(T - 1, -1, -1):
        q = _q(mdp, reward, V[t + 1])
        V[t] = _logsumexp_rows(q)
        log_policy[t] = q - V[t][:, None]
    return log_policy, V


def _propagate(mdp: TabularMDP, d: np.ndarray, log_pi: np.ndarray) -> np.ndarray:
    """``D_{t+1}(s') = sum_{s, a: next(s, a) = s'} D_t(s) pi_t(a | s)``."""
    idx, source, target = mdp._flat_valid
    w = np.exp(log_pi.ravel()[idx]) * d[source]
    return np.bincount(target, weights=w, minlength=mdp.n_states)


def expected_visitation(mdp: TabularMDP, log_policy: np.ndarray, T: int) -> np.ndarray:
    """State-visitation distributions ``D (T+1, S)``: ``D_t(s) = P(s_t = s)``, ``D_0 = onehot(start)``."""
    log_policy = np.asarray(log_policy, dtype=np.float64)
    if log_policy.shape[0] < T or log_policy.shape[1:] != mdp.next_state.shape:
        raise ValueError(f"log_policy must have shape ({T}, {mdp.n_states}, {mdp.n_actions}), got {log_policy.shape}")
    D = np.zeros((T + 1, mdp.n_states))
    D[0, mdp.start] = 1.0
    for t in range(T):
        D[t + 1] = _propagate(mdp, D[t], log_policy[t])
    return D


def _visitation_from_values(mdp: TabularMDP, reward: np.ndarray, V: np.ndarray, T: int) -> np.ndarray:
    """:func:`expected_visitation` with the policy of each step rebuilt from ``V`` (no ``(T, S, A)`` array)."""
    D = np.zeros((T + 1, mdp.n_states))
    D[0, mdp.start] = 1.0
    for t in range(T):
        D[t + 1] = _propagate(mdp, D[t], _q(mdp, reward, V[t + 1]) - V[t][:, None])
    return D


def feature_expectations(D: np.ndarray, features: np.ndarray) -> np.ndarray:
    """Expected feature counts ``sum_{t=1..T} sum_s D_t(s) f(s)`` (``(F,)``), matching ``R(zeta)``."""
    return np.asarray(D)[1:].sum(axis=0) @ np.asarray(features, dtype=np.float64)


def empirical_feature_counts(features: np.ndarray, states: np.ndarray) -> np.ndarray:
    """Mean over trajectories ``(N, T+1)`` of ``sum_{t=1..T} f(s_t)`` (``(F,)``)."""
    states = np.atleast_2d(np.asarray(states, dtype=np.int64))
    return np.asarray(features, dtype=np.float64)[states[:, 1:]].sum(axis=1).mean(axis=0)


# ---------------------------------------------------------------------------------------------
# Trajectories
# ---------------------------------------------------------------------------------------------
def feasible(mdp: TabularMDP, states: np.ndarray) -> np.ndarray:
    """Whether each trajectory ``(N, T+1)`` (or one ``(T+1,)``) starts at the start and follows available actions."""
    states = np.asarray(states, dtype=np.int64)
    st = np.atleast_2d(states)
    inside = ((st >= 0) & (st < mdp.n_states)).all(axis=1)
    sc = np.clip(st, 0, mdp.n_states - 1)
    step_ok = (mdp.next_state[sc[:, :-1]] == sc[:, 1:, None]).any(axis=2).all(axis=1)
    ok = inside & step_ok & (sc[:, 0] == mdp.start)
    return ok if states.ndim == 2 else bool(ok[0])


def trajectory_log_prob(mdp: TabularMDP, reward: np.ndarray, T: int, states: np.ndarray) -> float | np.ndarray:
    """Exact ``log P(zeta) = sum_{t=1..T} r(s_t) - log Z`` (``-inf`` if infeasible).

    ``states`` is ``(T+1,)`` (returns a float) or ``(N, T+1)`` (returns ``(N,)``).
    """
    reward = _check(mdp, reward, T)
    states = np.asarray(states, dtype=np.int64)
    if states.shape[-1] != T + 1 or states.ndim not in (1, 2):
        raise ValueError(f"states must have shape (T+1,) or (N, T+1) with T = {T}, got {states.shape}")
    log_z = soft_values(mdp, reward, T)[0, mdp.start]
    st = np.atleast_2d(states)
    ok = np.atleast_1d(feasible(mdp, st))
    lp = np.full(st.shape[0], -np.inf)
    lp[ok] = reward[st[ok, 1:]].sum(axis=1) - log_z
    return lp if states.ndim == 2 else float(lp[0])


def sample_trajectories(mdp: TabularMDP, log_policy: np.ndarray, T: int, n: int,
                        rng: np.random.Generator) -> np.ndarray:
    """``n`` state sequences ``(n, T+1)`` from the soft-optimal policy (Gumbel-max sampling).

    ``log_policy`` is that of :func:`soft_value_iteration` (``(T', S, A)`` with ``T' >= T``).
    """
    log_policy = np.asarray(log_policy)
    if log_policy.ndim != 3 or log_policy.shape[0] < T or log_policy.shape[1:] != mdp.next_state.shape:
        raise ValueError(f"log_policy must have shape ({T}, {mdp.n_states}, {mdp.n_actions}), got {log_policy.shape}")
    out = np.empty((n, T + 1), dtype=np.int64)
    out[:, 0] = mdp.start
    for t in range(T):
        s = out[:, t]
        a = np.argmax(log_policy[t][s] + rng.gumbel(size=(n, mdp.n_actions)), axis=1)
        out[:, t + 1] = mdp.next_state[s, a]
    return out


# ---------------------------------------------------------------------------------------------
# Maximum-likelihood (MCE) IRL with a linear reward
# ---------------------------------------------------------------------------------------------
def _check_demos(mdp: TabularMDP, features: np.ndarray, demo_states: np.ndarray, T: int) -> tuple[np.ndarray, np.ndarray]:
    features = np.asarray(features, dtype=np.float64)
    if features.ndim != 2 or features.shape[0] != mdp.n_states:
        raise ValueError(f"features must have shape ({mdp.n_states}, F), got {features.shape}")
    demos = np.atleast_2d(np.asarray(demo_states, dtype=np.int64))
    if demos.shape[1] != T + 1:
        raise ValueError(f"demo_states must have shape (N, T+1) with T = {T}, got {demos.shape}")
    bad = np.flatnonzero(~feasible(mdp, demos))
    if bad.size:
        raise ValueError(f"{bad.size} demonstrations are infeasible in the MDP (wrong start or unavailable "
                         f"step; first: {bad[:5].tolist()}); their likelihood is 0")
    return features, demos


def exact_log_likelihood_and_gradient(theta: np.ndarray, mdp: TabularMDP, features: np.ndarray,
                                      demo_states: np.ndarray, T: int, l2: float = 0.0) -> tuple[float, np.ndarray]:
    """``L(theta) = mean_n log P_theta(zeta_n) - l2/2 |theta|^2`` and its exact gradient.

    Reward ``r = features @ theta``; ``grad = empirical counts - expected counts - l2 theta``,
    counts summed over ``t = 1..T``.
    """
    features, demos = _check_demos(mdp, features, demo_states, T)
    theta = np.asarray(theta, dtype=np.float64)
    reward = features @ theta
    V = soft_values(mdp, reward, T)
    D = _visitation_from_values(mdp, reward, V, T)
    emp = empirical_feature_counts(features, demos)
    ll = float(emp @ theta - V[0, mdp.start] - 0.5 * l2 * theta @ theta)
    grad = emp - feature_expectations(D, features) - l2 * theta
    return ll, grad


def mce_irl(mdp: TabularMDP, features: np.ndarray, demo_states: np.ndarray, T: int, l2: float = 0.0,
            lr: float = 0.1, iters: int = 500, tol: float = 1e-8, theta0: np.ndarray | None = None,
            method: str = "lbfgs") -> tuple[np.ndarray, np.ndarray]:
    """Fit ``theta`` of ``r = features @ theta`` by maximizing :func:`exact_log_likelihood_and_gradient`.

    ``method="lbfgs"`` (default) runs SciPy's L-BFGS-B with the exact gradient (``lr`` unused);
    ``method="gd"`` is plain gradient ascent with step ``lr``. Both stop after ``iters``
    iterations or when ``max |grad| < tol``. Returns ``(theta, history)`` where ``history`` holds
    the objective ``L(theta)`` (mean demo log-likelihood, minus the L2 penalty) at the initial
    point and after every iteration.
    """
    features, demos = _check_demos(mdp, features, demo_states, T)
    theta = np.zeros(features.shape[1]) if theta0 is None else np.array(theta0, dtype=np.float64)
    f = lambda th: exact_log_likelihood_and_gradient(th, mdp, features, demos, T, l2)  # noqa: E731
    ll, g = f(theta)
    history = [ll]
    if method == "gd":
        for _ in range(iters):
            if np.max(np.abs(g)) < tol:
                break
            theta = theta + lr * g
            ll, g = f(theta)
            history.append(ll)
        return theta, np.asarray(history)
    if method != "lbfgs":
        raise ValueError(f"method must be 'lbfgs' or 'gd', got {method!r}")
    cache = {}

    def neg(th: np.ndarray) -> tuple[float, np.ndarray]:
        key = th.tobytes()
        if key not in cache:
            cache.clear()
            cache[key] = f(th)
        ll, g = cache[key]
        return -ll, -g

    res = optimize.minimize(neg, theta, jac=True, method="L-BFGS-B", callback=lambda th: history.append(-neg(th)[0]),
                            options=dict(maxiter=iters, gtol=tol, ftol=1e-15))
    return res.x, np.asarray(history)
