"""Executing a graph of stages with records: skip what is up to date, resume what was
interrupted, rerun what changed.

A :class:`Stage` names the stages it consumes and says what its input hash covers
(``settings(cfg)``: its own configuration section, and for the first stage the data it reads);
its input hash is the SHA-256 of those settings and of the input hashes of the stages it
consumes, so changing one setting changes the hash of its stage and of everything downstream,
and nothing else. ``plan(ctx)`` gives the commands to run and the outputs they leave.

Each stage's record is ``RUN_DIR/stages/NAME.json``::

    {"name", "status": running|done|failed|interrupted|disabled, "input_hash", "inputs",
     "outputs": {key: path relative to RUN_DIR}, "commands", "mode": fresh|resume,
     "attempts", "seconds", "started", "finished", "returncode", "reason"}

:func:`execute` walks the stages in order. A stage whose record is ``done`` with the same input
hash and whose outputs exist is skipped. A stage whose record has the same hash but did not
finish (``running`` after a crash or ``kill -9``, ``failed``, ``interrupted``) is resumed: its
plan is made with ``ctx.resume`` true, so its commands continue (datagen skips complete scenes,
training passes ``--resume``), and ``seconds`` adds up over the attempts. Any other stage runs
fresh: its outputs are deleted first. ``from_stage`` forces that stage and every later one to
run fresh. Before a stage runs, the records of every stage downstream of it are removed, so an
interruption can never leave a consumer looking up to date beside a producer that changed.
Paths in records are relative to RUN_DIR: a run folder can be moved or copied.
:func:`run_stages` is what a command calls: :func:`execute`, then one tally line and the
command's own summary line, or one ``error:`` line when a stage failed.

The engine knows no stage of its own; from :mod:`dltpose` it uses only the atomic file write
(:func:`dltpose.bop.fileio.write_text_atomic`) and the error base class
(:class:`dltpose.errors.DltposeError`, so a failed stage exits like every other command).
"""
from __future__ import annotations

import hashlib
import json
import os
import shutil
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

from dltpose.bop.fileio import write_text_atomic
from dltpose.errors import DltposeError
from pipelines.engine.runner import Console, RunLog, describe, module_command, run_command, timestamp

RECORDS_DIR = "stages"
HASH_FORMAT = 1          # bump when the hashing rule itself changes
RESUMABLE = ("running", "failed", "interrupted")


class StageFailed(DltposeError):
    """A stage's command failed; the message names the stage, its exit status and its error line."""

    def __init__(self, message: str, returncode: int):
        super().__init__(message)
        self.returncode = returncode


@dataclass(frozen=True)
class Step:
    """One thing a stage does: ``python -m module args`` as a child process, or, when ``call`` is
    given, a call in this process (for wiring that runs no algorithm, e.g. copying files)."""
    module: str | None = None
    args: tuple[str, ...] = ()
    call: Callable[[RunLog], Any] | None = None
    label: str = ""

    def describe(self) -> str:
        if self.call is not None:
            return self.label or getattr(self.call, "__name__", "call")
        return describe(module_command(self.module, self.args))


@dataclass
class Plan:
    """What a stage runs, what it leaves (``outputs``: key -> path relative to RUN_DIR) and what a
    fresh run deletes first (``clean``, relative paths)."""
    steps: list[Step]
    outputs: dict[str, str]
    clean: list[str] = field(default_factory=list)


@dataclass
class Context:
    """What a stage's plan may look at: the run folder, the resolved configuration, whether this
    attempt resumes an unfinished one, and the records of the stages before it."""
    run_dir: Path
    cfg: Mapping[str, Any]
    resume: bool = False
    records: dict[str, dict] = field(default_factory=dict)

    def path(self, rel: str) -> Path:
        return self.run_dir / rel


def _never(cfg: Mapping[str, Any]) -> str | None:
    return None


@dataclass(frozen=True)
class Stage:
    """A node of the graph. ``needed(cfg)`` returns None, or the reason the stage is not needed
    with this configuration (it is then recorded as ``disabled``)."""
    name: str
    consumes: tuple[str, ...]
    settings: Callable[[Mapping[str, Any]], Any]
    plan: Callable[[Context], Plan]
    needed: Callable[[Mapping[str, Any]], str | None] = _never


def canonical(obj: Any) -> str:
    """Deterministic JSON of ``obj`` (sorted keys, no spaces) for hashing."""
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), default=str)


