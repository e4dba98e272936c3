"""Several processes rendering one image together, on one machine or several hosts, through
``jax.distributed``.

Each process of a job loads the scene and builds the tree itself (the same on every one),
renders its share of every chunk's tiles on its own devices (:func:`share`), and sends its
results to the others (:func:`gather`, JAX's ``process_allgather``); process 0 writes the
image and the statistics. Nothing passes between the processes while they trace: a process
never waits for another until its share of a chunk is done.

:func:`initialize` joins a job (``jax.distributed.initialize`` with jaxrt's settings);
:func:`launch` starts a whole job of N processes on this machine (``jaxrt render
--processes N``), each given its share of the cores.

A process that dies (killed, out of memory, a lost host) is noticed by the others at their
next gather: they wait at most ``timeout`` seconds for its heartbeat and raise
:class:`ProcessError` (the command line prints one line and exits with status 2, and writes
nothing: images are written to a temporary file and renamed only when complete).
"""

from __future__ import annotations

import atexit
import inspect
import os
import signal
import socket
import subprocess
import sys
import threading
import time

import numpy as np

from .errors import JaxrtError

__all__ = [
    "ProcessError",
    "TIMEOUT",
    "initialize",
    "joined",
    "index",
    "count",
    "share",
    "gather",
    "launch",
]

#: Seconds a process of a job may go without a heartbeat before the others give up on it
#: (and the longest :func:`initialize` waits for all of them to join).
TIMEOUT = 60


class ProcessError(JaxrtError, RuntimeError):
    """Another process of a multi-process render failed or stopped answering."""


def initialize(
    coordinator: str | None = None,
    num_processes: int | None = None,
    process_id: int | None = None,
    *,
    timeout: int = TIMEOUT,
) -> None:
    """Join a multi-process job: ``jax.distributed.initialize``, before any JAX work.

    Arguments left None are found the way JAX finds them: ``JAX_COORDINATOR_ADDRESS``, or a
    cluster environment JAX detects (SLURM, Open MPI, ...).

    Besides that call, this sets two JAX options for the whole process: cross-process
    collectives on CPU through gloo (``jax_cpu_collectives_implementation``, when not set),
    and ``jax_enable_recoverability``, so that a dead process makes the others raise
    :class:`ProcessError` at their next :func:`gather` instead of aborting them.

    Arguments:
        coordinator: ``host:port`` of process 0's coordination service.
        num_processes: the processes in the job. process_id: this one's, 0 .. N - 1.
        timeout: seconds to wait for every process to join, and for a silent process's
            heartbeat before it counts as dead.

    Raises:
        ProcessError: the job could not be joined (no coordinator, a process missing).
    """
    import jax

    if num_processes is not None and num_processes < 1:
        raise ProcessError(f"the number of processes must be at least 1, got {num_processes}")
    if process_id is not None and num_processes is not None:
        if not 0 <= process_id < num_processes:
            raise ProcessError(f"process id must be in 0..{num_processes - 1}, got {process_id}")
    if not hasattr(jax.config, "jax_enable_recoverability"):
        # jax 0.6.1 (the lowest jaxrt supports) has it not; its jobs hung in the first gather.
        raise ProcessError(
            f"rendering with several processes needs a newer JAX than {jax.__version__} (one "
            "with the jax_enable_recoverability option; jaxrt's jobs are tested with 0.10.2)"
        )
    if jax.config.jax_cpu_collectives_implementation is None:
        jax.config.update("jax_cpu_collectives_implementation", "gloo")
    jax.config.update("jax_enable_recoverability", True)
    # The timeouts this JAX takes (older ones have no heartbeat timeout argument).
    accepted = inspect.signature(jax.distributed.initialize).parameters
    timeouts = {
        name: int(timeout)
        for name in ("initialization_timeout", "heartbeat_timeout_seconds")
        if name in accepted
    }
    try:
        jax.distributed.initialize(coordinator, num_processes, process_id, **timeouts)
    except (ValueError, RuntimeError) as e:
        where = coordinator or os.environ.get("JAX_COORDINATOR_ADDRESS", "?")
        raise ProcessError(f"cannot join the job at {where}: {_first_line(e)}") from None
    try:  # the devices start together: every process publishes its own (JAX waits 2 min)
        jax.devices()
    except RuntimeError as e:
        raise ProcessError(f"the job's devices could not start: {_first_line(e)}") from None
    _JOB["timeout"] = int(timeout)
    atexit.register(_leave)  # runs before JAX's own shutdown (atexit is last in, first out)


