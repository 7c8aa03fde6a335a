"""Errors raised by the planner. Each subclasses a builtin so callers can catch broadly."""


class PlannerError(RuntimeError):
    """Base class for planner failures that are not bad input."""


class InputError(ValueError):
    """An input array or value is malformed (shape, dtype, NaN/inf, empty)."""


class CloudError(InputError):
    """A point cloud is malformed."""


class NoFeasiblePath(PlannerError):
    """No viewpoint sequence reaches the last layer of the DAG within r_max."""
