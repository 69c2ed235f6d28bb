"""The pipe between the launcher and the link emulator (:mod:`deploy.netem.emulator`): the
launcher's handle on ``triseek netem serve`` (:class:`EmulatorProcess`) and the emulator's reader of
its commands (:func:`follow_launcher`). The protocol is the emulator module's docstring's.
"""

from __future__ import annotations

import json
import math
import sys
import threading


def follow_launcher(emu, lines=None) -> threading.Event:
    """Carry out on emulator ``emu`` the launcher's commands (``start T``, ``pos ROLE T X Y``,
    ``stats``, ``stop``) from ``lines`` (by default stdin) on a thread of its own; stops ``emu`` on
    ``stop`` or when the pipe closes. The event returned is set when the launcher said ``stop``
    (a closed pipe means it is gone)."""
    told_to_stop = threading.Event()

    def control() -> None:
        for line in sys.stdin if lines is None else lines:
            words = line.split()
            if words[:1] == ["pos"] and len(words) == 5 and words[1] in emu.positions:
                try:
                    t, x, y = (float(w) for w in words[2:])
                except ValueError:
                    continue
                if math.isfinite(t) and math.isfinite(x) and math.isfinite(y):
                    emu.learn(words[1], t, (x, y))
            elif words[:1] == ["start"] and len(words) == 2:
                emu.start_at(float(words[1]))
            elif words[:1] == ["stats"]:
                emu.want_stats = True
                emu.wake()
            elif words[:1] == ["stop"]:
                told_to_stop.set()
                break
        emu.stop()  # "stop", or the launcher closed the pipe (it is gone)

    threading.Thread(target=control, daemon=True, name="control").start()
    return told_to_stop


class EmulatorProcess:
    """The launcher's handle on ``triseek netem serve``: start it, tell it the start time, take
    its stats lines (``on_stats(dict)``, from a reader thread), stop it (its final stats)."""

    def __init__(self, spec: dict, out_dir, on_stats=lambda stats: None):
        import subprocess
        from pathlib import Path

        from common.io.proc import launcher_env

        self.spec_path = Path(out_dir) / "netem-spec.json"
        self.spec_path.write_text(json.dumps(spec, indent=2))
        self.log_path = Path(out_dir) / "netem.log"
        self.on_stats = on_stats
        self.final: dict | None = None
        self._ready = threading.Event()
        self._fresh = threading.Event()  # a stats line was handed on
        self._send_lock = threading.Lock()
        self._ready_msg: dict | None = None
        with self.log_path.open("wb") as logf:
            self.proc = subprocess.Popen([sys.executable, "-u", "-m", "deploy.netem.emulator", str(self.spec_path)],
                                         stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=logf, text=True,
                                         start_new_session=True, env=launcher_env())  # dies with us: die_with_parent
        (Path(out_dir) / "netem.pid").write_text(f"{self.proc.pid}\n")  # for whoever must clean up by PID
        self._reader = threading.Thread(target=self._read, daemon=True, name="netem-reader")
        self._reader.start()

    def _read(self) -> None:
        for line in self.proc.stdout:
            try:
                msg = json.loads(line)
            except ValueError:
                continue
            if msg.get("ready"):
                self._ready_msg = msg
                self._ready.set()
            elif "stats" in msg:
                if msg["stats"].get("final"):
                    self.final = msg["stats"]
                try:
                    self.on_stats(msg["stats"])
                except Exception:  # the session may be going down: the stats are still kept here
                    pass
                self._fresh.set()
        self._ready.set()

    def wait_ready(self, timeout: float) -> None:
        if not self._ready.wait(timeout) or self._ready_msg is None:
            tail = self.log_path.read_text(errors="replace").strip().splitlines()[-3:]
            code = self.proc.poll()
            raise RuntimeError("the link emulator did not come up" + (f" (exit code {code})" if code is not None else "")
                               + (": " + " | ".join(tail) if tail else "") + f" (log: {self.log_path})")

    def _send(self, line: str) -> None:
        with self._send_lock:  # the launcher's thread and Zenoh's callbacks (positions) both write
            try:
                self.proc.stdin.write(line + "\n")
                self.proc.stdin.flush()
            except (BrokenPipeError, ValueError, OSError):
                pass

    def start_at(self, start_wall: float) -> None:
        self._send(f"start {start_wall!r}")

    def position(self, role: str, stamp: float, xy) -> None:
        """Tell the emulator where agent ``role`` was at simulated time ``stamp`` (its radio's input)."""
        self._send(f"pos {role} {stamp!r} {float(xy[0])!r} {float(xy[1])!r}")

    def snapshot(self, timeout: float) -> None:
        """Ask for a stats line now and wait (at most ``timeout`` s) until ``on_stats`` has had it."""
        self._fresh.clear()
        self._send("stats")
        self._fresh.wait(timeout)

    def stop(self, timeout: float = 10.0) -> dict | None:
        """Stop forwarding; the final stats (``None`` if it died without them)."""
        self._send("stop")
        try:
            self.proc.wait(timeout)
        except Exception:
            self.proc.kill()
            self.proc.wait(5)
        self._reader.join(5)
        return self.final
