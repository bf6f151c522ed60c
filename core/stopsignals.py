"""Ctrl-C and SIGTERM for long command-line jobs (no bpy): the first signal asks the job to stop
(``should_stop()`` turns True) and lets it save its work; if it has not finished ``grace``
seconds later (a render holds the main thread in C code, where Python cannot act), or at a
second signal, a watchdog thread calls ``on_stuck()`` and ends the process with 128 + signal.

The watchdog hears the signal through ``signal.set_wakeup_fd``, which the C-level handler
writes at once, even while the main thread is inside Blender's renderer.
"""
from __future__ import annotations

import os
import signal
import sys
import threading
from typing import Callable

SIGNALS = (signal.SIGINT, signal.SIGTERM)


class StopSignals:
    def __init__(self, grace: float = 5.0, on_stuck: Callable[[int], None] | None = None,
                 say: Callable[[str], None] | None = None):
        self.grace = float(grace)
        self.on_stuck = on_stuck or (lambda signum: None)
        self.say = say or (lambda m: print(m, file=sys.stderr, flush=True))
        self.signum: int | None = None
        self._stop = threading.Event()
        self._done = threading.Event()
        self._old: dict = {}

    def should_stop(self) -> bool:
        return self._stop.is_set()

    @property
    def exit_code(self) -> int:
        return 128 + int(self.signum or 0)

    def _handler(self, signum, frame) -> None:  # the Python-level handler: nothing to do but note it
        self._note(signum)

    def _note(self, signum: int) -> None:
        if self.signum is None:
            self.signum = signum
            self._stop.set()

    def _watch(self, fd: int) -> None:
        seen = 0
        while True:
            try:
                data = os.read(fd, 64)
            except OSError:
                return
            if not data or self._done.is_set():
                return
            for signum in data:
                if signum not in SIGNALS:
                    continue
                seen += 1
                self._note(signum)  # the Python-level handler may have noted it already
                if seen == 1:
                    self.say(f"auto3r: {signal.Signals(signum).name}: stopping, saving the work "
                             f"(send it again to quit at once)")
                    threading.Thread(target=self._deadline, daemon=True).start()
                else:
                    self._give_up()

    def _deadline(self) -> None:
        if not self._done.wait(self.grace):
            self._give_up()

    def _give_up(self) -> None:
        if self._done.is_set():
            return
        try:
            self.on_stuck(self.signum)
        finally:
            sys.stderr.flush()
            os._exit(self.exit_code)

    def __enter__(self) -> "StopSignals":
        if threading.current_thread() is not threading.main_thread():
            raise RuntimeError("StopSignals must be entered on the main thread")
        self._r, self._w = os.pipe()
        os.set_blocking(self._w, False)
        self._old_fd = signal.set_wakeup_fd(self._w, warn_on_full_buffer=False)
        for s in SIGNALS:
            self._old[s] = signal.signal(s, self._handler)
        self._thread = threading.Thread(target=self._watch, args=(self._r,), name="auto3r-signals", daemon=True)
        self._thread.start()
        return self

    def __exit__(self, *exc) -> bool:
        self._done.set()
        for s, old in self._old.items():
            signal.signal(s, old)
        signal.set_wakeup_fd(self._old_fd)
        os.close(self._w)   # ends the watchdog's read
        self._thread.join(timeout=1.0)
        os.close(self._r)
        return False
