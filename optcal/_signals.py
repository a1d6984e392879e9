"""Holding interrupts back over a short step that must not be cut in two (renames, spawning a worker)."""

from __future__ import annotations

import contextlib
import signal
import threading

DEFERRED = tuple(getattr(signal, n) for n in ("SIGINT", "SIGTERM", "SIGHUP") if hasattr(signal, n))


@contextlib.contextmanager
def deferred():
    """Hold SIGINT, SIGTERM and SIGHUP back while the block runs; deliver them, in order, after it.

    In the main thread the Python handlers (and the default actions) are replaced by one that only
    records the signal; afterwards the previous handlers are restored and every recorded signal is
    raised again, so an interrupt takes effect right after the block (a KeyboardInterrupt, the CLI's
    SIGTERM exception, or the default action). Ignored signals stay ignored. Elsewhere than the main
    thread (where Python runs no signal handler) the block just runs.

    Why not ``pthread_sigmask``: it blocks a signal in the calling thread only, and the kernel then
    hands a process-wide signal to another thread (CasADi or BLAS start one), after which Python runs
    the handler in the main thread all the same; and a mask is inherited by processes spawned inside
    the block, so their ``terminate()`` would do nothing. A caught signal is reset to its default by
    ``exec``, so workers spawned here start with the usual handlers.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    pending = []

    def record(signum, frame):
        pending.append(signum)

    previous = {}
    try:
        for sig in DEFERRED:
            handler = signal.getsignal(sig)
            if handler is None or handler == signal.SIG_IGN:  # not installed from Python, or ignored
                continue
            previous[sig] = handler
            signal.signal(sig, record)
        yield
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)  # a signal arriving now reaches `record` or `handler`: either acts once
        for sig in dict.fromkeys(pending):
            signal.raise_signal(sig)
