"""Fan-out on Ray: the one way hmlfd starts simulation workers, on this machine or a cluster.

A command with `--workers N` (N > 1) starts a private local Ray with N CPUs, or with
`--ray-address ADDR` joins a running cluster (`ray start --head` on one node, `ray start
--address ...` on the others; see the README). Each worker is a Ray actor that builds its
diagram once (the command's initializer) and then runs one task per seed; the driver alone
writes files, in seed order, so results are the same for any number of workers or nodes.

A worker process that dies (killed, out of memory) is restarted by Ray, builds its diagram
again and reruns the task it held, which, being a function of its seed, gives the same result.
The local Ray and every actor are stopped when the block ends, normally, on an error or on
Ctrl-C: no Ray process outlives the command. Starting and stopping a local Ray costs a few
seconds a command (benchmarks/fanout.py); a user running many commands on one machine can start
one with `ray start --head` and set RAY_ADDRESS, and each command then only joins it. (`ray stop`
stops every Ray on the machine, a running command's private one too.)
"""

import argparse
import logging
import os
import subprocess
import sys
from contextlib import contextmanager

from hmlfd.cli import positive_int
from hmlfd.errors import HmlfdError

ADDRESS_ENV = "RAY_ADDRESS"  # Ray's own: the cluster its tools and ray.init() join
RESTARTS = 3  # times a dead worker is started again (and its task rerun) before the command fails


class _JoinCluster(argparse.Action):
    """--ray-address sets RAY_ADDRESS for this command and the commands it starts (the main
    job's stages), as a user of Ray's own tools would set it in the shell."""

    def __call__(self, parser, namespace, value, option_string=None):
        if not value.strip():
            parser.error(f"{option_string}: an empty address")
        os.environ[ADDRESS_ENV] = value
        setattr(namespace, self.dest, value)


def add_fanout_arguments(parser, default: int = 1, what: str = "worker processes") -> None:
    """--workers and --ray-address, the same in every command that fans out."""
    parser.add_argument("--workers", type=positive_int, default=default,
                        help=f"{what} (default {default}); more than 1 runs them as Ray actors, the results "
                        "the same for any number")
    parser.add_argument("--ray-address", metavar="ADDR", action=_JoinCluster,
                        help=f"join this running Ray cluster (host:port of its head, or 'auto'; default: the "
                        f"{ADDRESS_ENV} environment variable) and run the --workers there, spread over its nodes; "
                        "without it a local Ray with --workers CPUs is started and stopped. Every node needs "
                        "hmlfd installed (README: running on a cluster)")


def _ray():
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")  # no usage report, no prompt about it
    # a private local Ray generates its own token; saying so on every command is noise
    logging.getLogger("ray._private.authentication").setLevel(logging.ERROR)
    try:
        import ray
    except ImportError:
        raise HmlfdError("--workers > 1 runs on Ray, which is not installed: pip install 'ray==2.60.0' "
                         "(make setup installs it)") from None
    return ray


class _Worker:
    """One worker: `initializer(*initargs)` once, then the tasks it is given. An initializer's
    error is kept and raised by every task, so that the driver reports it as itself (a
    one-line HmlfdError stays one line) rather than as a dead actor."""

    def __init__(self, initializer, initargs):
        import signal

        signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the driver's to handle
        self._failed = None
        try:
            initializer(*initargs)
        except Exception as e:  # noqa: BLE001 - handed to the driver by the first task
            self._failed = e

    def _ready(self):
        if self._failed is not None:
            raise self._failed

    def call(self, fn, args):
        self._ready()
        return fn(*args)

    def call_many(self, fn, items):
        self._ready()
        return [fn(item) for item in items]

    def where(self) -> tuple:
        import ray

        self._ready()
        return os.getpid(), ray.get_runtime_context().get_node_id()


