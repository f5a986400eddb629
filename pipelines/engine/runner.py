"""Running a stage's command: a child of this Python that dies with the pipeline, its output
streamed into ``RUN_DIR/pipeline.log``.

:func:`run_command` starts ``sys.executable -m pipelines.engine.guard sys.executable -m MODULE ARGS``
(see :mod:`pipelines.engine.guard`: the command and its workers are killed when the pipeline dies,
``kill -9`` included). The command writes to a pseudo-terminal, so its progress bars (tqdm)
stay on and its output arrives line by line. Every line goes to the log with the stage's name in
front; a progress bar that redraws itself with carriage returns is logged once, in the state it
ends in. On a terminal the latest line or progress bar of the running stage is shown in place
on stderr and cleared when the stage ends, so stderr keeps one line per stage start and finish.
"""
from __future__ import annotations

import codecs
import collections
import datetime as _dt
import os
import re
import shlex
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence, TextIO

from pipelines.engine.guard import PARENT_ENV, die_with_parent

_ANSI = re.compile(r"\x1b\[[0-9;?]*[A-Za-z]|\x1b[()][A-Za-z0-9]")
_TAIL = 30


def timestamp() -> str:
    """Local time to the second, ISO 8601 (for log lines and stage records)."""
    return _dt.datetime.now().astimezone().isoformat(timespec="seconds")


def clean_line(raw: str) -> str:
    """A line as it would stand on a terminal once drawn: carriage-return redraws collapsed to the
    last non-empty state, escape sequences removed, trailing blanks stripped."""
    text = _ANSI.sub("", raw)
    parts = [p for p in text.split("\r") if p.strip()]
    return parts[-1].rstrip() if parts else ""


class RunLog:
    """``pipeline.log`` of a run, opened for appending; every write is flushed."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._f: TextIO = open(self.path, "a", encoding="utf-8")

    def event(self, text: str) -> None:
        """A timestamped line of the pipeline itself (stage start, finish, skip)."""
        self._f.write(f"{timestamp()} {text}\n")
        self._f.flush()

    def output(self, label: str, line: str) -> None:
        """One line of a stage's command output."""
        self._f.write(f"[{label}] {line}\n")
        self._f.flush()

    def close(self) -> None:
        self._f.close()

    def __enter__(self) -> "RunLog":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class Console:
    """stderr for the user: permanent lines, and on a terminal one transient status line."""

    def __init__(self, stream: TextIO | None = None):
        self.stream = stream or sys.stderr
        self.live = bool(getattr(self.stream, "isatty", lambda: False)())
        self._shown = False
        self._last = 0.0

    def line(self, text: str) -> None:
        self.clear()
        print(text, file=self.stream, flush=True)

    def status(self, text: str, force: bool = False) -> None:
        """Show ``text`` in place (terminals only, at most 10 times a second)."""
        if not self.live or not text:
            return
        now = time.monotonic()
        if not force and now - self._last < 0.1:
            return
        self._last = now
        try:
            cols = os.get_terminal_size(self.stream.fileno()).columns or 100
        except (OSError, ValueError, AttributeError):
            cols = 100
        self.stream.write("\r\x1b[K" + text[:max(cols - 1, 10)])
        self.stream.flush()
        self._shown = True

    def clear(self) -> None:
        if self._shown:
            self.stream.write("\r\x1b[K")
            self.stream.flush()
            self._shown = False


@dataclass
class Result:
    """How a command ended: its exit status, seconds, and its last lines of output."""
    returncode: int
    seconds: float
    tail: list[str] = field(default_factory=list)

    def error_line(self) -> str:
        """The command's own error line (``error: ...``) if it printed one, else its last line."""
        for line in reversed(self.tail):
            if line.startswith("error:") or "Error:" in line:
                return line
        return self.tail[-1] if self.tail else ""


def module_command(module: str, args: Sequence[str]) -> list[str]:
    """``[sys.executable, "-m", module, *args]`` (paths as strings)."""
    return [sys.executable, "-m", module, *(str(a) for a in args)]


def describe(argv: Sequence[str]) -> str:
    """A command line for people: ``python -m MODULE ARGS`` (shell-quoted)."""
    argv = list(argv)
    if argv and argv[0] == sys.executable:
        argv[0] = "python"
    return shlex.join(argv)


def _open_terminal() -> tuple[int, int] | None:
    """(master, slave) of a new pseudo-terminal 120 columns wide, or None where there is none."""
    try:
        import fcntl
        import pty
        import struct
        import termios
        master, slave = pty.openpty()
        fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", 50, 120, 0, 0))
        return master, slave
    except (ImportError, OSError):
        return None


def run_command(argv: Sequence[str], log: RunLog, label: str, console: Console | None = None,
                cwd: str | Path | None = None, env: dict | None = None) -> Result:
    """Run ``argv`` (its first element the program) through :mod:`pipelines.engine.guard`, logging its
    output under ``label``; returns how it ended. Ctrl-C (KeyboardInterrupt) stops the command
    and its workers and is raised again."""
    console = console or Console()
    e = dict(os.environ if env is None else env)
    e["PYTHONUNBUFFERED"] = "1"
    e[PARENT_ENV] = str(os.getpid())
    full = [sys.executable, "-m", "pipelines.engine.guard", *[str(a) for a in argv]]
    term = _open_terminal()
    t0 = time.perf_counter()
    tail: collections.deque[str] = collections.deque(maxlen=_TAIL)

    def emit(raw: str) -> None:
        line = clean_line(raw)
        if line:
            log.output(label, line)
            tail.append(line)
            console.status(f"  [{label}] {line}")

    if term is not None:
        master, slave = term
        try:
            proc = subprocess.Popen(full, stdin=subprocess.DEVNULL, stdout=slave, stderr=slave, cwd=cwd, env=e,
                                    preexec_fn=die_with_parent(signal.SIGTERM))
        except BaseException:
            os.close(master)
            raise
        finally:
            os.close(slave)
        reader = _read_fd(master)
    else:
        proc = subprocess.Popen(full, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                cwd=cwd, env=e, preexec_fn=die_with_parent(signal.SIGTERM))
        master = None
        reader = _read_fd(proc.stdout.fileno())
    try:
        decoder = codecs.getincrementaldecoder("utf-8")("replace")
        pending = ""
        for chunk in reader:
            pending = (pending + decoder.decode(chunk)).replace("\r\n", "\n")
            *lines, pending = pending.split("\n")
            for raw in lines:
                emit(raw)
            if pending:
                console.status(f"  [{label}] {clean_line(pending)}")
        pending += decoder.decode(b"", final=True)
        if pending.strip():
            emit(pending)
        rc = proc.wait()
    except BaseException:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)          # the guard kills the command's whole group
            try:
                proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        raise
    finally:
        if master is not None:
            os.close(master)
        elif proc.stdout is not None:
            proc.stdout.close()
        console.clear()
    return Result(rc, time.perf_counter() - t0, list(tail))


def _read_fd(fd: int):
    """Chunks read from ``fd`` until end of file (EIO: the terminal's other side is closed)."""
    while True:
        try:
            data = os.read(fd, 65536)
        except OSError as exc:
            import errno
            if exc.errno == errno.EIO:
                return
            if exc.errno == errno.EINTR:
                continue
            raise
        if not data:
            return
        yield data
