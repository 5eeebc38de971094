"""Control: commands queued by the user (node topics) for the next step.

Nothing here touches the device until the solver consumes the queue at a step boundary,
so commands can arrive from any thread between steps.
"""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass

import numpy as np


class CommandError(ValueError):
    """A command was refused; the message says why."""


def _vec(name: str, value, unit: bool = False) -> np.ndarray:
    try:
        a = np.asarray(value, dtype=np.float64).reshape(3)
    except (TypeError, ValueError):
        raise CommandError(f"{name}: expected 3 numbers, got {value!r}") from None
    if not np.all(np.isfinite(a)):
        raise CommandError(f"{name}: values must be finite, got {a.tolist()}")
    if unit:
        n = float(np.linalg.norm(a))
        if n < 1e-9:
            raise CommandError(f"{name}: must be a non-zero direction")
        a = a / n
    return a


def _positive(name: str, value) -> float:
    try:
        f = float(value)
    except (TypeError, ValueError):
        raise CommandError(f"{name}: expected a number, got {value!r}") from None
    if not math.isfinite(f) or f <= 0.0:
        raise CommandError(f"{name}: must be a finite positive number, got {value!r}")
    return f


@dataclass
class Impulse:
    center: np.ndarray      # (3,) [m]
    radius: float           # [m]
    linear: np.ndarray      # (3,) velocity change [m/s]
    angular: np.ndarray     # (3,) angular velocity change about `center` [rad/s]


@dataclass
class Projectile:
    start: np.ndarray       # (3,) centre at `birth` [m]
    velocity: np.ndarray    # (3,) [m/s]
    radius: float           # [m]
    momentum_scale: float   # fraction of the velocity given to touched particles per reference step
    birth: float = 0.0      # simulated time it was spawned [s]


@dataclass
class Plane:
    point: np.ndarray       # (3,) a point on the plane [m]
    normal: np.ndarray      # (3,) unit normal pointing into the allowed region
    velocity: np.ndarray    # (3,) plane motion [m/s]


class Control:
    """Queued impulses (consumed once), live projectiles and named barrier planes."""

    #: Projectiles farther than this from the origin are dropped [m].
    PROJECTILE_RANGE = 1.0e4

    def __init__(self):
        self._lock = threading.Lock()
        self.impulses: list[Impulse] = []
        self.projectiles: list[Projectile] = []
        self.planes: dict[str, Plane] = {}
        self.version = 0  # bumps when the projectile or plane set changes (the solver re-uploads)

    def add_impulse(self, center, radius, linear, angular=(0.0, 0.0, 0.0)) -> None:
        imp = Impulse(_vec("impulse.center", center), _positive("impulse.radius", radius),
                      _vec("impulse.linear", linear), _vec("impulse.angular", angular))
        with self._lock:
            self.impulses.append(imp)

    def add_projectile(self, start, velocity, radius, momentum_scale=0.0, time: float = 0.0) -> None:
        ms = float(momentum_scale)
        if not math.isfinite(ms) or ms < 0.0:
            raise CommandError(f"projectile.momentum_scale: must be finite and >= 0, got {momentum_scale!r}")
        pr = Projectile(_vec("projectile.start", start), _vec("projectile.velocity", velocity),
                        _positive("projectile.radius", radius), ms, float(time))
        with self._lock:
            self.projectiles.append(pr)
            self.version += 1

    def set_plane(self, name: str, point, normal, velocity=(0.0, 0.0, 0.0)) -> bool:
        """Add or move the barrier plane `name`. Returns True if it was new."""
        if not isinstance(name, str) or not name:
            raise CommandError("plane: a non-empty name is required")
        pl = Plane(_vec("plane.point", point), _vec("plane.normal", normal, unit=True),
                   _vec("plane.velocity", velocity))
        with self._lock:
            new = name not in self.planes
            self.planes[name] = pl
            self.version += 1
        return new

    def remove_plane(self, name: str) -> None:
        with self._lock:
            if name not in self.planes:
                raise CommandError(f"plane: unknown plane '{name}'")
            del self.planes[name]
            self.version += 1

    def has_plane(self, name: str) -> bool:
        return name in self.planes

    def take_impulses(self) -> list[Impulse]:
        with self._lock:
            out, self.impulses = self.impulses, []
        return out

    def advance(self, dt: float) -> None:
        """Move barrier planes by their velocity; drop projectiles that left the scene."""
        with self._lock:
            for pl in self.planes.values():
                if np.any(pl.velocity):
                    pl.point = pl.point + dt * pl.velocity
                    self.version += 1

    def snapshot(self):
        """Consistent copies of the projectile list and plane dict."""
        with self._lock:
            return list(self.projectiles), dict(self.planes), self.version