def _result(ray, ref):
    """A task's result; the task's own exception as itself (a one-line HmlfdError stays one
    line), a worker that died more than RESTARTS times as an HmlfdError."""
    try:
        return ray.get(ref)
    except ray.exceptions.RayTaskError as e:
        cause = getattr(e, "cause", None)
        if isinstance(cause, Exception):
            raise cause from None
        raise
    except ray.exceptions.RayActorError as e:
        raise HmlfdError(f"a worker process died and was restarted {RESTARTS} times without finishing its task: "
                         f"{str(e).splitlines()[0]}") from e


class _Pending:
    def __init__(self, ray, ref):
        self._ray, self.ref = ray, ref

    def get(self):
        return _result(self._ray, self.ref)


class RayPool:
    """`workers` actors; `imap` (results in the order of the items) and `apply_async`, the two
    ways hmlfd's commands hand out work."""

    def __init__(self, ray, actors):
        self._ray, self.actors = ray, actors
        self._in_flight = {id(a): [] for a in actors}

    def where(self) -> list[tuple]:
        """(pid, node id) of each worker."""
        return [_result(self._ray, a.where.remote()) for a in self.actors]

    def imap(self, fn, items, chunksize: int = 1):
        """fn(item) for every item, run on the workers, yielded in the items' order."""
        items = list(items)
        chunks = [items[i:i + chunksize] for i in range(0, len(items), chunksize)]
        # one task a worker: it gets the next seed only when it is free, as from a shared queue,
        # so none sits idle at the end while another still holds a queued task; the round trip
        # between tasks is under a millisecond against seconds of simulation (benchmarks/fanout.py)
        free = list(self.actors)
        pending, done, next_chunk, next_out = {}, {}, 0, 0
        while next_out < len(chunks):
            while free and next_chunk < len(chunks):
                actor = free.pop(0)
                pending[actor.call_many.remote(fn, chunks[next_chunk])] = (next_chunk, actor)
                next_chunk += 1
            ready, _ = self._ray.wait(list(pending), num_returns=1)
            index, actor = pending.pop(ready[0])
            done[index] = _result(self._ray, ready[0])
            free.append(actor)
            while next_out in done:
                yield from done.pop(next_out)
                next_out += 1

    def apply_async(self, fn, args=()) -> _Pending:
        """fn(*args) on the worker with the least work in hand; .get() waits for its result."""
        for key, refs in self._in_flight.items():
            if refs:
                ready, _ = self._ray.wait(refs, num_returns=len(refs), timeout=0)
                self._in_flight[key] = [r for r in refs if r not in ready]
        actor = min(self.actors, key=lambda a: len(self._in_flight[id(a)]))
        ref = actor.call.remote(fn, tuple(args))
        self._in_flight[id(actor)].append(ref)
        return _Pending(self._ray, ref)


HTTP2_PREFACE = b"PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n" + b"\x00\x00\x00\x04\x00\x00\x00\x00\x00"  # + empty SETTINGS
HTTP2_SETTINGS = 0x04  # the frame type a gRPC server (Ray's GCS, the Ray Client server) answers first


def _check_ray_head(address: str, timeout_s: float = 10.0) -> None:
    """A head that does not answer, or a service there that is not one (the dashboard's port,
    a web server), is a one-line error now, not minutes of retries inside ray.init. Ray's head
    is a gRPC server: it answers HTTP/2's connection preface with a SETTINGS frame."""
    import socket

    host, _, port = address.removeprefix("ray://").rpartition(":")
    if address == "auto" or not port.isdigit():
        return  # Ray finds it, or says what is wrong with the address
    try:
        connection = socket.create_connection((host.strip("[]"), int(port)), timeout=timeout_s)
    except OSError as e:
        raise HmlfdError(f"could not join the Ray cluster at {address}: nothing answers there ({e.strerror or e}); "
                         "is its head running (ray start --head)?") from None
    answer = b""
    try:
        connection.sendall(HTTP2_PREFACE)
        while len(answer) < 9:  # a frame's header
            chunk = connection.recv(9 - len(answer))
            if not chunk:
                break
            answer += chunk
    except OSError:  # silent until the timeout, or reset
        pass
    finally:
        connection.close()
    if len(answer) < 9 or answer[3] != HTTP2_SETTINGS:
        said = f"it answered {answer[:9]!r}" if answer else f"nothing came back in {timeout_s:g} s, or it hung up"
        raise HmlfdError(f"could not join the Ray cluster at {address}: what listens there is not a Ray head ({said}); "
                         "give the head's address as `ray start --head` prints it (port 6379 by default, "
                         "not the dashboard's 8265)")


