"""Physics throughput of the Arena: steps per second for N quadrotors."""

from __future__ import annotations

import platform
import time

import mujoco
import numpy as np

from mjtestbed.flight.world.arena import Arena
from mjtestbed.flight.world.wind import WindParams


def benchmark_physics(n_robots: int, *, seconds: float = 5.0, physics_dt: float = 0.002,
                      wind: bool = False, seed: int = 0) -> dict:
    """Times `seconds` of simulated flight of `n_robots` hovering quadrotors.

    Three figures, each in physics steps per second (wall clock): `steps_per_second_single`
    calls `Arena.step(1)` with fresh noisy thrust commands every step (the cost seen by an inner
    loop at the physics rate); `steps_per_second_batched` calls `Arena.step(n)` once per 10 ms
    control period; `realtime_factor` is simulated over wall time in the single-step mode.

    Args:
        n_robots: number of quadrotors.
        seconds: simulated time per mode, s.
        physics_dt: physics step, s.
        wind: fly in a gusty wind (per-step Python work for the gusts).
        seed: seed of the commands' noise and of the gusts.
    """
    rng = np.random.default_rng(seed)
    wind_params = WindParams(mean=np.array([0.5, 0.0, 0.0]), gust_std=0.3) if wind else None
    arena = Arena(n_robots, physics_dt=physics_dt, wind=wind_params, rng=rng)
    n_steps = max(1, int(round(seconds / physics_dt)))
    hover = arena.params.hover_thrust
    noise = 0.002 * rng.standard_normal((n_steps, n_robots, 4))

    start = time.perf_counter()
    for k in range(n_steps):
        arena.apply_rotor_thrusts(hover + noise[k])
        arena.step(1)
    single = time.perf_counter() - start

    arena.reset()
    per_period = max(1, int(round(0.01 / physics_dt)))
    n_periods = max(1, n_steps // per_period)
    start = time.perf_counter()
    for k in range(n_periods):
        arena.apply_rotor_thrusts(hover + noise[k])
        arena.step(per_period)
    batched = time.perf_counter() - start

    return {
        "n_robots": n_robots,
        "physics_dt": physics_dt,
        "wind": wind,
        "steps": n_steps,
        "steps_per_second_single": n_steps / single,
        "steps_per_second_batched": n_periods * per_period / batched,
        "realtime_factor": n_steps * physics_dt / single,
        "mujoco": mujoco.__version__,
        "machine": f"{platform.machine()}, {platform.processor() or platform.system()}",
    }


if __name__ == "__main__":  # python -m mjtestbed.bench.physics
    import json

    for n in (2, 8):
        for with_wind in (False, True):
            print(json.dumps(benchmark_physics(n, wind=with_wind)))
