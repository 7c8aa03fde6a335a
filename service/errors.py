"""Errors raised by the flight service. Each subclasses a builtin so callers can catch broadly."""

from __future__ import annotations


class ServiceError(RuntimeError):
    """Base class for flight-service failures that are not bad configuration."""


class VehicleError(ServiceError):
    """The vehicle did not do what was asked (connect, health, arm, takeoff, mode change)."""


class VehicleTimeout(VehicleError, TimeoutError):
    """A vehicle operation did not finish within its configured timeout."""


class LinkLost(VehicleError, ConnectionError):
    """No telemetry from the vehicle for longer than the link timeout."""


class TransitionError(ServiceError, ValueError):
    """A flight-state transition that the state machine does not allow."""


class WarmupError(ServiceError):
    """The planner warm-up (``service.warmup``) failed: the service does not arm."""


class AlignmentError(ServiceError):
    """The map, the actor and the vehicle cannot all be inside the geofence: not arming."""
