"""Start ``desectd --sim`` for a tool (``--sim``), or use a running daemon (``--socket``)."""

from __future__ import annotations

import contextlib
import ctypes
import os
import shutil
import signal
import subprocess
import sys
import tempfile
from collections.abc import Callable, Iterator

from daemon.client import ApiClient, status_until, wait_for_daemon
from safety.pendant import PendantClient
from tools.lib.toolenv import ROOT

PR_SET_PDEATHSIG = 1            # prctl: the signal this process gets when its parent dies


def _terminate_with(parent_pid: int) -> Callable[[], None]:
    """A ``preexec_fn`` for the tool's private daemon: SIGTERM (its orderly stop) when the
    tool dies, even by SIGKILL, so a killed tool never leaves a simulation running."""
    def arm() -> None:
        ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGTERM, 0, 0, 0)
        if os.getppid() != parent_pid:          # the tool died before the prctl took effect
            os._exit(1)
    return arm


@contextlib.contextmanager
def daemon_client(socket_path: str | None, sim: bool, timeout: float = 60.0,
                  keep_log_if: Callable[[], bool] | None = None) -> Iterator[ApiClient]:
    """Yield a client of a daemon: a fresh ``desectd --sim`` when ``sim``, else ``socket_path``.

    The private daemon's log is kept (its path printed) when the tool fails, and also after
    a success when ``keep_log_if()`` says so: a tool that recovered from a fault (an
    evaluation's retried run) still owes the log that says why it happened."""
    if not sim:
        with ApiClient(socket_path) as client:
            yield client
        return
    with tempfile.TemporaryDirectory(prefix="desect-tool-", dir="/tmp") as tmp:
        sock = os.path.join(tmp, "desectd.sock")
        log = open(os.path.join(tmp, "desectd.log"), "wb")
        # Its own e-stop port: a tool's private simulation must not collide with a daemon
        # already running on this machine (the tool finds the port in status).
        proc = subprocess.Popen([sys.executable, "-m", "daemon", "--sim", "--api-socket", sock,
                                 "--estop-port", "0"],
                                cwd=ROOT, stdout=log, stderr=subprocess.STDOUT,
                                preexec_fn=_terminate_with(os.getpid()))
        done = False
        try:
            client = wait_for_daemon(sock, timeout, alive=lambda: proc.poll() is None)
            with client:
                yield client
            done = True
        finally:
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
                try:
                    proc.wait(20)
                except subprocess.TimeoutExpired:
                    proc.kill()
            log.close()
            # the why is in the log: keep it, with the daemon's end
            if not done or (keep_log_if is not None and keep_log_if()):
                _keep_log(log.name)


def _keep_log(path: str) -> None:
    """A failed tool's private daemon log outlives its temporary folder."""
    kept = os.path.join(tempfile.gettempdir(), f"desect-tool-{os.getpid()}-desectd.log")
    with contextlib.suppress(OSError):
        shutil.copyfile(path, kept)
        print(f"the tool's daemon log: {kept}", file=sys.stderr)


def release_pendant(client: ApiClient, key: bytes | None) -> None:
    """Send ARM! (a keyed e-stop needs it before reset) and wait until the daemon saw it."""
    estop = client.call("status")["safety"]["estop"]
    if not estop["keyed"] or not estop["latched"]:
        return
    if key is None:
        raise SystemExit("the daemon's e-stop is keyed: pass --key FILE")
    pendant = PendantClient("127.0.0.1", estop["port"], key)
    pendant.arm()
    pendant.close()
    if not status_until(client, lambda s: s["safety"]["estop"]["armed"])["safety"]["estop"]["armed"]:
        raise SystemExit("the daemon did not take the ARM!: wrong key?")


#: More of the cycle's deadlines missed than this and a tool warns (sim: the machine is
#: probably too slow or too busy for the real-time simulation, and motions will fault).
LATE_FRACTION_WARN = 0.1


def late_cycle_warning(client: ApiClient) -> str | None:
    """A warning when the daemon's cycle has so far missed many of its deadlines, else None."""
    loop = client.call("status")["loop"]
    ran, missed = loop["cycles"], loop["missed_deadlines"]
    if ran < 25 or missed <= LATE_FRACTION_WARN * (ran + missed):
        return None
    return (f"warning: the daemon's cycle missed {missed} of {ran + missed} deadlines so far "
            f"(period p99 {loop['period_p99_us'] / 1000:.1f} ms at {loop['rate_hz']:.0f} Hz): "
            f"this machine is too slow or too busy for it now: the robot lags its commands "
            f"and the numbers are worse than on a host that keeps up (tools/bench cycle "
            f"measures it)")


def warn_if_cycle_late(client: ApiClient) -> None:
    """Print :func:`late_cycle_warning` to stderr when there is one."""
    late = late_cycle_warning(client)
    if late:
        print(late, file=sys.stderr, flush=True)


def ready_robot(client: ApiClient, key: bytes | None) -> None:
    """ESTOP/FAULT/DISABLED -> ENABLED: release the pendant, reset, enable (never forced
    past a cause that is still there: the daemon refuses and the tool says why)."""
    if client.call("status")["state"] == "ENABLED":
        return
    release_pendant(client, key)
    client.call("reset")
    client.call("enable")
