"""Render the scenes of one :mod:`datagen.render` run as tasks on a Ray cluster.

    python -m datagen.render ... --ray-address auto          # the running cluster (ray start)
    python -m datagen.render ... --ray-address HEAD:6379     # a cluster's head node
    python -m datagen.render ... --ray-address local --workers 4   # a Ray instance in this process

The driver (the process running ``datagen.render``) prepares ``OUT/DATASET`` (camera.json,
models/, keypoints/) and decides which scenes still need rendering, exactly as without Ray; every
such scene becomes one Ray task, which renders and writes ``OUT/DATASET/SPLIT/SCENEID`` on
whichever node runs it and returns the scene's statistics. A Ray worker process sets its renderer
up once and keeps it for the scenes it is given (as a ``--workers`` process does). Scenes are
seeded by (seed, scene id), so the files are the same bytes as one process writes.

Requirements on a cluster: every node has this package (same version) and its dependencies
installed, and sees OUT (and ``--bop-path``, when given) at the same absolute path: a shared
filesystem. A task fails with the node's name when it cannot see the output folder, and the
driver checks at the end that every scene's files are visible to it.

``ray`` is imported only from here, and this module only when ``--ray-address`` is given. A task
runs the same :class:`datagen.job.SceneWorker` as the in-process and pool runners
(:mod:`datagen.runners`).
"""
from __future__ import annotations

import dataclasses
import importlib.util
import os
import re
import socket
import time
from pathlib import Path
from typing import Callable, Iterable

from datagen.job import Job, SceneWorker
from dltpose.errors import DltposeError

LOCAL = "local"
AUTO = "auto"
CLIENT_PORT = 10001                 # Ray Client's default port (ray://HOST)
LOCAL_OBJECT_STORE_BYTES = 256 * 2**20   # results are small stats dicts; keep the shared-memory store small
CONNECT_TIMEOUT_S = 5.0
VISIBLE_WAIT_S = 60.0               # how long the driver waits for a worker's files to show (NFS caches)

_ADDRESS_RE = re.compile(r"^(?P<scheme>ray://)?(?P<host>\[[0-9A-Fa-f:.]+\]|[A-Za-z0-9_.-]+)(?::(?P<port>\d+))?$")


def parse_ray_address(text: str) -> tuple[str, tuple[str, int] | None]:
    """Check ``--ray-address``: ``local``, ``auto``, ``HOST:PORT`` or ``ray://HOST[:PORT]``.

    Returns (the address for ``ray.init``, the (host, port) to probe first or None)."""
    t = text.strip()
    if t in (LOCAL, AUTO):
        return t, None
    m = _ADDRESS_RE.match(t)
    if m is None or (m["port"] is None and not m["scheme"]):
        raise DltposeError(f"--ray-address must be 'local', 'auto', HOST:PORT (a head node, e.g. 10.0.0.1:6379) "
                           f"or ray://HOST[:PORT], got {text!r}")
    port = int(m["port"]) if m["port"] is not None else CLIENT_PORT
    if not 0 < port < 65536:
        raise DltposeError(f"--ray-address {text!r}: port {port} is not within 1-65535")
    return t, (m["host"].strip("[]"), port)


def _probe(address: str, host: str, port: int) -> None:
    """Fail fast when nothing listens at HOST:PORT (``ray.init`` would retry for minutes)."""
    try:
        with socket.create_connection((host, port), timeout=CONNECT_TIMEOUT_S):
            pass
    except OSError as exc:
        reason = exc.strerror or type(exc).__name__
        raise DltposeError(f"--ray-address {address}: cannot reach a Ray cluster at {host}:{port} ({reason}); "
                           f"start one with `ray start --head`, or use --ray-address local") from None


def connect(address: str, workers: int, env_vars: dict[str, str]) -> str:
    """Start (``local``) or join a Ray cluster for this process; returns a one-line description.

    ``env_vars`` are set in every task's process (Ray's runtime_env)."""
    address, probe = parse_ray_address(address)
    if address == AUTO:
        env_address = os.environ.get("RAY_ADDRESS", "").strip()
        if env_address and env_address not in (AUTO, LOCAL):
            probe = parse_ray_address(env_address)[1]
    if address.startswith("ray://") and importlib.util.find_spec("grpc") is None:
        raise DltposeError(f"--ray-address {address}: Ray Client (ray://) needs its extras: pip install "
                           f"'ray[client]' (or give the head node as HOST:PORT from a machine in the cluster)")
    if probe is not None:
        _probe(address, *probe)
    import ray

    kwargs = dict(runtime_env={"env_vars": dict(env_vars)}, log_to_driver=True)
    if address == LOCAL:
        kwargs.update(num_cpus=workers, include_dashboard=False, object_store_memory=LOCAL_OBJECT_STORE_BYTES)
    try:
        ray.init(address=address, **kwargs)
    except ConnectionError as exc:
        if address == AUTO:
            raise DltposeError("--ray-address auto: found no running Ray cluster ($RAY_ADDRESS is not set and no "
                               "`ray start` on this machine); start one with `ray start --head`, or pass HOST:PORT "
                               "or local") from None
        raise DltposeError(f"--ray-address {address}: {str(exc).splitlines()[0]}") from None
    try:
        nodes = sum(1 for n in ray.nodes() if n.get("Alive"))
        cpus = ray.cluster_resources().get("CPU", 0)
    except Exception:           # informational only (Ray Client may not expose it)
        return f"Ray cluster at {address}"
    return f"Ray cluster at {address}: {nodes} node{'s' * (nodes != 1)}, {cpus:g} CPUs"