# The job this process joined through initialize(): its timeout.
_JOB: dict = {}


def _leave() -> None:
    """Leave the job together, at exit: every process waits for the others to finish, then
    the others disconnect first and process 0, whose coordination service they talk to,
    last. (JAX's recoverable mode has no shutdown barrier of its own: process 0 leaving
    first made the others abort with a fatal error on their way out.)"""
    import jax
    from jax._src.distributed import global_state

    client = global_state.client
    if client is None or not _JOB:
        return
    n = jax.process_count()
    try:
        client.wait_at_barrier("jaxrt-leave", _JOB["timeout"] * 1000)
        if jax.process_index() == 0:
            # Blocks until every other process has disconnected (or died).
            client.get_live_nodes(list(range(n)))
    except Exception:  # noqa: BLE001 (a process died: leave anyway)
        pass
    try:
        jax.distributed.shutdown()
    except Exception:  # noqa: BLE001
        pass


def joined() -> bool:
    """Whether this process joined a job through :func:`initialize`."""
    return bool(_JOB)


def _first_line(e: BaseException) -> str:
    text = str(e).strip()
    return text.splitlines()[0] if text else type(e).__name__


def index() -> int:
    """This process's index in the job (0 when there is no job)."""
    import jax

    return jax.process_index()


def count() -> int:
    """The processes in the job (1 when there is no job)."""
    import jax

    return jax.process_count()


