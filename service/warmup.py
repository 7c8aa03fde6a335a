"""Warm every numba kernel before the vehicle is armed, and watch that none compiles after.

The planner's kernels (``planner._render_kernels``, ``planner.clearance``, ...) are numba
functions compiled on first use (``cache=True``: later processes load them from
``NUMBA_CACHE_DIR``). A compile takes seconds and a cache load tens of milliseconds, both
under numba's compiler lock and mostly holding the GIL: on a fresh machine the first replan
took 15 s and the setpoint stream paused 2 s, long past PX4's 1 s offboard-loss timeout.

``warm_up(planner_cfg)`` runs the planner on a small synthetic scene (a ground, a block, an
actor) through every stage that has a kernel: map preparation and clearance field, render
and score, DAG with clearance masks, the smoothing QP and the trajectory check, a repair,
line of sight, a catch-up and a plain chase without a map. The service runs it in a worker
thread while it connects and waits for the vehicle, and arms (or takes control of a vehicle
already in the air) only after it finished; ``darhp warmup`` runs it alone (the systemd
unit's ``ExecStartPre``, or after an install) so that the cache is filled before the first
flight.

``KernelMonitor`` listens to numba's compiler-lock events (every compile and every cache
load takes that lock) and records them with their time, so that the service can log and
count any that happen while armed (``FlightService.status()["kernels"]``).
"""

from __future__ import annotations

import logging
import sys
import threading
import time
from collections import deque
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

log = logging.getLogger(__name__)

__all__ = ["KernelEvent", "KernelMonitor", "WarmupReport", "planner_dispatchers", "warm_up"]


@dataclass(frozen=True, slots=True)
class KernelEvent:
    """One hold of numba's compiler lock (a compile or a cache load)."""

    start_mono_s: float
    duration_s: float
    thread: str


@dataclass(frozen=True, slots=True)
class WarmupReport:
    """What ``warm_up`` did.

    Attributes
    ----------
    start_mono_s, end_mono_s : time.monotonic() at its start and end.
    kernels : numba dispatchers of ``darhp.planner`` (inlined ones excluded).
    compiled, loaded : signatures compiled / loaded from the cache during the warm-up.
    lock_s : total time numba's compiler lock was held during the warm-up.
    cold : dispatchers still without any compiled signature afterwards (names); empty when
        every kernel was warmed.
    plans : safety of each warm-up step's plan ("clear", "repaired", ...), for the log.
    """

    start_mono_s: float
    end_mono_s: float
    kernels: int
    compiled: int
    loaded: int
    lock_s: float
    cold: tuple[str, ...]
    plans: tuple[str, ...]

    @property
    def seconds(self) -> float:
        return self.end_mono_s - self.start_mono_s

    def summary(self) -> str:
        return (
            f"{self.kernels} kernels warm in {self.seconds:.1f} s ({self.compiled} compiled, "
            f"{self.loaded} loaded from the numba cache, compiler lock held {self.lock_s:.1f} s)"
            + (f"; never used: {', '.join(self.cold)}" if self.cold else "")
        )

    def as_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["seconds"] = round(self.seconds, 3)
        return d


def planner_dispatchers() -> dict[str, Any]:
    """Every numba dispatcher defined in ``darhp.planner`` (imports the planner), by name,
    except those inlined into their callers (``inline="always"`` never get their own code)."""
    from numba.core.dispatcher import Dispatcher

    from ..planner import rhp  # noqa: F401  (imports every planner module with kernels)

    out: dict[str, Any] = {}
    for name, mod in list(sys.modules.items()):
        if mod is None or not name.startswith(rhp.__name__.rsplit(".", 1)[0]):
            continue
        for attr, obj in vars(mod).items():
            if isinstance(obj, Dispatcher) and obj.targetoptions.get("inline", "never") != "always":
                if getattr(obj.py_func, "__module__", name) == name:
                    out[f"{name.rsplit('.', 1)[-1]}.{attr}"] = obj
    return out


def _callees(dispatchers: dict[str, Any]) -> set[str]:
    """Names of the dispatchers that other kernels of the same module call: they are compiled
    into their callers (a caller loaded from the cache never compiles them on their own)."""
    out = set()
    for name, d in dispatchers.items():
        mod = name.rsplit(".", 1)[0]
        for ref in d.py_func.__code__.co_names:
            if f"{mod}.{ref}" in dispatchers and f"{mod}.{ref}" != name:
                out.add(f"{mod}.{ref}")
    return out


