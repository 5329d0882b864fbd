"""A command of the project run as a process group and stopped as a Ctrl-C stops it, for the signal tests."""

import contextlib
import os
import signal
import subprocess


def ctrl_c(proc: subprocess.Popen, timeout: float) -> tuple[str, str]:
    """SIGINT to ``proc``'s process group (a Ctrl-C in its terminal: its env workers and runs too), then its output
    once it ends. If it has not ended within ``timeout`` seconds, the group is killed (nothing left running) and
    ``subprocess.TimeoutExpired`` is raised. ``proc`` leads its group (``process_group=0`` or ``start_new_session``)."""
    os.killpg(proc.pid, signal.SIGINT)
    try:
        return proc.communicate(timeout=timeout)
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGKILL)
