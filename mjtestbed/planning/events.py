"""The true field over time: ``[[field.events]]`` change the parameters a while the robots fly.

The robots' model is the paper's (Assumption II.2): phi(q, t) = K(q)^T a(t) with the basis K fixed and
known. An event changes the *true* a only, so the matching condition still holds at every moment and
the adaptive law can, in principle, learn the new a again (the point of the life-long issue).

Two kinds of event, each starting at a flight time and lasting ``duration`` seconds (0 = at once):

- ``set``: a_j moves linearly from its value at the event's start to the event's value, for every
  listed j. A hot spot appears (0 -> v), vanishes (v -> 0) or changes strength; a "move" is one event
  that sets the old spot to 0 and a new one to v.
- ``drift``: the hot spot at basis centre ``source`` slides along the straight line to centre
  ``target`` at ``speed`` (environment units / s), keeping its strength s = a_source at the start.
  With the basis fixed, a spot between centres is not representable exactly; we represent it as
  its strength spread over the four lattice centres around its position p(t) with bilinear weights
  (they sum to 1 and their weighted mean of the centres is p(t) itself), so the field's total
  parameter mass stays s and its "centre of mass" in parameter space moves at exactly ``speed``
  along the line. At the end the whole strength sits on ``target``. a stays >= 0 throughout.

Events do not overlap (the scenario checks it: each starts after the previous one has ended), so
a(t) is the events applied in order, the running one by the fraction of its duration elapsed.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

from mjtestbed.planning.field import grid_centres


def bilinear_weights(point: np.ndarray, grid: int) -> np.ndarray:
    """Weights (grid*grid,) over the lattice centres of ``grid_centres(grid)`` that interpolate ``point``
    bilinearly: non-negative, summing to 1, with sum_j w_j mu_j = point inside the lattice's hull."""
    weights = np.zeros(grid * grid)
    if grid == 1:
        weights[0] = 1.0
        return weights
    g = np.clip(np.asarray(point, dtype=float) * grid - 0.5, 0.0, grid - 1.0)  # lattice coordinates
    i = np.minimum(np.floor(g).astype(int), grid - 2)  # lower-left cell corner (column, row)
    f = g - i
    for dc, dr in ((0, 0), (1, 0), (0, 1), (1, 1)):
        w = (f[0] if dc else 1 - f[0]) * (f[1] if dr else 1 - f[1])
        weights[(i[1] + dr) * grid + (i[0] + dc)] += w  # row by row, x fastest (field.grid_centres)
    return weights


class FieldSchedule:
    """a(t) of the true field from the base parameters and the scenario's events.

    Args:
      base: (m,) a before the first event.
      grid: the basis lattice size (m = grid * grid, centres field.grid_centres(grid)).
      events: the scenario's events (attributes time, kind, indices, values, ramp, source, target,
        speed; indices 1-based), in time order and not overlapping.
    """

    def __init__(self, base: np.ndarray, grid: int, events: Sequence):
        self.base = np.asarray(base, dtype=float).copy()
        self.grid = int(grid)
        self.centres = grid_centres(self.grid)
        self.events = tuple(events)
        self.starts = np.array([float(e.time) for e in self.events])
        self.durations = np.array([self.duration(e) for e in self.events])
        self.ends = self.starts + self.durations
        # a at the start of each event (before it), and after the last one
        self._before = []
        a = self.base
        for event in self.events:
            self._before.append(a)
            a = self._apply(event, a, 1.0)
        self.final = a

    def duration(self, event) -> float:
        if event.kind == "drift":
            distance = float(np.linalg.norm(self.centres[event.target - 1] - self.centres[event.source - 1]))
            return distance / float(event.speed)
        return float(event.ramp)

    def _apply(self, event, before: np.ndarray, fraction: float) -> np.ndarray:
        """a after ``fraction`` (0..1) of ``event`` applied to ``before``."""
        a = before.copy()
        if event.kind == "drift":
            source, target = event.source - 1, event.target - 1
            strength = before[source]
            point = self.centres[source] + fraction * (self.centres[target] - self.centres[source])
            a[source] -= strength
            a += strength * bilinear_weights(point, self.grid)
            return np.maximum(a, 0.0)  # only rounding can undercut 0 here
        for j, value in zip(event.indices, event.values):
            a[j - 1] = before[j - 1] + fraction * (float(value) - before[j - 1])
        return a

    def last_started(self, time: float) -> int:
        """Index of the last event started at ``time`` (start <= time), or -1."""
        return int(np.searchsorted(self.starts, time + 1e-12, side="right")) - 1

    def parameters(self, time: float) -> np.ndarray:
        """The true a (m,) at flight time ``time``."""
        k = self.last_started(time)
        if k < 0:
            return self.base.copy()
        duration = self.durations[k]
        fraction = 1.0 if duration <= 0 else min(1.0, (time - self.starts[k]) / duration)
        return self._apply(self.events[k], self._before[k], fraction)

    def in_transition(self, time: float) -> bool:
        """True while an event is running (started and not yet ended)."""
        k = self.last_started(time)
        return k >= 0 and time < self.ends[k] - 1e-12

    def ever_active(self, samples: int = 200) -> np.ndarray:
        """(m,) bool: the parameters positive at some time. A ramp interpolates its end points, so its
        values are positive iff one end is; a drift passes its lattice cells, sampled along the line."""
        active = self.base > 0
        for k, event in enumerate(self.events):
            fractions = np.linspace(0.0, 1.0, samples if event.kind == "drift" else 2)
            for f in fractions:
                active |= self._apply(event, self._before[k], float(f)) > 0
        return active
