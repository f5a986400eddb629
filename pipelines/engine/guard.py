"""Run one command so that it, and every process it starts, dies with the pipeline.

    python -m pipelines.engine.guard COMMAND [ARGS...]

The pipeline starts each stage's command through this guard. The pipeline sets the guard's
parent-death signal (Linux ``prctl(PR_SET_PDEATHSIG, SIGTERM)``, see :func:`die_with_parent`);
the guard starts COMMAND in a process group of its own, with parent-death signal SIGKILL, and
when the guard is told to stop (SIGTERM, SIGINT or SIGHUP, which is what the pipeline's death
sends it) it kills that whole group with SIGKILL: worker processes of the command included, so a
``kill -9`` of the pipeline leaves no orphan writing files. When COMMAND exits by itself the
guard kills whatever is left in its group and exits with COMMAND's status (128 + N for a signal).

``DLTPOSE_GUARD_PARENT`` (set by the pipeline) is the pid the guard must have as parent: if the
pipeline died before the parent-death signal was armed, the guard exits at once.
"""
from __future__ import annotations

import ctypes
import ctypes.util
import os
import signal
import subprocess
import sys

PR_SET_PDEATHSIG = 1
PARENT_ENV = "DLTPOSE_GUARD_PARENT"

try:
    _LIBC = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True) \
        if sys.platform.startswith("linux") else None
except OSError:            # no libc to call: parent-death signals are unavailable
    _LIBC = None


def die_with_parent(sig: int):
    """A ``preexec_fn`` that arms the parent-death signal ``sig`` in the child (Linux; a no-op
    elsewhere). The C library is loaded beforehand, so the child only makes one system call."""
    def arm() -> None:
        if _LIBC is not None:
            _LIBC.prctl(PR_SET_PDEATHSIG, int(sig), 0, 0, 0)
    return arm


def main(argv: list[str]) -> int:
    if not argv:
        print("usage: python -m pipelines.engine.guard COMMAND [ARGS...]", file=sys.stderr)
        return 2
    parent = os.environ.pop(PARENT_ENV, None)
    if parent is not None and os.getppid() != int(parent):
        return 137                                   # the pipeline is already gone
    child: subprocess.Popen | None = None

    def stop(signum, _frame) -> None:
        if child is not None:
            try:
                os.killpg(child.pid, signal.SIGKILL)
            except (ProcessLookupError, PermissionError):
                pass
        os._exit(128 + signum)

    for s in (signal.SIGTERM, signal.SIGINT, signal.SIGHUP):
        signal.signal(s, stop)
    try:
        child = subprocess.Popen(argv, process_group=0, preexec_fn=die_with_parent(signal.SIGKILL))
    except OSError as exc:
        print(f"error: cannot start {argv[0]}: {exc}", file=sys.stderr)
        return 127
    rc = child.wait()
    try:
        os.killpg(child.pid, signal.SIGKILL)         # stragglers the command left behind
    except (ProcessLookupError, PermissionError):
        pass
    return rc if rc >= 0 else 128 - rc


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