def _stop_autoscaler_monitor(ray) -> None:
    """Kill a private local Ray's autoscaler monitor before ray.shutdown(). That stops the
    raylet and the GCS first; the monitor's SIGTERM handler then tries to report to the gone GCS,
    and shutdown waits a full second before it kills it: 1.0 of its 1.4 s. A fixed-size local Ray
    has nothing for the monitor to scale. Ray's own attributes (pinned ray==2.60.0); where they
    are not found, shutdown does it the slow way."""
    private = getattr(ray, "_private", None)
    node = getattr(getattr(private, "worker", None), "_global_node", None)
    monitor = getattr(getattr(private, "ray_constants", None), "PROCESS_TYPE_MONITOR", "monitor")
    for info in (getattr(node, "all_processes", None) or {}).get(monitor, []):
        process = getattr(info, "process", None)
        if process is not None and process.poll() is None:
            try:
                process.kill()
                process.wait(timeout=5)
            except (OSError, subprocess.TimeoutExpired):  # gone already, or not reaped yet: shutdown stops the rest
                pass


@contextmanager
def worker_pool(workers: int, initializer, initargs=(), address: str | None = None):
    """`workers` Ray actors that each run `initializer(*initargs)` once, as a RayPool. Starts a
    private local Ray with `workers` CPUs unless `address` (default: $RAY_ADDRESS) names a
    cluster to join, or Ray is already initialized in this process (then it is used, and left
    running)."""
    ray = _ray()
    address = address or os.environ.get(ADDRESS_ENV) or None
    started = not ray.is_initialized()
    if started:
        if address:
            _check_ray_head(address)
        try:
            if address:
                ray.init(address=address, include_dashboard=False, configure_logging=False,
                         log_to_driver=True)
            else:  # "local": never join another command's Ray on this machine
                ray.init(address="local", num_cpus=workers, include_dashboard=False, configure_logging=False,
                         log_to_driver=True)
        except (ConnectionError, ValueError, RuntimeError) as e:
            raise HmlfdError(f"could not {'join the Ray cluster at ' + address if address else 'start a local Ray'}: "
                             f"{str(e).splitlines()[0] if str(e) else type(e).__name__}") from e
    actors = []
    try:
        available = ray.cluster_resources().get("CPU", 0)
        if workers > available:
            raise HmlfdError(f"--workers {workers}: the Ray cluster has {available:g} CPUs")
        actor_class = ray.remote(num_cpus=1, max_restarts=RESTARTS, max_task_retries=RESTARTS)(_Worker)
        actors = [actor_class.options(scheduling_strategy="SPREAD").remote(initializer, tuple(initargs))
                  for _ in range(workers)]
        pool = RayPool(ray, actors)
        nodes = {node for _, node in pool.where()}  # also waits for every worker to be ready
        print(f"Ray: {workers} workers on {len(nodes)} node{'s' if len(nodes) > 1 else ''} "
              f"({'the cluster at ' + address if address else 'a local Ray'})", file=sys.stderr, flush=True)
        yield pool
    finally:
        for actor in actors:
            ray.kill(actor, no_restart=True)
        if started:
            try:
                if not address:
                    _stop_autoscaler_monitor(ray)
            finally:
                ray.shutdown()
