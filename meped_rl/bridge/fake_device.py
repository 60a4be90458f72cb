"""A fake Arduino on a pseudo-terminal: runs ``FirmwareModel`` (the firmware's specification) in a
thread behind a real tty, so ``SerialBridge`` and the runner can be exercised without the robot.

``python -m meped_rl.bridge.fake_device`` prints the port to point the bridge at and runs until
interrupted.
"""

from __future__ import annotations

import os
import select
import threading
import time
import tty
from collections.abc import Callable
from pathlib import Path

import numpy as np

from meped_rl.bridge.firmware_model import WATCHDOG_MS, FirmwareModel


class PtyFakeDevice:
    """The firmware model behind a pty. ``port`` is the tty to open; with ``link`` given, a symlink
    at that path points to it (like a udev name), so a replacement device can take the same name.

    ``mute = True`` makes it stop answering (a hung board); ``unplug()`` hangs up the tty (a pulled
    cable); ``stop()`` ends it.

    ``clock`` is the model's ``millis()``: a callable returning milliseconds (an int). By default it is
    real time since construction; tests pass their own clock to make the watchdog deterministic
    (time stands still until the test advances it, however slowly the threads get scheduled).
    ``model`` replaces the joint-target bridge's model (``FirmwareModel(ranges, watchdog_ms)``), e.g.
    by the DNN-CPG firmware's ``MotionFirmwareModel``.
    """

    def __init__(
        self,
        ranges: np.ndarray,
        link: str | Path | None = None,
        watchdog_ms: int = WATCHDOG_MS,
        clock: Callable[[], int] | None = None,
        model: FirmwareModel | None = None,
    ) -> None:
        self._clock = clock
        self.model = model if model is not None else FirmwareModel(ranges, watchdog_ms=watchdog_ms)
        self._master, self._slave = os.openpty()
        tty.setraw(self._slave)
        self.tty_name = os.ttyname(self._slave)
        self.link = Path(link) if link is not None else None
        if self.link is not None:
            tmp = self.link.with_name(self.link.name + ".tmp")
            tmp.unlink(missing_ok=True)
            tmp.symlink_to(self.tty_name)
            tmp.replace(self.link)
        self.port = str(self.link or self.tty_name)
        self.mute = False
        self.received = bytearray()
        self._lock = threading.Lock()
        self._running = True
        self._t0 = time.monotonic()
        self._thread = threading.Thread(target=self._serve, name="PtyFakeDevice", daemon=True)
        self._thread.start()

    def now_ms(self) -> int:
        """The model's current time (ms): ``clock()``, or real time since construction."""
        if self._clock is not None:
            return int(self._clock())
        return int((time.monotonic() - self._t0) * 1000)

    def _serve(self) -> None:
        while self._running:
            try:
                ready, _, _ = select.select([self._master], [], [], 0.005)
                data = os.read(self._master, 256) if ready else b""
            except OSError:
                return  # unplugged
            with self._lock:
                self.received.extend(data)
                acks = self.model.feed(data, self.now_ms())
            if acks and not self.mute:
                try:
                    os.write(self._master, b"".join(acks))
                except OSError:
                    return

    def state(self):
        """The model's state, read consistently with the serving thread."""
        with self._lock:
            self.model.tick(self.now_ms())
            return self.model.state, self.model.targets.copy()

    def unplug(self) -> None:
        """Hang up the tty, as a pulled USB cable does."""
        self._running = False
        self._thread.join()
        for fd in (self._master, self._slave):
            try:
                os.close(fd)
            except OSError:
                pass

    def stop(self) -> None:
        self.unplug()
        if self.link is not None:
            self.link.unlink(missing_ok=True)

    def __enter__(self) -> PtyFakeDevice:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()


if __name__ == "__main__":
    from meped_rl.assets import actuator_ranges

    dev = PtyFakeDevice(actuator_ranges("meped"))
    print(f"fake MePed bridge on {dev.port} (Ctrl-C to stop)", flush=True)
    try:
        while True:
            time.sleep(1.0)
            st, targets = dev.state()
            print(f"{st.name} targets={np.round(targets, 4).tolist()}", flush=True)
    except KeyboardInterrupt:
        dev.stop()
