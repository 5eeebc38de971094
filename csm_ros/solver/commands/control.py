"""Control: commands queued by the user (node topics) and the named interactions.

Nothing here touches the device until the solver consumes it at a step boundary, so commands
can arrive from any thread between steps.
"""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass

import numpy as np

from csm_ros.solver.commands.interactions import BarrierPlane, Grip, Projectile, interaction_from_spec
from csm_ros.spec.errors import SceneError
from csm_ros.spec.interactions import validate_interaction


class CommandError(ValueError):
    """A command was refused; the message says why."""


#: Largest magnitude of any command coordinate, velocity or radius (SI units). The device works
#: in float32: beyond this, products in the kernels could leave its range (~3e38) and turn into
#: inf / NaN, so such a command is refused instead.
MAX_MAGNITUDE = 1.0e6


def _vec(name: str, value, unit: bool = False) -> np.ndarray:
    try:
        a = np.asarray(value, dtype=np.float64).reshape(3)
    except (TypeError, ValueError, OverflowError):
        raise CommandError(f"{name}: expected 3 finite numbers, got {value!r}") from None
    if not np.all(np.isfinite(a)):
        raise CommandError(f"{name}: values must be finite, got {a.tolist()}")
    if not unit and float(np.max(np.abs(a))) > MAX_MAGNITUDE:
        raise CommandError(f"{name}: |value| must be <= {MAX_MAGNITUDE:g} (SI units), got {a.tolist()}")
    if unit:
        big = float(np.max(np.abs(a)))
        if big < 1e-9:
            raise CommandError(f"{name}: must be a non-zero direction")
        a = a / big  # scale first: the norm of (0, 0, 1e308) would overflow
        a = a / float(np.linalg.norm(a))
    return a


def _number(name: str, value) -> float:
    if isinstance(value, (bool, str, bytes)):
        raise CommandError(f"{name}: expected a number, got {value!r}")
    try:
        return float(value)
    except (TypeError, ValueError, OverflowError):
        raise CommandError(f"{name}: expected a finite number, got {value!r}") from None


def _positive(name: str, value) -> float:
    f = _number(name, value)
    if not math.isfinite(f) or f <= 0.0:
        raise CommandError(f"{name}: must be a finite positive number, got {value!r}")
    if f > MAX_MAGNITUDE:
        raise CommandError(f"{name}: must be <= {MAX_MAGNITUDE:g}, got {value!r}")
    return f


@dataclass
class Impulse:
    center: np.ndarray      # (3,) [m]
    radius: float           # [m]
    linear: np.ndarray      # (3,) velocity change [m/s]
    angular: np.ndarray     # (3,) angular velocity change about `center` [rad/s]


