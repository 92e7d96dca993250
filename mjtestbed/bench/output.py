"""Benchmarks of the output layer: rerun logging throughput, offscreen snapshot rendering."""

from __future__ import annotations

import os
import tempfile
import time
from pathlib import Path
from typing import Sequence

import numpy as np

from mjtestbed.bench.timing import median_ms
from mjtestbed.flight.frames import WorldFrame
from mjtestbed.output.recording import RunRecorder
from mjtestbed.output.render import (
    CAMERAS,
    SnapshotRenderer,
    SnapshotState,
    SnapshotStyle,
    snapshot_label,
    write_png,
)


def benchmark_recording(
    path: os.PathLike | str,
    *,
    iterations: int = 1000,
    n_robots: int = 2,
    samples_per_iteration: int = 5,
    n_waypoints: int = 44,
    n_poi: int = 52,
    n_metrics: int = 13,
    flush_rows: int = 5000,
    seed: int = 0,
) -> dict[str, float]:
    """Write a synthetic run of the paper's size to ``path`` (a new file) and time the recorder.

    The run logs ``samples_per_iteration`` robot samples (50 Hz control under a 10 Hz outer loop by
    default) and one plan per iteration. Returns figures: ``log_robots_per_s`` (calls per second of
    wall time spent in log_robots, flushes it triggers included), ``log_plan_us`` (mean per call),
    ``logging_ms_per_iteration`` (every logging call and close, per outer iteration), ``close_ms``
    and ``file_mb``.
    """
    rng = np.random.default_rng(seed)
    frame = WorldFrame()
    poi = rng.uniform(0.05, 0.95, size=(n_poi, 2))
    names = [f"metric_{i}" for i in range(n_metrics)]
    base = [0.5 + 0.3 * rng.uniform(-1, 1, size=(n_waypoints, 2)) for _ in range(n_robots)]
    # inputs made beforehand, so only the recorder is timed
    times = np.arange(iterations * samples_per_iteration) * (0.1 / samples_per_iteration)
    angles = times[:, None] + np.arange(n_robots)
    positions = np.stack([1 + np.cos(angles), 1 + np.sin(angles), np.ones_like(angles)], axis=-1)
    quaternions = np.stack([np.cos(angles / 2), 0 * angles, 0 * angles, np.sin(angles / 2)], axis=-1)
    references = positions + 0.01
    accumulation = np.cumsum(rng.uniform(0, 1, size=(iterations, n_poi)), axis=0)
    plans = [[w + 1e-4 * k for w in base] for k in range(iterations)]
    metrics = [{name: float(k) for name in names} for k in range(iterations)]
    robot_s = plan_s = 0.0
    clock = time.perf_counter
    with RunRecorder(
        path, n_robots=n_robots, frame=frame, poi=poi, footprint_radius=0.12, metric_names=names, flush_rows=flush_rows
    ) as rec:
        for k in range(iterations):
            start = clock()
            for j in range(k * samples_per_iteration, (k + 1) * samples_per_iteration):
                rec.log_robots(times[j], positions=positions[j], quaternions=quaternions[j], references=references[j])
            middle = clock()
            rec.log_plan(k, k * 0.1, waypoints=plans[k], accumulation=accumulation[k], metrics=metrics[k])
            robot_s += middle - start
            plan_s += clock() - middle
        closing = clock()
    close_s = clock() - closing
    return {
        "log_robots_per_s": iterations * samples_per_iteration / robot_s,
        "log_plan_us": 1e6 * plan_s / iterations,
        "logging_ms_per_iteration": 1e3 * (robot_s + plan_s + close_s) / iterations,
        "close_ms": 1e3 * close_s,
        "file_mb": Path(path).stat().st_size / 1e6,
    }


def _benchmark_state(n_robots: int = 2, n_waypoints: int = 44, grid: int = 10) -> SnapshotState:
    """A paper-sized state: N closed paths of n waypoints, a grid x grid POI lattice cut to 52 points."""
    rng = np.random.default_rng(0)
    angles = 2 * np.pi * np.arange(n_waypoints) / n_waypoints
    centres = np.array([[0.3 + 0.4 * r / max(n_robots - 1, 1), 0.5] for r in range(n_robots)])
    waypoints = centres[:, None, :] + 0.25 * np.stack([np.cos(angles), np.sin(angles)], axis=1)[None]
    waypoints = np.clip(waypoints + 0.01 * rng.standard_normal(waypoints.shape), 0.0, 1.0)
    ticks = (np.arange(grid) + 0.5) / grid
    poi = np.stack(np.meshgrid(ticks, ticks), axis=-1).reshape(-1, 2)[:52]
    positions = WorldFrame().to_world(waypoints[:, 0])
    quaternions = np.tile([1.0, 0.0, 0.0, 0.0], (n_robots, 1))
    return SnapshotState(waypoints=waypoints, poi=poi, accumulation=rng.uniform(0, 800, len(poi)),
                         robot_positions=positions, robot_quaternions=quaternions)


def benchmark_render(*, sizes: Sequence[tuple[int, int]] = ((640, 480), (1280, 960)), repeats: int = 10) -> dict:
    """Time per snapshot (median over ``repeats`` renders per camera) at each (width, height) in ``sizes``.

    Figures: ``init_ms_WxH`` (model, GL context), ``snapshot_ms_WxH_<camera>`` (scene update,
    decorations, render and read-back of one image, and its iteration label), ``snapshot_ms_WxH_top_no_shadows`` (the same with
    ``SnapshotStyle(shadows=False)``), ``png_ms_WxH`` (PNG encoding and atomic write), and
    ``gl_renderer``. A paper-sized state: 2 robots x 44 waypoints, 52 points of interest.
    """
    import tempfile

    state = _benchmark_state()
    figures: dict = {}
    with tempfile.TemporaryDirectory() as tmp:
        for width, height in sizes:
            tag = f"{width}x{height}"
            t0 = time.perf_counter()
            renderer = SnapshotRenderer(2, footprint_radius=0.126, width=width, height=height)
            figures[f"init_ms_{tag}"] = 1e3 * (time.perf_counter() - t0)
            with renderer:
                figures["gl_renderer"] = renderer.gl_renderer
                for camera in CAMERAS:
                    renderer.render_state(state, camera=camera)  # warm-up: the first frame sets GL state up
                    # with the iteration label, as a run's snapshots are drawn
                    figures[f"snapshot_ms_{tag}_{camera}"] = median_ms(
                        lambda: renderer.render_state(state, camera=camera, label=snapshot_label(20)), repeats)
                image = renderer.render_state(state)
                figures[f"png_ms_{tag}"] = median_ms(lambda: write_png(Path(tmp) / f"{tag}.png", image),
                                                      max(3, repeats // 2))
            with SnapshotRenderer(2, footprint_radius=0.126, width=width, height=height,
                                  style=SnapshotStyle(shadows=False)) as plain:
                plain.render_state(state)
                figures[f"snapshot_ms_{tag}_top_no_shadows"] = median_ms(lambda: plain.render_state(state), repeats, warm=False)
    return figures


def bench_recording() -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        return benchmark_recording(os.path.join(tmp, "bench.rrd"))


def bench_render() -> dict:
    return benchmark_render()
