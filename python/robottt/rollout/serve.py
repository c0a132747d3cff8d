"""Start and stop ``robottt-serve`` for a closed-loop evaluation through the daemon.

:func:`serve_binary` finds the daemon: ``$ROBOTTT_SERVE`` if set; in a source checkout
(``Cargo.toml`` next to ``python/``) ``cargo build --release -p robottt-serve`` into
``$CARGO_TARGET_DIR`` (default ``<repo>/target``, as the Makefile) — idempotent, a no-op
of a second or two once built, cargo's own progress on the terminal; else
``robottt-serve`` on ``PATH``. Anything missing or failing raises :class:`DaemonUnavailable`
with what happened, so a caller can fall back to evaluating in process.

:class:`ServeProcess` is one daemon serving one checkpoint under one robot name
(started, waited for until it says ``ready``, stopped with SIGTERM, killed if it does not
exit). :func:`serve_many` starts ``n`` of them under distinct robot names (one per
rollout worker: a daemon holds one policy state, so two workers cannot share one) and
stops them all on the way out, whatever happened.
"""

from __future__ import annotations

import atexit
import contextlib
import os
import shutil
import signal
import subprocess
import threading
import time
import uuid
from pathlib import Path
from typing import Iterator, Optional, Sequence

from robottt.rollout.drivers import DriverUnavailable

#: The guard limits the demo serves with: a little above the scripted expert's own
#: largest joint step (0.12 rad a step, robottt.sim.expert.JOINT_STEP), so the guard is a
#: safety net that a policy imitating the expert does not run into; grippers unlimited
#: (the station's gripper command is a position in [0, 1]). The staleness check is off:
#: the simulation waits for the answer, so an observation's age says nothing about the
#: robot (under load the 200 ms default would turn slow steps into holds).
SIM_GUARD_ARGS = ("--max-velocity", "0.15", "--max-gripper-step", "1", "--stale-ms", "0")


class DaemonUnavailable(DriverUnavailable):
    """robottt-serve could not be found, built or started (the message says why)."""


def repo_root() -> Optional[Path]:
    """The source checkout this package runs from (``Cargo.toml`` two levels above it), or None."""
    root = Path(__file__).resolve().parents[3]
    return root if (root / "Cargo.toml").is_file() and (root / "src").is_dir() else None


def serve_binary(build: bool = True, quiet: bool = False) -> Path:
    """The ``robottt-serve`` executable (see the module docstring for where it comes from)."""
    env = os.environ.get("ROBOTTT_SERVE")
    if env:
        exe = Path(env)
        if not (exe.is_file() and os.access(exe, os.X_OK)):
            raise DaemonUnavailable(f"ROBOTTT_SERVE={env} is not an executable file")
        return exe
    root = repo_root()
    cargo = shutil.which("cargo")
    if root is not None and cargo is not None and build:
        target = Path(os.environ.get("CARGO_TARGET_DIR", root / "target"))
        exe = target / "release" / "robottt-serve"
        cmd = [cargo, "build", "--release", "-p", "robottt-serve", "--bin", "robottt-serve"] + (
            ["-q"] if quiet else []
        )
        if not quiet:
            print(
                f"building robottt-serve: {' '.join(cmd[1:])} "
                f"(into {target}; minutes the first time, seconds after)",
                flush=True,
            )
        t = time.perf_counter()
        try:
            proc = subprocess.run(
                cmd,
                cwd=root,
                env={**os.environ, "CARGO_TARGET_DIR": str(target)},
                stdin=subprocess.DEVNULL,
                stdout=subprocess.DEVNULL,
                stderr=subprocess.PIPE if quiet else None,
                text=True,
            )
        except OSError as e:
            raise DaemonUnavailable(f"could not run cargo ({e})") from None
        if proc.returncode != 0:
            tail = (proc.stderr or "")[-2000:] if quiet else "(cargo's output is above)"
            raise DaemonUnavailable(
                f"`cargo build --release -p robottt-serve` failed (exit {proc.returncode}): {tail}"
            )
        if not exe.is_file():
            raise DaemonUnavailable(f"cargo build succeeded but {exe} does not exist")
        if not quiet:
            print(f"robottt-serve: {exe} ({time.perf_counter() - t:.0f} s)", flush=True)
        return exe
    on_path = shutil.which("robottt-serve")
    if on_path:
        return Path(on_path)
    why = (
        ("cargo is not installed" if cargo is None else "this is not a source checkout")
        if build
        else "building was not allowed"
    )
    raise DaemonUnavailable(
        f"robottt-serve not found ({why}; set ROBOTTT_SERVE to the executable, or put "
        "robottt-serve on PATH)"
    )