def shutdown() -> None:
    """Disconnect from the cluster (a ``local`` instance stops; pending tasks of this run are dropped)."""
    import ray
    if ray.is_initialized():
        ray.shutdown()


def portable_job(job: Job, bop_root: Path | None) -> Job:
    """The job with absolute paths, so that a worker with another working directory (or environment:
    ``$BOP_PATH`` is the driver's) reads and writes the same folders."""
    return dataclasses.replace(job, out_dir=str(Path(job.out_dir).resolve()),
                               bop_path=str(bop_root.resolve()) if bop_root is not None else None)


# --- worker side --------------------------------------------------------------------------------

_WORKER: SceneWorker | None = None   # this Ray worker process's worker, for the job it was set up for


def _where() -> str:
    try:
        import ray
        ip = ray.util.get_node_ip_address()
    except Exception:
        ip = "?"
    return f"{socket.gethostname()} ({ip})"


def render_scene_task(job: Job, probe: str, gl: str, scene_id: int) -> dict:
    """One scene, in a Ray worker process: check that the driver's output is visible here, set the
    worker up for ``job`` (once per process and job), render and write the scene, return its stats."""
    global _WORKER

    if not Path(probe).is_file():
        raise DltposeError(f"Ray worker on {_where()} cannot see {probe}, which the driver wrote: OUT must be "
                           f"on a filesystem shared by all Ray nodes, at the same path")
    if _WORKER is None or _WORKER.job != job:
        from datagen.renderers.gl_platform import select_platform
        try:
            select_platform(gl)
        except (RuntimeError, ValueError) as exc:
            raise DltposeError(f"Ray worker on {_where()}: offscreen GL: {exc}") from None
        if _WORKER is not None:
            _WORKER.close()                 # one GL context per process
            _WORKER = None
        _WORKER = SceneWorker(job)
    return _WORKER.render_scene(scene_id)


# --- driver side --------------------------------------------------------------------------------

def run_scenes(job: Job, todo: Iterable[int], probe: Path, gl: str, cpus_per_task: float,
               on_result: Callable[[dict], None]) -> None:
    """Render the ``todo`` scenes as Ray tasks (``cpus_per_task`` CPUs each), calling ``on_result``
    with each scene's statistics as it finishes. A task's DltposeError becomes this process's."""
    import ray
    from ray.exceptions import RayTaskError

    cpus = ray.cluster_resources().get("CPU", 0)
    if cpus and cpus_per_task > cpus:
        raise DltposeError(f"--ray-cpus-per-task {cpus_per_task:g} exceeds the cluster's {cpus:g} CPUs")
    task = ray.remote(render_scene_task).options(num_cpus=cpus_per_task, max_retries=1)
    job_ref = ray.put(job)
    pending = [task.remote(job_ref, str(probe), gl, sid) for sid in todo]
    try:
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            try:
                stats = ray.get(done[0])
            except RayTaskError as exc:
                if isinstance(exc.cause, DltposeError):
                    raise DltposeError(str(exc.cause)) from None
                raise
            on_result(stats)
    finally:
        for ref in pending:
            ray.cancel(ref, force=True)


def check_visible(scene_dirs: dict[int, Path], is_complete: Callable[[Path], bool],
                  wait_s: float = VISIBLE_WAIT_S) -> None:
    """Fail unless every rendered scene's completion marker is visible here (waiting up to ``wait_s``
    for a network filesystem's caches): a worker that wrote to its own disk leaves nothing here."""
    deadline = time.monotonic() + wait_s
    while True:
        missing = [sid for sid, d in scene_dirs.items() if not is_complete(d)]
        if not missing or time.monotonic() >= deadline:
            break
        time.sleep(1.0)
    if missing:
        d = scene_dirs[missing[0]]
        raise DltposeError(f"{len(missing)} scene(s) rendered by Ray workers are not complete in {d.parent} as seen "
                           f"by the driver (e.g. {d.name}): OUT must be on a filesystem shared by all Ray nodes, "
                           f"at the same path")
