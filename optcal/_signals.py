"""Holding interrupts back over a short step that must not be cut in two (renames, spawning a worker)."""

from __future__ import annotations

import contextlib
import signal
import threading

DEFERRED = tuple(getattr(signal, n) for n in ("SIGINT", "SIGTERM", "SIGHUP") if hasattr(signal, n))


@contextlib.contextmanager
def deferred(block=(), pending=None):
    """Hold SIGINT, SIGTERM and SIGHUP back while the block runs; deliver them, in order, after it.

    In the main thread the Python handlers (and the default actions) are replaced by one that only
    records the signal; afterwards the previous handlers are restored and every recorded signal is
    raised again, so an interrupt takes effect right after the block (a KeyboardInterrupt, the CLI's
    SIGTERM exception, or the default action). Ignored signals stay ignored. Elsewhere than the main
    thread (where Python runs no signal handler) the block just runs.

    ``block``: signals also blocked (``pthread_sigmask``) in this thread during the block, so that the
    processes spawned inside it start with them blocked (``exec`` keeps the mask): workers spawned with
    SIGINT blocked do not die of a Ctrl-C (sent to the whole process group) with a traceback before they
    can ignore it. A signal held by the mask reaches the recorder when the mask is lifted.

    ``pending``: a list the recorded signals are appended to as they arrive, for a block that can stop
    early when asked (IPOPT's iteration callback in :mod:`optcal._ipopt` checks it).

    Why the handlers are replaced, not the signals only masked: a mask is per thread, and the kernel
    hands a process-wide signal to another thread (CasADi or BLAS start one), after which Python runs
    the handler in the main thread all the same; and a mask is inherited by the processes spawned
    under it (SIGTERM blocked there would make their ``terminate()`` do nothing). A caught signal is
    reset to its default by ``exec``, so processes spawned here start with the usual handlers.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    pending = [] if pending is None else pending

    def record(signum, frame):
        pending.append(signum)

    previous, mask = {}, None
    try:
        for sig in DEFERRED:
            handler = signal.getsignal(sig)
            if handler is None or handler == signal.SIG_IGN:  # not installed from Python, or ignored
                continue
            previous[sig] = handler
            signal.signal(sig, record)
        if block and hasattr(signal, "pthread_sigmask"):
            mask = signal.pthread_sigmask(signal.SIG_BLOCK, block)
        yield
    finally:
        if mask is not None:
            signal.pthread_sigmask(signal.SIG_SETMASK, mask)  # runs `record` for a signal the mask held
        error = None
        for sig, handler in previous.items():
            try:
                signal.signal(sig, handler)
            except BaseException as exc:  # a new signal, to a handler already restored: restore the rest first
                error = error or exc
                signal.signal(sig, handler)
        if error is not None:
            raise error
        for sig in dict.fromkeys(pending):
            signal.raise_signal(sig)
