"""Memory limits: the limit a run keeps to (`memory_limit`: an explicit size, the
environment variable named by `MAX_MEMORY_ENV`, else a share of the memory available),
sizes as written on a command line (`parse_size`), and the running count of what a staged
problem holds against it (`Budget`)."""

from ._limits import (
    MAX_MEMORY_ENV as MAX_MEMORY_ENV,
    Budget as Budget,
    memory_limit as memory_limit,
    parse_size as parse_size,
)