def build_in_background(log_path) -> Optional[subprocess.Popen]:
    """Start the build :func:`serve_binary` would run, at nice 19, output to ``log_path``.

    For a caller with a core to spare before it needs the daemon (the demo starts it when
    the baseline's trainer ends and leaves a core idle). Returns the process
    (``wait()`` on it, then call :func:`serve_binary`, which is then a no-op), or None where
    :func:`serve_binary` would not build ($ROBOTTT_SERVE set, no checkout, no cargo).
    """
    root, cargo = repo_root(), shutil.which("cargo")
    if os.environ.get("ROBOTTT_SERVE") or root is None or cargo is None:
        return None
    target = Path(os.environ.get("CARGO_TARGET_DIR", root / "target"))
    Path(log_path).parent.mkdir(parents=True, exist_ok=True)
    with open(log_path, "w") as log:
        try:
            return subprocess.Popen(
                [cargo, "build", "--release", "-p", "robottt-serve", "--bin", "robottt-serve"],
                cwd=root,
                env={**os.environ, "CARGO_TARGET_DIR": str(target)},
                stdin=subprocess.DEVNULL,
                stdout=log,
                stderr=subprocess.STDOUT,
                preexec_fn=lambda: os.nice(19),
            )
        except OSError:
            return None  # serve_binary will say why when it is called


class ServeProcess:
    """One ``robottt-serve --checkpoint CKPT --robot ROBOT`` subprocess; stderr collected."""

    def __init__(
        self,
        exe,
        checkpoint,
        robot: str,
        log_dir=None,
        seed: int = 0,
        extra_args: Sequence[str] = SIM_GUARD_ARGS,
        ready_timeout: float = 120.0,
    ):
        self.robot = robot
        self.lines: list = []
        self.returncode: Optional[int] = None
        args = [
            str(exe),
            "--checkpoint",
            str(checkpoint),
            "--robot",
            robot,
            "--seed",
            str(int(seed)),
            "--stats-every-s",
            "0",
            *extra_args,
        ]
        if log_dir is not None:
            Path(log_dir).mkdir(parents=True, exist_ok=True)
            args += ["--log-dir", str(log_dir)]
        self.args = args
        try:
            self.proc = subprocess.Popen(
                args,
                stdin=subprocess.DEVNULL,
                stdout=subprocess.DEVNULL,
                stderr=subprocess.PIPE,
                text=True,
            )
        except OSError as e:
            raise DaemonUnavailable(f"could not start {exe} ({e})") from None
        atexit.register(self.stop)
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()
        deadline = time.monotonic() + ready_timeout
        while not any("ready" in line for line in self.lines):
            if self.proc.poll() is not None:
                self._reader.join(5)
                self.proc.stderr.close()
                self.returncode = self.proc.returncode
                raise DaemonUnavailable(
                    f"robottt-serve exited with status {self.proc.returncode} before it was "
                    f"ready: {self.tail()}"
                )
            if time.monotonic() > deadline:
                self.stop()
                raise DaemonUnavailable(
                    f"robottt-serve did not say 'ready' within {ready_timeout:.0f} s: {self.tail()}"
                )
            time.sleep(0.05)

    def _read(self) -> None:
        for line in self.proc.stderr:
            self.lines.append(line.rstrip("\n"))

    def tail(self, n: int = 8) -> str:
        return " | ".join(self.lines[-n:]) or "(no output)"

    def stop(self, timeout: float = 20.0) -> Optional[int]:
        """SIGTERM (the daemon finishes its log and exits 0), SIGKILL after ``timeout`` s."""
        if self.returncode is not None or not hasattr(self, "proc"):
            return self.returncode
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(10)
        self._reader.join(5)
        with contextlib.suppress(Exception):
            self.proc.stderr.close()
        self.returncode = self.proc.returncode
        with contextlib.suppress(Exception):
            atexit.unregister(self.stop)
        return self.returncode


@contextlib.contextmanager
def serve_many(
    exe,
    checkpoint,
    n: int,
    log_dir=None,
    seed: int = 0,
    prefix: str = "robottt-eval",
    extra_args: Sequence[str] = SIM_GUARD_ARGS,
) -> Iterator[list]:
    """``n`` daemons serving ``checkpoint`` under robot names ``<prefix>-<tag>-<i>``; yields
    the list of :class:`ServeProcess` and stops every one of them on exit."""
    tag = uuid.uuid4().hex[:8]
    daemons: list = []
    try:
        for i in range(int(n)):
            d = None if log_dir is None else Path(log_dir) / f"daemon{i}"
            daemons.append(
                ServeProcess(
                    exe,
                    checkpoint,
                    f"{prefix}-{tag}-{i}",
                    log_dir=d,
                    seed=seed,
                    extra_args=extra_args,
                )
            )
        yield daemons
    finally:
        for d in daemons:
            d.stop()
