"""The `physics` fleet: N MJCF quadrotors in MuJoCo, each flown by its flight controller.

Each robot's reference is a `PathFollower` advancing along its current path at its LP speeds (the
same follower the kinematic fleet uses as the robot itself). Per control period: every controller's
`update` with the reference sampled over its horizon; per physics step: every controller's `actuate`
(the inner rate loop), the rotor commands applied, one MuJoCo step.
"""

from __future__ import annotations

import logging
import time
from dataclasses import asdict
from typing import Callable

import numpy as np

import controllers
from controllers.state import FleetState
from mjtestbed.errors import FlightFault
from mjtestbed.flight.fleet import FollowerFleet, reference_from_path
from mjtestbed.flight.frames import WorldFrame
from mjtestbed.flight.world import Arena, WindParams
from mjtestbed.scenario import Scenario

log = logging.getLogger(__name__)


def controller_config(scenario: Scenario) -> dict:
    """The controller's options with the scenario's rates filled in."""
    options = dict(scenario.controller.options)
    options["control_dt"] = scenario.control_dt
    options["physics_dt"] = scenario.world.physics_dt
    return options


def batched_actuate(fleet: list) -> Callable[[FleetState], np.ndarray]:
    """One physics step's rotor commands (N, 4) from the fleet's state: one `actuate_many` call when
    every controller is of one class (the NMPC batches its rate loops), else each one's `actuate`."""
    kinds = {type(controller) for controller in fleet}
    if len(kinds) == 1:
        batched = kinds.pop().actuate_many
        return lambda states: batched(fleet, states)
    return lambda states: np.stack([c.actuate(states.robot(r)) for r, c in enumerate(fleet)])


class PhysicsFleet(FollowerFleet):
    """Robots as rigid bodies in one MuJoCo arena, satisfying `mjtestbed.flight.fleet.Fleet`."""

    def __init__(self, scenario: Scenario, paths: list[np.ndarray], speed: float, frame: WorldFrame):
        super().__init__(paths, speed, frame)
        world = scenario.world
        wind = None
        if world.wind_speed > 0 or world.gust_intensity > 0:
            wind = WindParams(mean=np.array([world.wind_speed, 0.0, 0.0]), gust_std=world.gust_intensity)
        starts = frame.to_world(np.stack([f.position for f in self.followers]))
        self.arena = Arena(len(paths), physics_dt=world.physics_dt, initial_positions=starts, wind=wind,
                           rng=np.random.default_rng(scenario.seed), arena_size=2 * frame.scale)
        self.controllers = [controllers.make(scenario.controller.kind, self.arena.params, controller_config(scenario))
                            for _ in paths]
        self.steps_per_control = scenario.physics_steps_per_control
        self._actuate = batched_actuate(self.controllers)
        self._timing = {"flight.controller_update": 0.0, "flight.inner_loop": 0.0, "flight.physics": 0.0}
        self.arena.reset()
        states = self.arena.fleet_state()
        for r, controller in enumerate(self.controllers):
            controller.reset(states.robot(r))

    def advance(self, dt: float) -> None:
        """Fly one control period of dt seconds (an integer number of physics steps)."""
        steps = int(round(dt / self.arena.physics_dt))
        if steps != self.steps_per_control:
            raise ValueError(f"advance({dt}) must be one control period ({self.steps_per_control} physics steps)")
        clock = time.perf_counter
        t0 = clock()
        states = self.arena.fleet_state()
        for r, (controller, follower) in enumerate(zip(self.controllers, self.followers)):
            controller.update(states.robot(r), reference_from_path(follower, controller.reference_times,
                                                                   frame=self.frame))
        t1 = clock()
        inner = 0.0
        for _ in range(steps):
            start = clock()
            commands = self._actuate(self.arena.fleet_state())
            inner += clock() - start
            self.arena.apply_rotor_thrusts(commands)
            self.arena.step(1)
        t2 = clock()
        self._timing["flight.controller_update"] += t1 - t0
        self._timing["flight.inner_loop"] += inner
        self._timing["flight.physics"] += t2 - t1 - inner
        for follower in self.followers:
            follower.advance(dt)
        crashed = self.arena.crashed()
        if np.any(crashed):
            robots = ", ".join(f"robot_{r}" for r in np.flatnonzero(crashed))
            raise FlightFault(f"{robots} crashed at t = {self.arena.time:.2f} s (contact, upside down or NaN state)")

    def positions(self) -> np.ndarray:
        return self.arena.positions()

    def quaternions(self) -> np.ndarray:
        return self.arena.fleet_state().quaternion

    def timing(self) -> dict[str, float]:
        """Wall seconds in the controllers' update (NMPC solves), their inner loops, and MuJoCo."""
        return dict(self._timing)

    def report(self) -> dict:
        """Controller counters for summary.json (solves, failures, fallbacks, ...)."""
        report = {}
        for r, controller in enumerate(self.controllers):
            stats = controller.stats
            report[f"robot_{r}"] = {**asdict(stats), "last_status": stats.last_status.code}
        return report
