"""Trial status codes: errors are data inside jit (STYLE §8).

A trial's `status` is one of these small integers while it runs on the device
and its name in the result table.
"""

RUNNING = 0
OK = 1
TIMEOUT = 2
PLANNING_FAILED = 3
UNRESOLVED_DEADLOCK = 4
NUMERICAL_ERROR = 5  # a NaN/inf reached the state: the trial is stopped, not the batch
SUSPENDED = 6  # waiting for a host-side replan; never a final status

STATUS_NAMES = {
    RUNNING: "running",
    OK: "ok",
    TIMEOUT: "timeout",
    PLANNING_FAILED: "planning_failed",
    UNRESOLVED_DEADLOCK: "unresolved_deadlock",
    NUMERICAL_ERROR: "numerical_error",
    SUSPENDED: "suspended",
}
FINAL_STATUSES = ("ok", "timeout", "planning_failed", "unresolved_deadlock", "numerical_error")