def _counts(dispatchers: dict[str, Any]) -> tuple[int, int]:
    hits = sum(sum(d._cache_hits.values()) for d in dispatchers.values())
    misses = sum(sum(d._cache_misses.values()) for d in dispatchers.values())
    return hits, misses


class KernelMonitor:
    """Records every hold of numba's compiler lock (``numba:compiler_lock`` events).

    ``install()`` registers the listener (process-wide; ``uninstall()`` removes it).
    ``events_since(t)`` gives the holds that started at or after monotonic time ``t``.
    """

    def __init__(self, maxlen: int = 10_000) -> None:
        from numba.core import event

        self._event = event
        self.events: deque[KernelEvent] = deque(maxlen=maxlen)
        self.count = 0
        self._starts: dict[int, float] = {}
        self._lock = threading.Lock()
        self.on_event: Any = None  # called with each KernelEvent (any thread)
        monitor = self

        class _Listener(event.Listener):
            def on_start(self, ev: Any) -> None:
                monitor._starts[threading.get_ident()] = time.monotonic()

            def on_end(self, ev: Any) -> None:
                t1 = time.monotonic()
                t0 = monitor._starts.pop(threading.get_ident(), t1)
                e = KernelEvent(t0, t1 - t0, threading.current_thread().name)
                with monitor._lock:
                    monitor.events.append(e)
                    monitor.count += 1
                cb = monitor.on_event
                if cb is not None:
                    cb(e)

        self._listener = _Listener()
        self._installed = False

    def install(self) -> KernelMonitor:
        if not self._installed:
            self._event.register("numba:compiler_lock", self._listener)
            self._installed = True
        return self

    def uninstall(self) -> None:
        if self._installed:
            self._event.unregister("numba:compiler_lock", self._listener)
            self._installed = False

    def __enter__(self) -> KernelMonitor:
        return self.install()

    def __exit__(self, *exc: object) -> None:
        self.uninstall()

    def events_since(self, t_mono_s: float) -> list[KernelEvent]:
        with self._lock:
            return [e for e in self.events if e.start_mono_s >= t_mono_s]


# ------------------------------------------------------------------------ the synthetic scene
def _box_surface(
    lo: np.ndarray, hi: np.ndarray, spacing_m: float, rng: np.random.Generator
) -> np.ndarray:
    pts = []
    for ax in range(3):
        o = [a for a in range(3) if a != ax]
        n = int((hi[o[0]] - lo[o[0]]) * (hi[o[1]] - lo[o[1]]) / spacing_m**2) + 1
        for side in (lo[ax], hi[ax]):
            p = rng.uniform(lo, hi, (n, 3))
            p[:, ax] = side
            pts.append(p)
    return np.concatenate(pts)


def _scene(rng: np.random.Generator) -> tuple[Any, Any]:
    """(map cloud, actor cloud): a 28 m ground, a 6 x 7 x 6 m block, a 1.8 m actor."""
    from ..planner.cloud import RgbCloud

    gx, gy = np.meshgrid(np.arange(-14.0, 14.0, 0.3), np.arange(-14.0, 14.0, 0.3))
    ground = np.column_stack([gx.ravel(), gy.ravel(), np.zeros(gx.size)])
    block = _box_surface(np.array([2.0, -6.0, 0.0]), np.array([8.0, 1.0, 6.0]), 0.1, rng)
    xyz = np.concatenate([ground, block])
    rgb = np.concatenate(
        [np.tile([200, 200, 205], (len(ground), 1)), np.tile([150, 60, 40], (len(block), 1))]
    )
    n = 1500
    ang = rng.uniform(0, 2 * np.pi, n)
    actor = np.column_stack([0.25 * np.cos(ang), 0.25 * np.sin(ang), rng.uniform(0.0, 1.8, n)])
    colours = np.tile([30, 40, 160], (n, 1))
    return RgbCloud(xyz, rgb.astype(np.uint8)), RgbCloud(actor, colours.astype(np.uint8))


def _walking(
    v: tuple[float, float, float], p0: tuple[float, float, float], now_s: float
) -> list[Any]:
    from ..planner.geometry import Pose, StampedPose

    vel, start = np.asarray(v), np.asarray(p0)
    heading = float(np.arctan2(vel[1], vel[0]))
    return [
        StampedPose(float(t), Pose.from_xyz_yaw(start + vel * t, heading))
        for t in now_s - (9 - np.arange(10)) / 10.0
    ]


