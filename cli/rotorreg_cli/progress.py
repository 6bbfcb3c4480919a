"""The progress bar of ``rotorreg batch``, drawn on a terminal from the library's progress callback."""

from __future__ import annotations

import signal
import sys
import time
from contextlib import contextmanager

__all__ = ["ProgressBar", "interrupt_notice"]


class ProgressBar:
    """``\\r[#####     ] 123/1000, 2 failed  45.6 pairs/s`` on a stream, at most ~10 updates a second.

    Call it as ``bar(done, total, failed)`` (the callback of :func:`rotorreg.batch.run`); ``close()``
    ends the line. It turns itself off if the stream breaks.

    Parameters
    ----------
    stream : file, optional
        Where to draw (default: stderr).
    width : int
        Characters of the bar itself.
    """

    def __init__(self, stream=None, width=30):
        self.stream = stream or sys.stderr
        self.width = width
        self.enabled = True
        self.t0 = self.last = time.monotonic()
        self.drawn = False

    def __call__(self, done, total, failed=0):
        if not self.enabled or total <= 0:
            return
        now = time.monotonic()
        if done < total and now - self.last < 0.1:
            return
        self.last = now
        filled = int(self.width * done / total)
        rate = done / (now - self.t0) if now > self.t0 else 0.0
        text = f"\r[{'#' * filled}{' ' * (self.width - filled)}] {done}/{total}"
        if failed:
            text += f", {failed} failed"
        text += f"  {rate:.1f} pairs/s "
        try:
            self.stream.write(text)
            self.stream.flush()
            self.drawn = True
        except (OSError, ValueError):
            self.enabled = False

    def close(self):
        """End the bar's line (once), so that what follows starts on a line of its own."""
        if self.drawn:
            try:
                self.stream.write("\n")
                self.stream.flush()
            except (OSError, ValueError):
                pass
            self.drawn = False


@contextmanager
def interrupt_notice(bar, stream=None):
    """While inside, the first Ctrl-C closes ``bar`` and says that the pairs in progress are being recorded."""
    stream = stream or sys.stderr

    def on_sigint(signum, frame):
        signal.signal(signal.SIGINT, signal.default_int_handler)    # the second one stops at once
        bar.close()
        try:
            print("rotorreg: interrupted: recording the pairs in progress (Ctrl-C again to stop at once)",
                  file=stream, flush=True)
        except (OSError, ValueError):
            pass
        raise KeyboardInterrupt

    try:
        previous = signal.signal(signal.SIGINT, on_sigint)
    except ValueError:              # not the main thread: no notice
        yield
        return
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)
