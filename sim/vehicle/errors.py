"""Errors raised by the simulated vehicle. Each subclasses a builtin."""


class VehicleError(RuntimeError):
    """The simulated vehicle cannot do what was asked (not a bad argument)."""


class VehicleConfigError(ValueError):
    """A vehicle configuration value or CLI option is malformed."""


class ParamError(KeyError):
    """An unknown parameter name, or a value of the wrong type."""