def input_hashes(stages: Sequence[Stage], cfg: Mapping[str, Any]) -> dict[str, str]:
    """``{stage: input hash}``; a stage that is not needed hashes as ``"disabled"``."""
    out: dict[str, str] = {}
    for st in stages:
        missing = [d for d in st.consumes if d not in out]
        if missing:
            raise ValueError(f"stage {st.name} consumes {missing}, which do not come before it")
        if st.needed(cfg) is not None:
            out[st.name] = "disabled"
            continue
        doc = {"format": HASH_FORMAT, "stage": st.name, "settings": st.settings(cfg),
               "consumes": {d: out[d] for d in st.consumes}}
        out[st.name] = hashlib.sha256(canonical(doc).encode()).hexdigest()
    return out


def downstream(stages: Sequence[Stage], name: str) -> list[str]:
    """Every stage that consumes ``name``, directly or not, in graph order."""
    hit = {name}
    out = []
    for st in stages:
        if any(d in hit for d in st.consumes):
            hit.add(st.name)
            out.append(st.name)
    return out


def record_path(run_dir: Path, name: str) -> Path:
    return Path(run_dir) / RECORDS_DIR / f"{name}.json"


def load_record(run_dir: Path, name: str) -> dict | None:
    """A stage's record, or None when it has none (or an unreadable one)."""
    p = record_path(run_dir, name)
    try:
        rec = json.loads(p.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    return rec if isinstance(rec, dict) else None


def save_record(run_dir: Path, rec: dict) -> None:
    write_text_atomic(record_path(run_dir, rec["name"]), json.dumps(rec, indent=1) + "\n")


def _remove(path: Path) -> None:
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path)
    elif path.exists() or path.is_symlink():
        path.unlink()


def outputs_exist(run_dir: Path, rec: Mapping[str, Any]) -> bool:
    return all((Path(run_dir) / p).exists() for p in (rec.get("outputs") or {}).values())


def lock_run_dir(run_dir: Path):
    """Hold ``RUN_DIR/.lock`` (an exclusive ``flock``) for as long as the returned file stays open,
    so two pipelines never write one run folder; the kernel releases it when the process dies."""
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    f = open(run_dir / ".lock", "a+")
    try:
        import fcntl
    except ImportError:              # no flock here: no protection, but no failure either
        return f
    try:
        fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        f.seek(0)
        who = f.read().strip()
        f.close()
        raise DltposeError(f"{run_dir} is in use by another pipeline{f' (pid {who})' if who else ''}; "
                           "wait for it or choose another --out") from None
    f.seek(0)
    f.truncate()
    f.write(f"{os.getpid()}\n")
    f.flush()
    return f


@dataclass
class Outcome:
    """What :func:`execute` did: per stage ``fresh`` or ``resume`` (it ran), ``skipped`` (up to
    date) or ``disabled`` (not needed), and the final records."""
    actions: dict[str, str]
    records: dict[str, dict]


def execute(run_dir: Path, cfg: Mapping[str, Any], stages: Sequence[Stage], log: RunLog,
            console: Console | None = None, from_stage: str | None = None) -> Outcome:
    """Bring every stage of ``stages`` up to date in ``run_dir`` (see the module docstring).
    Raises :class:`StageFailed` when a stage's command fails (its record then says ``failed``)."""
    console = console or Console()
    run_dir = Path(run_dir)
    names = [s.name for s in stages]
    if from_stage is not None and from_stage not in names:
        raise DltposeError(f"--from-stage {from_stage!r}: not a stage (stages: {', '.join(names)})")
    forced = set(names[names.index(from_stage):]) if from_stage else set()
    hashes = input_hashes(stages, cfg)
    actions: dict[str, str] = {}
    records: dict[str, dict] = {}
    n = len(stages)
    for i, st in enumerate(stages, 1):
        h = hashes[st.name]
        tag = f"{i}/{n} {st.name}"
        rec = load_record(run_dir, st.name)
        reason = st.needed(cfg)
        if reason is not None:
            records[st.name] = {"name": st.name, "status": "disabled", "input_hash": h, "reason": reason,
                                "outputs": {}, "seconds": 0.0}
            if rec is None or rec.get("status") != "disabled" or rec.get("reason") != reason:
                save_record(run_dir, records[st.name])
            actions[st.name] = "disabled"
            console.line(f"[pipeline] {tag}: not needed ({reason})")
            log.event(f"stage {st.name}: not needed ({reason})")
            continue
        same = rec is not None and rec.get("input_hash") == h
        if (same and st.name not in forced and rec.get("status") == "done" and outputs_exist(run_dir, rec)):
            records[st.name] = rec
            actions[st.name] = "skipped"
            console.line(f"[pipeline] {tag}: up to date, skipped (inputs {h[:12]})")
            log.event(f"stage {st.name}: up to date, skipped (inputs {h[:12]})")
            continue
        resume = same and st.name not in forced and rec.get("status") in RESUMABLE
        records[st.name] = _run_stage(run_dir, cfg, st, h, rec if resume else None, records, log, console, tag,
                                      downstream(stages, st.name))
        actions[st.name] = "resume" if resume else "fresh"
    return Outcome(actions, records)


