"""The `[flight]` profiles: named groups of real-flight constants, each overridable on its own.

`ideal` (no effect: the controller reads the simulator's truth and model), `lab` (the paper's setting:
quadrotors under motion capture, the default for physics runs) and `outdoor` (lab with GNSS-class
positioning and a default wind). Every constant's source is in assets/quadrotor/README.md ("Flight
profiles"). Data and bounds only, so the scenario can validate `[flight]` without importing the
models (mjtestbed/flight/realism.py flies them).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

PROFILES = ("ideal", "lab", "outdoor")

# name -> (low, high, unit, meaning); the bounds are what the estimator, the buffers and the
# physics can hold (a 1 m noise or a 0.5 s latency flies nowhere on a 2 m arena).
LIMITS = {
    "mocap_rate": (1.0, 1000.0, "Hz", "motion-capture (or GNSS) fix rate"),
    "mocap_latency": (0.0, 0.5, "s", "motion capture to the estimator"),
    "mocap_position_std": (0.0, 0.1, "m", "motion-capture position noise per axis"),
    "attitude_std": (0.0, 0.5, "rad", "attitude measurement noise per axis"),
    "gnss_rate": (1.0, 1000.0, "Hz", "GNSS fix rate (outdoor)"),
    "gnss_latency": (0.0, 0.5, "s", "GNSS fix latency (outdoor)"),
    "gnss_position_std": (0.0, 1.0, "m", "GNSS position white noise per axis and fix (outdoor)"),
    "gnss_drift_std": (0.0, 1.0, "m", "GNSS slowly varying position error, its std per axis (outdoor)"),
    "gnss_drift_time": (0.1, 1e5, "s", "correlation time of that error (first-order Gauss-Markov)"),
    "imu_accel_std": (0.0, 10.0, "m/s^2", "accelerometer white noise per sample"),
    "imu_gyro_std": (0.0, 1.0, "rad/s", "gyro white noise per sample"),
    "imu_accel_bias": (0.0, 2.0, "m/s^2", "accelerometer bias std per axis (constant per robot)"),
    "imu_gyro_bias": (0.0, 0.5, "rad/s", "gyro bias std per axis (constant per robot)"),
    "radio_latency": (0.0, 0.5, "s", "rotor commands to the motors"),
    "mass_error": (0.0, 0.5, "1", "relative error of the controller's mass"),
    "inertia_error": (0.0, 0.5, "1", "relative error of the controller's inertia, per axis"),
    "thrust_coef_scatter": (0.0, 0.3, "1", "relative std of each real rotor's thrust per command"),
    "motor_time_constant_error": (0.0, 0.9, "1", "relative error of the controller's motor lag"),
    "battery_sag": (0.0, 0.5, "1", "fraction of thrust per command lost over battery_sag_duration"),
    "battery_sag_duration": (1.0, 1e5, "s", "flight time over which battery_sag is lost"),
    "wind_speed": (0.0, 20.0, "m/s", "mean wind along +x when world.wind_speed and gust_intensity are 0"),
    "gust_intensity": (0.0, 10.0, "m/s", "gust std when world.wind_speed and gust_intensity are 0"),
}
CONSTANTS = tuple(LIMITS)

_NO_EFFECTS = {name: 0.0 for name in CONSTANTS} | {
    "mocap_rate": 100.0, "gnss_rate": 10.0, "gnss_drift_time": 115.0, "battery_sag_duration": 420.0}
_LAB = _NO_EFFECTS | {
    "mocap_rate": 100.0, "mocap_latency": 0.010, "mocap_position_std": 0.0005, "attitude_std": 0.005,
    "imu_accel_std": 0.1, "imu_gyro_std": 0.005, "imu_accel_bias": 0.05, "imu_gyro_bias": 0.005,
    "radio_latency": 0.004, "mass_error": 0.03, "inertia_error": 0.1, "thrust_coef_scatter": 0.01,
    "motor_time_constant_error": 0.2, "battery_sag": 0.05, "battery_sag_duration": 420.0,
    "gnss_rate": 10.0, "gnss_latency": 0.05, "gnss_position_std": 0.005, "gnss_drift_std": 0.014,
    "gnss_drift_time": 115.0,
}
PROFILE_CONSTANTS = {
    "ideal": _NO_EFFECTS,
    "lab": _LAB,
    "outdoor": _LAB | {"attitude_std": 0.02, "wind_speed": 1.0, "gust_intensity": 0.3},
}


@dataclass(frozen=True)
class FlightRealism:
    """A profile's resolved constants (SI units; `LIMITS` gives each one's meaning and bounds).

    `positioning` follows from the profile: "truth" (ideal), "mocap" (lab), "gnss" (outdoor: position
    at gnss_rate / gnss_latency, its error a slowly varying part (gnss_drift_std, gnss_drift_time) plus
    white noise (gnss_position_std); attitude at the same rate with attitude_std).
    """

    profile: str = "ideal"
    mocap_rate: float = 100.0
    mocap_latency: float = 0.0
    mocap_position_std: float = 0.0
    attitude_std: float = 0.0
    gnss_rate: float = 10.0
    gnss_latency: float = 0.0
    gnss_position_std: float = 0.0
    gnss_drift_std: float = 0.0
    gnss_drift_time: float = 115.0
    imu_accel_std: float = 0.0
    imu_gyro_std: float = 0.0
    imu_accel_bias: float = 0.0
    imu_gyro_bias: float = 0.0
    radio_latency: float = 0.0
    mass_error: float = 0.0
    inertia_error: float = 0.0
    thrust_coef_scatter: float = 0.0
    motor_time_constant_error: float = 0.0
    battery_sag: float = 0.0
    battery_sag_duration: float = 420.0
    wind_speed: float = 0.0
    gust_intensity: float = 0.0

    def __post_init__(self):
        if self.profile not in PROFILES:
            raise ValueError(f"flight.profile must be one of {', '.join(PROFILES)}, got {self.profile!r}")
        for name, (low, high, unit, _) in LIMITS.items():
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and low <= value <= high):
                raise ValueError(f"flight.{name} must be a number in [{low:g}, {high:g}] {unit}, got {value!r}")

    @classmethod
    def resolve(cls, profile: str, overrides=None) -> "FlightRealism":
        """The profile's constants with `overrides` (name -> value) put over them."""
        if profile not in PROFILES:
            raise ValueError(f"flight.profile must be one of {', '.join(PROFILES)}, got {profile!r}")
        overrides = dict(overrides or {})
        for name in overrides:
            if name not in LIMITS:
                raise ValueError(f"flight.{name} is not a known setting; allowed: profile, {', '.join(sorted(LIMITS))}")
        return cls(profile=profile, **(PROFILE_CONSTANTS[profile] | overrides))

    @property
    def estimated(self) -> bool:
        """Whether the controller flies on estimates (every profile but ideal)."""
        return self.profile != "ideal"

    @property
    def positioning(self) -> str:
        return {"ideal": "truth", "lab": "mocap", "outdoor": "gnss"}[self.profile]

    def fix(self) -> tuple[float, float, float]:
        """(rate Hz, latency s, white-noise std m per axis) of the position fix the estimator corrects with."""
        if self.positioning == "gnss":
            return self.gnss_rate, self.gnss_latency, self.gnss_position_std
        return self.mocap_rate, self.mocap_latency, self.mocap_position_std

    def fix_drift(self) -> tuple[float, float]:
        """(std m per axis, correlation time s) of the fix's slowly varying error: GNSS only (a motion
        capture system's error is white at its sub-millimetre level; std 0 = none)."""
        if self.positioning == "gnss":
            return self.gnss_drift_std, self.gnss_drift_time
        return 0.0, math.inf

    def fix_error_std(self) -> float:
        """The fix's whole position error std per axis (white and slowly varying): what the receiver
        reports as its accuracy, hence the estimator's measurement noise and the learning's band."""
        return math.hypot(self.fix()[2], self.fix_drift()[0])

    def steps(self, seconds: float, physics_dt: float) -> int:
        """A latency in whole physics steps (rounded to the nearest)."""
        return int(round(seconds / physics_dt))

    def check_rates(self, physics_dt: float) -> None:
        """The fix period must be a whole number of physics steps (ValueError naming the field)."""
        if not self.estimated:
            return
        rate = self.fix()[0]
        name = "gnss_rate" if self.positioning == "gnss" else "mocap_rate"
        ratio = 1.0 / (rate * physics_dt)
        if abs(ratio - round(ratio)) > 1e-6 or round(ratio) < 1:
            raise ValueError(f"flight.{name} must divide the physics rate 1/world.physics_dt = "
                             f"{1 / physics_dt:g} Hz, got {rate!r}")

    def as_dict(self) -> dict:
        """For summary.json `flight`: the profile, how position is measured, every constant."""
        return {"profile": self.profile, "positioning": self.positioning,
                **{name: getattr(self, name) for name in CONSTANTS}}