def share(items: np.ndarray, process: int, processes: int) -> np.ndarray:
    """Process ``process``'s share of ``items`` (rows), dealt out in turn: rows ``process``,
    ``process + processes``, ...; every share has the same length, the short ones padded with
    rows of -1 (so that the processes' results stack up)."""
    n = -(-items.shape[0] // processes)
    out = np.full((n, *items.shape[1:]), -1, items.dtype)
    mine = items[process::processes]
    out[: mine.shape[0]] = mine
    return out


def gather(tree):
    """Every process's ``tree`` of host arrays (the same shapes on each), stacked along a new
    first axis in process order; the same on every process.

    Waits for every process to reach its own call; a process that died or went silent for
    :data:`TIMEOUT` seconds (``initialize(timeout=)``) makes it raise.

    Raises:
        ProcessError: a process of the job stopped before it reached the gather.
    """
    import jax
    from jax.experimental import multihost_utils as mh

    n = jax.process_count()
    if n == 1:
        return jax.tree.map(lambda a: np.asarray(a)[None], tree)
    live_devices = getattr(mh, "live_devices", None)
    if live_devices is None:  # a JAX without it: no check (a dead process aborts the others)
        return jax.tree.map(np.asarray, mh.process_allgather(tree))
    everyone = jax.devices()

    def exchange(live):
        lost = sorted({d.process_index for d in everyone} - {d.process_index for d in live})
        if lost:
            raise ProcessError(
                f"process {', '.join(map(str, lost))} of {n} stopped before finishing "
                "its share of the image (no heartbeat within the timeout); nothing was "
                "written"
            )
        return jax.tree.map(np.asarray, mh.process_allgather(tree))

    try:
        live = live_devices(everyone)
        if not hasattr(live, "__enter__"):  # an older JAX: a function returning the list
            return exchange(live)
        with live as devices_alive:
            return exchange(devices_alive)
    except ProcessError:
        raise
    except Exception as e:  # noqa: BLE001 (XLA raises its own runtime error type)
        raise ProcessError(f"the processes could not exchange results: {_first_line(e)}") from None


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port on ``host`` that nothing listens on now (for the coordinator)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return s.getsockname()[1]


def launch(args: list[str], processes: int, *, timeout: int = TIMEOUT) -> int:
    """Run ``jaxrt <args>`` as a job of ``processes`` processes on this machine, each with
    ``--coordinator 127.0.0.1:PORT --num-processes N --process-id I`` added and its share of
    this process's cores (its CPU affinity, so that jaxrt gives it one device per core of
    its own; where JAX will use GPUs, process i gets local GPU i through
    ``JAX_LOCAL_DEVICE_IDS``, unless that or ``CUDA_VISIBLE_DEVICES`` is set); returns the
    job's exit status.

    Process 0's output and error lines are shown as they come; the others' standard output
    is dropped, and their error output is shown only when one of them fails. When a process
    fails, the others are stopped at once and its status is returned (with one line saying
    which process failed, unless it was process 0 and printed its own error).
    """
    if processes < 1:
        raise ProcessError(f"--processes must be at least 1, got {processes}")
    cores = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else []
    address = f"127.0.0.1:{free_port()}"
    env = dict(os.environ)
    from .devices import _accelerated

    accelerated = _accelerated()
    children = []
    logs = []
    try:
        for i in range(processes):
            child_env, mine = _child_env(env, i, processes, cores, accelerated)
            log = None if i == 0 else _log_file()
            logs.append(log)
            cmd = [sys.executable, "-m", "jaxrt", *args, "--coordinator", address]
            cmd += ["--num-processes", str(processes), "--process-id", str(i)]
            cmd += ["--process-timeout", str(int(timeout))]
            children.append(
                subprocess.Popen(
                    cmd,
                    env=child_env,
                    stdout=subprocess.PIPE if i == 0 else subprocess.DEVNULL,
                    stderr=None if i == 0 else log,
                    preexec_fn=(lambda m=mine: os.sched_setaffinity(0, m)) if mine else None,
                )
            )
        echo = threading.Thread(target=_echo, args=(children[0].stdout,), daemon=True)
        echo.start()
        while True:
            codes = [c.poll() for c in children]
            failed = [i for i, rc in enumerate(codes) if rc not in (None, 0)]
            if failed:
                i = failed[0]
                if i != 0 and codes[0] is None:
                    # Bad input fails every process alike: let process 0 say it, in one line.
                    try:
                        codes[0] = children[0].wait(1.0)
                    except subprocess.TimeoutExpired:
                        pass
                    if codes[0] not in (None, 0):
                        i = 0
                _stop(children)
                if i != 0 or codes[i] < 0:  # (process 0 prints its own errors, unless killed)
                    last = _last_line(logs[i])
                    print(
                        f"jaxrt: error: process {i} of {processes} exited with status "
                        f"{_status(codes[i])}" + (f": {last}" if last else ""),
                        file=sys.stderr,
                    )
                return codes[i] if codes[i] > 0 else 2
            if all(rc == 0 for rc in codes):
                echo.join(5)
                return 0
            time.sleep(0.05)
    except KeyboardInterrupt:
        _stop(children)
        raise
    finally:
        for log in logs:
            if log is not None:
                log.close()


def _child_env(
    env: dict, i: int, processes: int, cores: list[int], accelerated: bool
) -> tuple[dict, tuple[int, ...]]:
    """Process ``i``'s environment and cores in a job of ``processes`` on this machine: cores
    dealt out in turn (all of them when there are fewer cores than processes), one jaxrt
    CPU device per core of its own, or on accelerators local device ``i``."""
    mine = tuple(cores[i::processes] if len(cores) >= processes else cores)
    child = dict(env)
    child.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")  # XLA's info and warning lines
    if accelerated:
        # One accelerator per process, as JAX's multi-process GPU jobs run (unless the user
        # chose the devices).
        if not {"JAX_LOCAL_DEVICE_IDS", "CUDA_VISIBLE_DEVICES"} & set(env):
            child["JAX_LOCAL_DEVICE_IDS"] = str(i)
    elif mine:
        # jaxrt in the child chooses one device per core of its own affinity mask.
        child["JAXRT_CPU_DEVICES"] = str(len(mine))
    return child, mine


def _echo(stream) -> None:
    """Copy process 0's output lines to this process's, without gloo's connection notices
    (``[Gloo] Rank 0 is connected to ...``, which its collectives print on first use)."""
    for line in iter(stream.readline, b""):
        if not line.startswith(b"[Gloo]"):
            sys.stdout.write(line.decode(errors="replace"))
            sys.stdout.flush()


def _log_file():
    import tempfile

    return tempfile.TemporaryFile(mode="w+b")


def _last_line(log) -> str:
    """The last non-empty line a child wrote to its error log (without its ``jaxrt: ``)."""
    if log is None:
        return ""
    log.seek(0)
    lines = [ln.strip() for ln in log.read().decode(errors="replace").splitlines() if ln.strip()]
    if not lines:
        return ""
    last = lines[-1]
    return last.removeprefix("jaxrt: error: ")


def _status(rc: int) -> str:
    if rc < 0:
        try:
            return f"{-rc} ({signal.Signals(-rc).name})"
        except ValueError:
            return str(rc)
    return str(rc)


def _stop(children) -> None:
    """Stop every child still running: SIGTERM, then SIGKILL after 3 s."""
    for c in children:
        if c.poll() is None:
            c.terminate()
    deadline = time.monotonic() + 3
    for c in children:
        try:
            c.wait(max(0.0, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            c.kill()
            c.wait()
