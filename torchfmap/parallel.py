"""Two CPUs for one job: a forked child process beside this one, and one BLAS thread each.

The eigensolver splits a spectrum in two slices and :mod:`torchfmap.prepared` solves two shapes at
once this way. Nothing here imports torch at import time (:func:`torch_threads` does when it
runs), so a child can be forked before torch has loaded (the command line imports torch while the
bases are being solved).
"""
from __future__ import annotations

import contextlib
import multiprocessing as mp
import os
import signal
import sys
import threading
from collections.abc import Callable, Iterator

__all__ = ["can_fork", "forked", "single_threaded_blas"]


def can_fork() -> bool:
    """Whether work may be split with a forked child process here: Linux, two or more CPUs
    available, no other Python thread running (forking is only safe while no other thread can hold
    a lock the child would need), not a daemonic pool worker, and not told to use one thread
    (``OPENBLAS_NUM_THREADS``/``OMP_NUM_THREADS`` = 1: a worker of a pool that shares out the cores)."""
    one_thread = os.environ.get("OPENBLAS_NUM_THREADS", os.environ.get("OMP_NUM_THREADS")) == "1"
    cpus = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    return (sys.platform.startswith("linux") and cpus >= 2 and not one_thread and threading.active_count() == 1
            and not mp.current_process().daemon)


@contextlib.contextmanager
def forked(fn: Callable, *args, niceness: int = 0) -> Iterator[Callable[[], object]]:
    """Run ``fn(*args)`` in a forked child process while the ``with`` block runs.

    ``niceness`` lowers the child's scheduling priority (``os.nice``), for a child that should
    take what this process leaves of the CPUs.

    Yields ``result()``, which waits for the child and returns what ``fn`` returned, the exception
    it raised, or ``None`` if the child died. Leaving the block before ``result()`` has returned
    (an error, an interrupt) stops the child; the child is always reaped.
    """
    ctx = mp.get_context("fork")
    receive, send = ctx.Pipe(duplex=False)
    child = ctx.Process(target=_child_main, args=(send, fn, args, niceness), daemon=True)
    child.start()
    send.close()
    got: list = []

    def result():
        if not got:
            try:
                got.append(receive.recv())
            except EOFError:  # the child died (killed, out of memory)
                got.append(None)
        return got[0]

    try:
        yield result
    finally:
        receive.close()
        if not got:
            child.terminate()
        child.join()


def _child_main(send, fn: Callable, args: tuple, niceness: int = 0) -> None:
    # Ctrl-C reaches the whole process group: the parent decides, and stops this child itself.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    if niceness:
        os.nice(niceness)
    try:
        send.send(fn(*args))
    except Exception as exc:  # reported to the parent, which decides what to do
        send.send(exc)
    finally:
        send.close()


@contextlib.contextmanager
def single_threaded_blas() -> Iterator[None]:
    """One BLAS thread in every BLAS library loaded (NumPy's, SciPy's, torch's), restored on exit.

    A forked child inherits the limit, so two processes share two cores without oversubscription.
    """
    from threadpoolctl import threadpool_limits

    with threadpool_limits(limits=1, user_api="blas"):
        yield


@contextlib.contextmanager
def torch_threads(n: int) -> Iterator[None]:
    """Run the block with ``n`` torch intra-op threads, then restore the previous count.

    For many small dense products (the partial solve's): on two cores, with a second thread
    they ran 5.7× slower here (19.9 s against 3.5 s for one FAUST_r cut), the threads' spin and
    hand-over costing more than they share.
    """
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(before)