def _run_stage(run_dir: Path, cfg: Mapping[str, Any], st: Stage, h: str, previous: dict | None,
               records: dict[str, dict], log: RunLog, console: Console, tag: str,
               consumers: list[str]) -> dict:
    resume = previous is not None
    for name in consumers:                     # they must rerun after this stage
        p = record_path(run_dir, name)
        if p.exists():
            p.unlink()
    ctx = Context(run_dir, cfg, resume, dict(records))
    plan = st.plan(ctx)
    if not resume:
        for rel in plan.clean:
            _remove(run_dir / rel)
    mode = "resume" if resume else "fresh"
    rec = {"name": st.name, "status": "running", "input_hash": h,
           "inputs": {"settings": st.settings(cfg), "consumes": {d: records[d]["input_hash"] for d in st.consumes}},
           "outputs": plan.outputs, "commands": [s.describe() for s in plan.steps], "mode": mode,
           "attempts": (int(previous.get("attempts", 1)) + 1) if resume else 1,
           "seconds": float(previous.get("seconds") or 0.0) if resume else 0.0,
           "started": timestamp(), "finished": None, "returncode": None}
    save_record(run_dir, rec)
    what = f"{mode}, attempt {rec['attempts']}" if resume else mode
    console.line(f"[pipeline] {tag}: start ({what}; inputs {h[:12]})")
    log.event(f"stage {st.name}: start ({what}; inputs {h[:12]})")
    before = rec["seconds"]
    t0 = time.perf_counter()
    status, rc, message = "done", 0, None
    try:
        for step in plan.steps:
            log.event(f"stage {st.name}: {step.describe()}")
            if step.call is not None:
                step.call(log)
                continue
            res = run_command(module_command(step.module, step.args), log, st.name, console, cwd=run_dir)
            if res.returncode != 0:
                status, rc = "failed", res.returncode
                err = res.error_line()
                message = (f"stage {st.name} failed (exit status {res.returncode})" + (f": {err}" if err else "")
                           + f"; its output is in {log.path}")
                break
    except KeyboardInterrupt:
        rec.update(status="interrupted", finished=timestamp(), seconds=before + time.perf_counter() - t0)
        save_record(run_dir, rec)
        log.event(f"stage {st.name}: interrupted after {time.perf_counter() - t0:.1f} s")
        raise
    except DltposeError as exc:
        status, rc, message = "failed", 2, f"stage {st.name} failed: {exc}"
    seconds = time.perf_counter() - t0
    rec.update(status=status, finished=timestamp(), returncode=rc, seconds=round(before + seconds, 3))
    save_record(run_dir, rec)
    if status != "done":
        console.line(f"[pipeline] {tag}: FAILED after {seconds:.1f} s")
        log.event(f"stage {st.name}: failed after {seconds:.1f} s ({message})")
        raise StageFailed(message, rc)
    console.line(f"[pipeline] {tag}: done in {seconds:.1f} s")
    log.event(f"stage {st.name}: done in {seconds:.1f} s")
    return rec


def tally(outcome: Outcome) -> str:
    """``8 stages: 2 ran (1 resumed), 5 up to date, 1 not needed``."""
    a = list(outcome.actions.values())
    ran = sum(x in ("fresh", "resume") for x in a)
    resumed = a.count("resume")
    return (f"{len(a)} stages: {ran} ran" + (f" ({resumed} resumed)" if resumed else "")
            + f", {a.count('skipped')} up to date, {a.count('disabled')} not needed")


def run_stages(who: str, run_dir: Path, cfg: Mapping[str, Any], stages: Sequence[Stage], log: RunLog,
               console: Console, from_stage: str | None,
               summary: Callable[[Path, Mapping[str, dict]], str]) -> tuple[int, str, str]:
    """Execute the stages; returns (exit code, :func:`tally`, ``summary(run_dir, records)``). A
    failed stage is logged and printed as one ``error:`` line (code 2 for bad input, else 1); the
    tally and summary are then empty. ``who`` names the command in the log."""
    try:
        outcome = execute(run_dir, cfg, stages, log, console, from_stage=from_stage)
    except StageFailed as exc:
        log.event(f"{who} stopped: {exc}")
        print(f"error: {exc}", file=sys.stderr)
        return (2 if exc.returncode == 2 else 1), "", ""
    done, line = tally(outcome), summary(run_dir, outcome.records)
    log.event(f"{who} done: {done}; {line}")
    return 0, done, line
