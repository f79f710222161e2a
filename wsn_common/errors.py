"""The project's error tree, drawn once here (httpx style).

::

    WsnError
    ├── ConfigError      a scenario file or CLI override is invalid (names the field)
    ├── MessageError     a peer sent a payload we cannot decode or that breaks the protocol
    ├── TransportError   a Zenoh session cannot be opened (malformed endpoint, busy port)
    └── PlanningError    the planner was asked something impossible (start outside the map, ...)

Malformed peer data is counted and dropped at the I/O boundary; a ``MessageError`` is never
raised out of the event loop.
"""


class WsnError(Exception):
    """Base of every error this project raises on purpose."""


class ConfigError(WsnError):
    """Invalid configuration: the message names the offending field."""


class MessageError(WsnError):
    """A payload from the network could not be decoded or violates the protocol."""


class TransportError(WsnError):
    """A transport could not be opened: the message names the endpoint and why."""


class PlanningError(WsnError):
    """The planner was given an impossible query."""
