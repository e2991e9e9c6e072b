"""Worker processes for simulation jobs: one way to start and stop them."""

import multiprocessing
import signal
from contextlib import contextmanager


def _ignore_sigint_then(initializer, *initargs):
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent handles Ctrl-C and stops the pool
    initializer(*initargs)


@contextmanager
def worker_pool(workers: int, initializer, initargs=()):
    """A spawn-started Pool (no fork of a process holding VTK or Drake state) whose workers run
    `initializer(*initargs)` once, ignore Ctrl-C, and are terminated when the block ends."""
    context = multiprocessing.get_context("spawn")
    pool = context.Pool(workers, _ignore_sigint_then, (initializer, *initargs))
    try:
        yield pool
    finally:
        pool.terminate()
        pool.join()
