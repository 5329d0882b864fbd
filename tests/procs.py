"""A command of the project run as a process group and stopped as a Ctrl-C or a kill stops it, for the signal tests."""

import contextlib
import os
import signal
import subprocess
import time


def ctrl_c(proc: subprocess.Popen, timeout: float) -> tuple[str, str]:
    """SIGINT to ``proc``'s process group (a Ctrl-C in its terminal: its env workers and runs too), then its output
    once it ends. If it has not ended within ``timeout`` seconds, the group is killed (nothing left running) and
    ``subprocess.TimeoutExpired`` is raised. ``proc`` leads its group (``process_group=0`` or ``start_new_session``)."""
    return stopped(proc, timeout, lambda: os.killpg(proc.pid, signal.SIGINT))


def kill(proc: subprocess.Popen, timeout: float, times: int = 1) -> tuple[str, str]:
    """SIGTERM to ``proc`` alone (``kill PID``: its workers and runs are not signalled), ``times`` times 20 ms apart,
    then as ``ctrl_c``."""

    def send() -> None:
        for i in range(times):
            time.sleep(0.02 * (i > 0))
            proc.send_signal(signal.SIGTERM)

    return stopped(proc, timeout, send)


def stopped(proc: subprocess.Popen, timeout: float, stop) -> tuple[str, str]:
    stop()
    try:
        return proc.communicate(timeout=timeout)
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGKILL)
