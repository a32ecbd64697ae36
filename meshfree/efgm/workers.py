"""Worker threads of the shape-function evaluation and the stiffness assembly: how many
(``MESHFREE_THREADS``, else the cores this process may use, at most MAX_DEFAULT_THREADS), and
:func:`in_order`, which runs jobs on them and yields the results in submission order, so the entries
are the same to the last bit for any number of threads.
"""

from concurrent.futures import ThreadPoolExecutor
import contextlib
import os
import threading
from ..errors import SceneError


# worker threads of the shape-function evaluation (see _evaluate_blocks) and of the stiffness assembly
# (meshfree.efgm.stiffness_matrix): MESHFREE_THREADS, else the cores this process may run on, at most
# MAX_DEFAULT_THREADS (the GIL serialises the Python between NumPy calls, so more threads gain little);
# set_threads / using_threads override both
THREADS_ENV = "MESHFREE_THREADS"
MAX_DEFAULT_THREADS = 4
_threads = None
_pools = {}
_pools_lock = threading.Lock()


def threads():
    """The number of threads the shape-function evaluation and the stiffness assembly use (see
    :data:`THREADS_ENV`)."""
    if _threads is not None:
        return _threads
    text = os.environ.get(THREADS_ENV, "").strip()
    if text:
        try:
            value = int(text)
        except ValueError:
            value = 0
        if value < 1:
            raise SceneError(f"must be a whole number >= 1, got {text!r}", key=THREADS_ENV, source="environment")
        return value
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    return max(1, min(MAX_DEFAULT_THREADS, cores))


def set_threads(n):
    """Use ``n`` threads (an int >= 1, or None for the default of :func:`threads`); returns the previous
    setting. Results do not depend on it."""
    global _threads
    if n is not None and (int(n) != n or n < 1):
        raise ValueError(f"set_threads: need a whole number >= 1 or None, got {n!r}")
    previous, _threads = _threads, None if n is None else int(n)
    return previous


@contextlib.contextmanager
def using_threads(n):
    """Context manager: :func:`set_threads` (n) inside, the previous setting restored after."""
    previous = set_threads(n)
    try:
        yield
    finally:
        set_threads(previous)


def _pool(n):
    """A process-wide pool of ``n`` worker threads, made on first use and kept (a forked child, which
    inherits the pools but not their threads, starts afresh: see _forget_pools)."""
    with _pools_lock:
        if n not in _pools:
            _pools[n] = ThreadPoolExecutor(max_workers=n, thread_name_prefix="meshfree-mls")
        return _pools[n]


def _forget_pools():
    global _pools_lock
    _pools.clear()                  # their threads did not survive the fork: work queued there never ran
    _pools_lock = threading.Lock()


if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_forget_pools)


def in_order(jobs, n_threads):
    """Run ``jobs``, an iterable of (tag, fn, args) that the caller may produce lazily, and yield
    (tag, fn(*args)) in the order of the jobs. With ``n_threads`` > 1 the calls run in the shared pool
    of that many worker threads, at most ``n_threads`` + 1 of them submitted and not yet yielded (so the
    next job is drawn from ``jobs`` only as a result is taken); else each runs in the calling thread as
    it comes. The results do not depend on ``n_threads`` as long as each fn is a pure function of its
    arguments. An exception raised by a job is raised here, when its result is taken."""
    if n_threads <= 1:
        for tag, fn, args in jobs:
            yield tag, fn(*args)
        return
    pool, pending = _pool(n_threads), []
    for tag, fn, args in jobs:
        pending.append((tag, pool.submit(fn, *args)))
        if len(pending) > n_threads:
            tag0, work = pending.pop(0)
            yield tag0, work.result()
    while pending:
        tag0, work = pending.pop(0)
        yield tag0, work.result()
