"""The referee: gates passed or missed (in order), collisions, finish, timeout, bounds.

Rules (issue 3, contract event kinds in ../shared/DESIGN.md):
- gate passed: the vehicle centre crosses the *next* gate's plane in the flight direction
  inside the opening;
- gate missed: it crosses that plane outside the opening but within
  ``miss_radius`` m of it (a crossing of the infinite plane far away, on another leg of
  the course, is no attempt), or it passes a *later* gate, which skips every gate before;
- collision: the vehicle sphere (``radius``) comes closer than its radius to any surface
  (exact distance from the raycasting scene); one event per contact, a new one only after
  the vehicle has come free by ``contact_hysteresis`` -- and out of the solid: a flight
  through a box is one contact, not one at each face;
- finished: once the last gate is resolved; timeout: sim time reaches ``timeout_s``;
  out of bounds: the centre leaves the world box grown by ``bounds_margin``.
Finished, timeout and out of bounds end the mission (``done``); nothing is judged after.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from common.messages import EventKind  # one enum for the referee and the wire: its values are the contract strings
from common.scenario import Scenario
from services.sim.world import GATE_ID0, OBSTACLE_ID0, World

__all__ = ["EventKind", "RefereeEvent", "Referee"]

TERMINAL = frozenset({EventKind.FINISHED, EventKind.TIMEOUT, EventKind.OUT_OF_BOUNDS})


@dataclass(frozen=True)
class RefereeEvent:
    """One judged event at sim time ``t`` s; ``gate`` is the zero-based gate index (None
    when no gate is concerned); ``detail`` a human-readable explanation."""

    t: float
    kind: EventKind
    gate: int | None
    detail: str

    def to_dict(self) -> dict:
        return {"t": self.t, "kind": self.kind.value, "gate": self.gate, "detail": self.detail}


CONTACT_HYSTERESIS_M = 0.05   # m beyond the radius the vehicle must come free before a new contact counts


class Referee:
    """Judges a trajectory of vehicle positions, one physics step at a time."""

    def __init__(self, scenario: Scenario, world: World, radius: float, timeout_s: float,
                 miss_radius: float = 4.0, bounds_margin: float = 0.5, contact_hysteresis: float = CONTACT_HYSTERESIS_M):
        self.scenario, self.world = scenario, world
        self.radius, self.timeout_s = float(radius), float(timeout_s)
        self.miss_radius, self.bounds_margin = float(miss_radius), float(bounds_margin)
        self.contact_hysteresis = float(contact_hysteresis)
        self.next_gate = 0
        self.gates_passed: list[int] = []
        self.gates_missed: list[int] = []
        self.collisions = 0
        self.in_contact = False
        self.done = False
        self._clearance_budget = 0.0     # m the vehicle may move before the next distance query
        g = scenario.gates
        self._centers = np.array([x.center for x in g])
        self._normals = np.array([x.normal for x in g])
        self._offsets = np.einsum("ij,ij->i", self._normals, self._centers)
        self._laterals = np.array([x.lateral for x in g])
        self._half = np.array([[x.inner[0] / 2, x.inner[1] / 2] for x in g])

    def update(self, t: float, p_prev, p) -> list[RefereeEvent]:
        """Judge the straight move from ``p_prev`` to ``p`` (world, m) ending at time ``t``."""
        if self.done:
            return []
        p_prev = np.asarray(p_prev, dtype=float)
        p = np.asarray(p, dtype=float)
        events = self._gates(t, p_prev, p)
        events += self._collision(t, p_prev, p)
        if not self.done and not self.scenario.contains(p, self.bounds_margin):
            events.append(RefereeEvent(t, EventKind.OUT_OF_BOUNDS, None,
                                       f"position {np.round(p, 2).tolist()} left the world box "
                                       f"0..{self.scenario.world_size.tolist()} (margin {self.bounds_margin} m)"))
            self.done = True
        if not self.done and t >= self.timeout_s - 1e-9:
            events.append(RefereeEvent(t, EventKind.TIMEOUT, None,
                                       f"sim time {t:.2f} s reached the timeout {self.timeout_s:.2f} s"))
            self.done = True
        return events

    # -- gates --------------------------------------------------------------------------
    def _gates(self, t, p_prev, p) -> list[RefereeEvent]:
        n = len(self.scenario.gates)
        if self.next_gate >= n:
            return []
        # signed distances of both ends of the move to every gate plane (along the normal)
        s0 = self._normals @ p_prev - self._offsets
        s1 = self._normals @ p - self._offsets
        crossing = (s0 < 0) & (s1 >= 0)
        crossing[:self.next_gate] = False
        if not crossing.any():
            return []
        events = []
        for i in map(int, np.flatnonzero(crossing)):
            x = p_prev + (p - p_prev) * (-s0[i] / (s1[i] - s0[i]))
            rel = x - self._centers[i]
            lat, up = float(rel @ self._laterals[i]), float(rel[2])
            half_w, half_h = self._half[i]
            inside = abs(lat) <= half_w and abs(up) <= half_h
            name = self.scenario.gates[i].name
            if inside:
                for j in range(self.next_gate, i):
                    events.append(RefereeEvent(t, EventKind.GATE_MISSED, j,
                                               f"{self.scenario.gates[j].name} skipped: {name} was passed first"))
                    self.gates_missed.append(j)
                events.append(RefereeEvent(t, EventKind.GATE_PASSED, i,
                                           f"{name} passed at offset ({lat:+.2f}, {up:+.2f}) m from its centre"))
                self.gates_passed.append(i)
                self.next_gate = i + 1
                break
            if i == self.next_gate:
                out_w, out_h = max(abs(lat) - half_w, 0.0), max(abs(up) - half_h, 0.0)
                if np.hypot(out_w, out_h) <= self.miss_radius:
                    events.append(RefereeEvent(t, EventKind.GATE_MISSED, i,
                                               f"{name} missed: crossed its plane outside the opening at "
                                               f"({lat:+.2f}, {up:+.2f}) m from its centre"))
                    self.gates_missed.append(i)
                    self.next_gate = i + 1
        if self.next_gate >= n:
            events.append(RefereeEvent(t, EventKind.FINISHED, None,
                                       f"course finished: {len(self.gates_passed)} of {n} gates passed"))
            self.done = True
        return events

    # -- collisions ---------------------------------------------------------------------
    def _collision(self, t, p_prev, p) -> list[RefereeEvent]:
        # The exact distance query is skipped while the vehicle cannot have reached a
        # surface since the last one: it moved less than the clearance it had.
        self._clearance_budget -= float(np.linalg.norm(p - p_prev))
        if self._clearance_budget > 0 and not self.in_contact:
            return []
        d = float(self.world.distance(p[None])[0])
        # signed: the distance is unsigned, and deep inside a solid it grows again -- a
        # flight through a box is one contact, not one at each face
        inside = bool(self.world.inside(p[None])[0])
        sd = -d if inside else d
        self._clearance_budget = sd - self.radius - self.contact_hysteresis
        if self.in_contact:
            if sd > self.radius + self.contact_hysteresis:
                self.in_contact = False
            return []
        if sd < self.radius:
            self.in_contact = True
            self.collisions += 1
            _, _, ids = self.world.closest(p[None])
            where = f"centre {d:.3f} m inside it" if inside else f"clearance {d:.3f} m < radius {self.radius} m"
            return [RefereeEvent(t, EventKind.COLLISION, _gate_of(int(ids[0])),
                                 f"hit {self.world.name_of(int(ids[0]))} ({where})")]
        return []

    @property
    def finished(self) -> bool:
        return self.next_gate >= len(self.scenario.gates)


def _gate_of(object_id: int) -> int | None:
    return object_id - GATE_ID0 if GATE_ID0 <= object_id < OBSTACLE_ID0 else None