def warm_up(planner_cfg: Any = None) -> WarmupReport:
    """Compile (or load from the numba cache) every planner kernel; see the module docstring.

    Deterministic (seeded scene), no I/O. Takes about a second with a warm cache and tens of
    seconds on a fresh install. Raises whatever the planner raises (a bug, not bad input).
    """
    from ..planner.camera import CameraPose
    from ..planner.clearance import distance_lower_bound
    from ..planner.config import PlannerConfig
    from ..planner.geometry import VehicleState
    from ..planner.render import render_view
    from ..planner.rhp import RecedingHorizonPlanner, prepare_map
    from .failsafe import clear_hold_point

    cfg = planner_cfg if planner_cfg is not None else PlannerConfig()
    t0 = time.monotonic()
    dispatchers = planner_dispatchers()
    hits0, misses0 = _counts(dispatchers)
    with KernelMonitor() as mon:
        rng = np.random.default_rng(11)
        map_cloud, actor_cloud = _scene(rng)
        prepared = prepare_map(map_cloud, cfg)
        plans: list[str] = []

        def fly(
            rhp: Any,
            start: VehicleState,
            v: tuple[float, float, float],
            p0: tuple[float, float, float],
            steps: int,
        ) -> None:
            veh = start
            for k in range(steps):
                t = 0.5 * k
                res = rhp.step(_walking(v, p0, t), t, veh)
                if res.plan is None:
                    plans.append("none")
                    return
                plans.append(str(res.plan.safety))
                sp = res.plan.sample(t + 0.5)
                veh = VehicleState(sp.p_enu_m, sp.v_enu_m_s, sp.a_enu_m_s2, sp.yaw_rad)

        def state(
            p: tuple[float, float, float],
            v: tuple[float, float, float] = (0.0, 0.0, 0.0),
            yaw: float = 0.0,
        ) -> VehicleState:
            return VehicleState(np.asarray(p, float), np.asarray(v, float), np.zeros(3), yaw)

        # detection-aware chase beside the block (render, score, DAG masks, QP, checks)
        chase = RecedingHorizonPlanner(cfg)
        chase.set_prepared_map(prepared)
        chase.set_actor_cloud(actor_cloud)
        fly(chase, state((-6.0, 6.0, 3.0)), (0.6, 0.0, 0.0), (-6.0, 10.0, 0.0), 6)
        # rushing east past the block's corner: the smoothed curve clips it -> a repair
        repair = RecedingHorizonPlanner(cfg)
        repair.set_prepared_map(prepared)
        fly(repair, state((-1.0, 2.4, 3.0), (4.0, 0.0, 0.0)), (0.0, 0.5, 0.0), (0.0, 4.0, 0.0), 1)
        # far behind, the block on the straight line: the catch-up corridor
        far = RecedingHorizonPlanner(cfg)
        far.set_prepared_map(prepared)
        far.set_actor_cloud(actor_cloud)
        fly(far, state((12.0, -3.0, 3.0)), (-0.6, 0.0, 0.0), (-12.0, -3.0, 0.0), 2)
        # no map: the plain chase (lambda = 0)
        fly(
            RecedingHorizonPlanner(cfg), state((5.0, 0.0, 3.0)), (0.8, 0.0, 0.0), (0.0, 0.0, 0.0), 2
        )
        # the public helpers the planner's steps do not call (plots, tools)
        render_view(
            cfg.render.camera(),
            CameraPose.look_at(np.array([-6.0, 6.0, 3.0]), np.array([0.0, 0.0, 1.0])),
            prepared.background,
            actor_cloud,
        )
        if prepared.clearance is not None:
            distance_lower_bound(prepared.clearance, np.array([[0.0, 0.0, 2.0]]))
            # the failsafe's hold-point check (segments_clear: the planner's graph calls its
            # kernel from a fused one, so a replan no longer compiles its dispatcher)
            clear_hold_point(
                np.array([-6.0, 6.0, 3.0]), np.array([-5.0, 5.0, 3.0]), prepared.clearance, 1.0
            )
        lock_s = sum(e.duration_s for e in mon.events)
    hits1, misses1 = _counts(dispatchers)
    cold = tuple(
        sorted(
            name
            for name, d in dispatchers.items()
            if not d.overloads and name not in _callees(dispatchers)
        )
    )
    report = WarmupReport(
        t0,
        time.monotonic(),
        len(dispatchers),
        misses1 - misses0,
        hits1 - hits0,
        lock_s,
        cold,
        tuple(plans),
    )
    if cold:
        log.warning(
            "warm-up left %d kernel(s) unused (they would compile in flight): %s",
            len(cold),
            ", ".join(cold),
        )
    return report


# ------------------------------------------------------------------------ darhp warmup
