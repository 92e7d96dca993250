"""Seeded wind: a mean wind plus Ornstein-Uhlenbeck gusts, one independent gust per robot."""

from __future__ import annotations

import dataclasses

import numpy as np


@dataclasses.dataclass(frozen=True, eq=False)
class WindParams:
    """An optional wind disturbance.

    The air velocity seen by robot r is `mean + g_r(t)`, with g_r an Ornstein-Uhlenbeck process
    per axis (stationary standard deviation `gust_std`, correlation time `gust_time_constant`),
    independent between robots and axes. It acts through the robot's linear drag: the force is
    D (w - v) in the body frame, so a robot at rest in a 1 m/s wind feels D * 1 m/s.

    Attributes:
        mean: (3,) mean wind velocity in the world frame, m/s.
        gust_std: stationary standard deviation of each gust component, m/s (0: steady wind).
        gust_time_constant: correlation time of the gusts, s.
    """

    mean: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(3))
    gust_std: float = 0.0
    gust_time_constant: float = 1.0

    def __post_init__(self):
        mean = np.array(self.mean, dtype=float)
        if mean.shape != (3,) or not np.all(np.isfinite(mean)):
            raise ValueError(f"WindParams.mean: expected 3 finite numbers (m/s), got {self.mean!r}")
        if not (np.isfinite(self.gust_std) and self.gust_std >= 0):
            raise ValueError(f"WindParams.gust_std: expected a number >= 0 (m/s), got {self.gust_std!r}")
        if not (np.isfinite(self.gust_time_constant) and self.gust_time_constant > 0):
            raise ValueError("WindParams.gust_time_constant: expected a number > 0 (s), "
                             f"got {self.gust_time_constant!r}")
        mean.setflags(write=False)
        object.__setattr__(self, "mean", mean)


class Gusts:
    """Exact discretisation of the OU gusts of `n_robots` robots on a fixed time step.

    g_{k+1} = a g_k + gust_std sqrt(1 - a^2) xi_k, a = exp(-dt / T), xi_k ~ N(0, I): exact for
    any dt, so the statistics do not depend on the physics step.
    """

    def __init__(self, params: WindParams, n_robots: int, dt: float, rng: np.random.Generator):
        self._params = params
        self._rng = rng
        self._a = float(np.exp(-dt / params.gust_time_constant))
        self._b = params.gust_std * float(np.sqrt(1.0 - self._a**2))
        self._gust = np.zeros((n_robots, 3))

    def reset(self) -> None:
        """Draws the gusts from their stationary distribution (zero when gust_std is 0)."""
        if self._params.gust_std > 0:
            self._gust = self._params.gust_std * self._rng.standard_normal(self._gust.shape)

    def advance(self) -> None:
        """Moves the gusts on by one time step."""
        if self._params.gust_std > 0:
            self._gust = self._a * self._gust + self._b * self._rng.standard_normal(self._gust.shape)

    def advance_with(self) -> tuple[np.ndarray, float, float, np.ndarray]:
        """What a compiled stepping loop needs to run `advance` itself, step by step: (the gust state
        (n_robots, 3), updated in place as g <- a g + b xi, a, b, the mean (3,)). Its xi come from
        `draws`."""
        return self._gust, self._a, self._b, self._params.mean

    def draws(self, steps: int) -> np.ndarray:
        """The xi of the next `steps` calls of `advance`, (steps, n_robots, 3), drawn at once: the same
        numbers in the same order as the calls would draw (a Generator fills its output in order);
        (0, n_robots, 3) for a steady wind, which draws none."""
        if self._params.gust_std > 0:
            return self._rng.standard_normal((steps, *self._gust.shape))
        return np.zeros((0, *self._gust.shape))

    def velocities(self) -> np.ndarray:
        """(n_robots, 3) air velocity at each robot in the world frame, m/s."""
        return self._params.mean + self._gust
