"""Where a sweep's children run: `child` (what every backend shares: `run_child`, the `Backend` protocol),
`local` (worker processes on this machine) and `ray_cluster` (Ray tasks)."""

from oprl_cli.backends.child import Backend, ChildResult, Event, usable_cores
from oprl_cli.backends.local import LocalBackend
from oprl_cli.backends.ray_cluster import RayBackend

__all__ = ["Backend", "ChildResult", "Event", "LocalBackend", "RayBackend", "usable_cores"]