class Control:
    """Queued impulses (consumed once) and the named interactions of a running scene.

    `interactions` maps a unique name to a `Grip`, `BarrierPlane`, `Cylinder` or `Projectile`
    (interactions.py), in insertion order. Scene interactions are added at load; the node adds,
    moves and removes them by name while the simulation runs. Every method validates its input
    and raises `CommandError` with the reason, leaving the control unchanged.
    """

    #: Projectiles farther than this from the origin are dropped [m].
    PROJECTILE_RANGE = 1.0e4

    def __init__(self):
        self._lock = threading.Lock()
        self.impulses: list[Impulse] = []
        self.interactions: dict[str, object] = {}
        self.version = 0  # bumps whenever the interaction set changes (the solver re-uploads)
        self._serial = 0
        #: Simulated time of the last step boundary [s]: the default time of timed commands.
        self.time = 0.0
        #: Projectiles are dropped this long after their birth [s] (`projectile.lifetime`).
        self.projectile_lifetime = math.inf
        #: At most this many projectiles at once; more are refused (`projectile.max_count`; None: no cap).
        self.max_projectiles: int | None = None
        #: Projectiles dropped so far because their lifetime ended or they left the scene.
        self.expired_projectiles = 0

    # -- impulses -----------------------------------------------------------------------------
    def add_impulse(self, center, radius, linear, angular=(0.0, 0.0, 0.0)) -> None:
        imp = Impulse(_vec("impulse.center", center), _positive("impulse.radius", radius),
                      _vec("impulse.linear", linear), _vec("impulse.angular", angular))
        with self._lock:
            self.impulses.append(imp)

    def take_impulses(self) -> list[Impulse]:
        with self._lock:
            out, self.impulses = self.impulses, []
        return out

    # -- named interactions -------------------------------------------------------------------
    def add(self, name: str, interaction) -> None:
        """Add or replace the interaction `name` (an object of interactions.py)."""
        if not isinstance(name, str) or not name.strip():
            raise CommandError("interaction: a non-empty name is required")
        with self._lock:
            self.interactions[name] = interaction
            self.version += 1

    def add_spec(self, spec: dict, time: float | None = None) -> str:
        """Add a scene-format interaction dict (validated like a scene file) born at simulated
        time `time` [s] (default: the current step boundary, `time`). Returns its name."""
        try:
            spec = validate_interaction(None, "interaction", spec, self._next_name(str(spec.get("type", "item"))
                                                                                 if isinstance(spec, dict) else "item"))
        except SceneError as exc:
            raise CommandError(f"{exc.key}: {exc.reason}") from None
        item = interaction_from_spec(spec, birth=self._time(time))
        if isinstance(item, Projectile):
            self._check_projectile_cap(spec["name"])
        self.add(spec["name"], item)
        return spec["name"]

    def _time(self, time: float | None) -> float:
        if time is None:
            return self.time
        t = _number("time", time)
        if not math.isfinite(t):
            raise CommandError(f"time: must be finite, got {time!r}")
        return t

    def _check_projectile_cap(self, name: str) -> None:
        cap = self.max_projectiles
        if cap is None or isinstance(self.interactions.get(name), Projectile):
            return  # (replacing a projectile by name adds none)
        count = sum(isinstance(v, Projectile) for v in self.snapshot()[0].values())
        if count >= cap:
            raise CommandError(f"projectile: {count} projectiles fly already (projectile.max_count = {cap}); "
                               "raise it or wait for projectile.lifetime to end some")

    def remove(self, name: str) -> None:
        with self._lock:
            if name not in self.interactions:
                raise CommandError(f"unknown interaction '{name}'")
            del self.interactions[name]
            self.version += 1

    def get(self, name: str):
        return self.interactions.get(name)

    def _next_name(self, prefix: str) -> str:
        with self._lock:
            while True:
                self._serial += 1
                name = f"{prefix}_{self._serial}"
                if name not in self.interactions:
                    return name

    def add_projectile(self, start, velocity, radius, momentum_scale=0.0, time: float | None = None,
                       name: str | None = None) -> str:
        """Spawn a sphere at `start` [m] at simulated time `time` [s] (default: the current step
        boundary) flying with `velocity` [m/s]. Refused beyond `max_projectiles`."""
        ms = _number("projectile.momentum_scale", momentum_scale)
        if not math.isfinite(ms) or ms < 0.0 or ms > MAX_MAGNITUDE:
            raise CommandError(f"projectile.momentum_scale: must be finite, >= 0 and <= {MAX_MAGNITUDE:g}, "
                               f"got {momentum_scale!r}")
        pr = Projectile(_vec("projectile.start", start), _vec("projectile.velocity", velocity),
                        _positive("projectile.radius", radius), ms, self._time(time))
        name = name or self._next_name("projectile")
        self._check_projectile_cap(name)
        self.add(name, pr)
        return name

    def set_plane(self, name: str, point, normal, velocity=(0.0, 0.0, 0.0), time: float | None = None) -> bool:
        """Add or move the barrier plane `name` through `point` [m] at simulated time `time` [s]
        (default: the current step boundary).
        A moving plane grip of that name is re-aimed instead (its held set, by rest position,
        is kept; its velocity becomes the normal part of `velocity`). Returns True if new."""
        if not isinstance(name, str) or not name.strip():
            raise CommandError("plane: a non-empty name is required")
        point, normal = _vec("plane.point", point), _vec("plane.normal", normal, unit=True)
        velocity = _vec("plane.velocity", velocity)
        current = self.interactions.get(name)
        if isinstance(current, Grip):
            if current.kind != "moving_plane":
                raise CommandError(f"plane: '{name}' is a {current.kind}; change it on the interaction topic")
            grip = Grip("moving_plane", normal, current.offset, float(normal @ velocity), normal, current.center,
                        current.lifetime, current.birth, current.width)
            self.add(name, grip)
            return False
        if current is not None and not isinstance(current, BarrierPlane):
            raise CommandError(f"plane: '{name}' is a {type(current).__name__.lower()}, not a plane")
        self.add(name, BarrierPlane(point, normal, velocity, self._time(time)))
        return current is None

    def remove_plane(self, name: str) -> None:
        if not isinstance(self.interactions.get(name), (BarrierPlane, Grip)):
            raise CommandError(f"plane: unknown plane '{name}'")
        self.remove(name)

    def has_plane(self, name: str) -> bool:
        return isinstance(self.interactions.get(name), (BarrierPlane, Grip))

    # -- per step -----------------------------------------------------------------------------
    def advance(self, time: float) -> None:
        """At a step boundary (`time`: simulated time after the step [s]): drop projectiles whose
        lifetime ended or that left the scene."""
        with self._lock:
            self.time = float(time)
            gone = [k for k, v in self.interactions.items() if isinstance(v, Projectile)
                    and (time - v.birth > self.projectile_lifetime
                         or float(np.max(np.abs(v.center_at(time)))) > self.PROJECTILE_RANGE)]
            for k in gone:
                del self.interactions[k]
            if gone:
                self.version += 1
                self.expired_projectiles += len(gone)

    def snapshot(self) -> tuple[dict, int]:
        """A consistent copy of the interaction dict and its version."""
        with self._lock:
            return dict(self.interactions), self.version

    def of_type(self, cls) -> dict:
        """The interactions that are instances of `cls`, by name."""
        with self._lock:
            return {k: v for k, v in self.interactions.items() if isinstance(v, cls)}
