"""Real ``satp`` processes without paying the interpreter's start-up and imports in each (issue 31).

The crash and lock tests start many short ``python -m satp.cli ...`` processes (a writer killed at a commit
step, a reader right after it, a second writer refused by the lock); most of each one's CPU time was its
imports (typer, pydantic, polars, pyarrow, duckdb: ~0.7 CPU-s a process; torch ~2 s more). A
:class:`ForkServer` is one interpreter, started from this checkout with the environment the tests gave
their subprocesses, that imports the modules a test file's commands need and computes nothing (so no thread
pool exists in it: a fork copies none). Per command it forks a child that is what ``python -m satp.cli
ARGV`` (or ``python -c CODE ARGS``) would be from then on:

- its own process: its own pid (what a lock records), its own exit status as :class:`subprocess.Popen`
  gives it (``-9`` when a fault point, :func:`satp.faults.point`, sent it SIGKILL), its own stdout and
  stderr (files; stdin is ``/dev/null``), its own working folder;
- the environment the test asked for: the server's, with the ``SATP_*`` variables of the request set or
  removed (the fault points read ``SATP_KILL_AT`` / ``SATP_PAUSE_AT`` when they are reached; a variable
  read at import time could not be changed per command, so only ``SATP_*`` ones are accepted);
- it ends as an interpreter does: ``SystemExit``'s code, 1 and the traceback for an exception, the
  ``atexit`` handlers run, then ``os._exit``.

Measured (2026-12-24 02:00-02:13 UTC, this 2-core machine shared, load 3.3-7.7, nice 10, OMP_NUM_THREADS=1; two
interleaved rounds, each file alone in pytest, CPU-s = user+sys of the process tree, then wall), main at 3a0beb4
against this series: tests/data/test_ingest_commit.py 33.6/37.9 -> 12.1/11.5 CPU-s (wall 114/94 -> 32/29 s),
tests/pipeline/test_concurrency.py 18.8/20.3 -> 12.1/11.5 (41/48 -> 25/20), tests/test_commit.py 24.2/21.8 ->
12.8/11.1 (53/28 -> 24/11), tests/stages/test_sa_commit_kill.py 18.5/16.4 -> 9.9/7.7 (41/17 -> 21/8),
tests/cli/test_os_errors.py 13.7/15.3 -> 10.3/10.8 (31/16 -> 24/11): 110 -> 55 CPU-s and 241 -> 103 s a round.

``python -m tests._forkserver PRELOAD...`` is the server (requests and replies are JSON lines on its stdin
and stdout); :class:`ForkServer` starts it and hands out :class:`Child` handles, :func:`fork_server` is a
module-scoped fixture's body.
"""

from __future__ import annotations

import contextlib
import importlib
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
import traceback
from pathlib import Path
from typing import Iterator

ROOT = Path(__file__).resolve().parents[1]
#: what ``satp ingest`` and ``satp query`` import after the start-up, so that a child imports nothing (measured
#: 2026-12-24 under load: a forked ``satp ingest sind`` of 3 tiny records 0.22 CPU-s, ``satp query`` 0.08, against
#: 0.72 and 0.30 with ``satp.cli`` alone preloaded and ~1.0 and ~0.5 for a whole ``python -m satp.cli``)
CLI_PRELOAD = ["satp.cli", "satp.cli.ingest", "pydantic", "pydantic.type_adapter", "pydantic.fields", "pydantic.types",
               "annotated_types", "typer._adapters", "satp.engine", "numpy.ma", "multiprocessing.synchronize",
               "concurrent.futures", "filelock", "tqdm", "polars", "pyarrow.parquet", "duckdb", "satp.locks",
               "satp.commit", "satp.data.ingest", "satp.data.ingest.stage", "satp.query"]


# ---------------------------------------------------------------- the client (the test process)
class Child:
    """A command forked by the server: ``poll``, ``wait``, ``communicate``, ``kill`` as :class:`subprocess.Popen`."""

    def __init__(self, server: "ForkServer", pid: int, args: list[str], out: Path, err: Path):
        self.server, self.pid, self.args, self._out, self._err = server, pid, args, out, err
        self.returncode: int | None = None

    def poll(self) -> int | None:
        if self.returncode is None:
            self.returncode = self.server._ask({"op": "poll", "pid": self.pid})["rc"]
        return self.returncode

    def wait(self, timeout: float | None = None) -> int:
        if self.returncode is None:
            rep = self.server._ask({"op": "wait", "pid": self.pid, "timeout": timeout})
            if rep["rc"] is None:
                raise subprocess.TimeoutExpired(self.args, timeout)
            self.returncode = rep["rc"]
        return self.returncode

    def send_signal(self, sig: int) -> None:
        if self.returncode is None:
            os.kill(self.pid, sig)

    def kill(self) -> None:
        self.send_signal(signal.SIGKILL)

    def communicate(self, timeout: float | None = None) -> tuple[str, str]:
        self.wait(timeout)
        return self._read(self._out), self._read(self._err)

    @staticmethod
    def _read(p: Path) -> str:
        try:
            return p.read_text(errors="replace")
        finally:
            p.unlink(missing_ok=True)

    def result(self, timeout: float | None = None) -> subprocess.CompletedProcess:
        out, err = self.communicate(timeout)
        return subprocess.CompletedProcess(self.args, self.returncode, out, err)


class ForkServer:
    """One server (module docstring) started with ``env`` (the tests' subprocess environment) and, before
    it, ``prefix`` (e.g. ``setpriv ...``: the server and every child run under it)."""

    def __init__(self, preload: list[str], env: dict[str, str], prefix: tuple[str, ...] = ()):
        self.env = dict(env)
        self.tmp = Path(tempfile.mkdtemp(prefix="satp-fork-"))
        self._log = open(self.tmp / "server.log", "w+")
        self.proc = subprocess.Popen([*prefix, sys.executable, "-m", "tests._forkserver", *preload], cwd=ROOT,
                                     env=self.env, stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                     stderr=self._log, text=True, bufsize=1)
        self._n = 0
        self._ask({"op": "ready"})
        self.children: list[Child] = []

    def _ask(self, req: dict) -> dict:
        try:
            self.proc.stdin.write(json.dumps(req) + "\n")
            self.proc.stdin.flush()
            line = self.proc.stdout.readline()
        except (BrokenPipeError, OSError):
            line = ""
        if not line:
            self._log.seek(0)
            raise RuntimeError(f"the fork server died (rc {self.proc.poll()}): {self._log.read()[-3000:]}")
        return json.loads(line)

    def start(self, argv: list[str] | None = None, *, code: str | None = None, env: dict[str, str | None] | None = None,
              cwd: str | os.PathLike | None = None, pre: str | None = None) -> Child:
        """``python -m satp.cli *argv`` (or ``python -c code *argv``) as a new child; ``env``: ``SATP_*`` variables
        to set (None: remove) on top of the server's environment; ``pre``: Python code the child runs first
        (a test's change to this one process, e.g. a shorter timeout)."""
        argv = [str(a) for a in argv or []]
        bad = [k for k in (env or {}) if not k.startswith("SATP_")]
        assert not bad, f"only SATP_* variables are read after the imports; start another server for {bad}"
        self._n += 1
        out, err = self.tmp / f"{self._n}.out", self.tmp / f"{self._n}.err"
        rep = self._ask({"op": "start", "argv": argv, "code": code, "env": env or {}, "cwd": str(cwd or os.getcwd()),
                         "pre": pre, "out": str(out), "err": str(err)})
        args = [sys.executable, *(["-c", code] if code is not None else ["-m", "satp.cli"]), *argv]
        child = Child(self, rep["pid"], args, out, err)
        self.children.append(child)
        return child

    def run(self, argv: list[str] | None = None, *, code: str | None = None, env: dict[str, str | None] | None = None,
            cwd: str | os.PathLike | None = None, pre: str | None = None, timeout: float = 180
            ) -> subprocess.CompletedProcess:
        """What :func:`subprocess.run` with ``capture_output=True, text=True`` gives for the same command."""
        return self.start(argv, code=code, env=env, cwd=cwd, pre=pre).result(timeout)

    def close(self) -> None:
        for c in self.children:
            if c.returncode is None:
                with contextlib.suppress(Exception):
                    c.kill()
                    c.wait(30)
        with contextlib.suppress(Exception):
            self.proc.stdin.close()
        try:
            self.proc.wait(30)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
        self._log.close()
        for p in self.tmp.iterdir():
            p.unlink()
        self.tmp.rmdir()


@contextlib.contextmanager
def fork_server(preload: list[str], env: dict[str, str], prefix: tuple[str, ...] = ()) -> Iterator[ForkServer]:
    server = ForkServer(preload, env, prefix)
    try:
        yield server
    finally:
        server.close()


# ---------------------------------------------------------------- the server
def _child(req: dict, reply_fd: int) -> None:
    """In the forked child: become the command of ``req``; never returns."""
    code = 1
    try:
        os.close(reply_fd)
        for fd, path, flags in ((0, os.devnull, os.O_RDONLY), (1, req["out"], os.O_WRONLY | os.O_CREAT | os.O_TRUNC),
                                (2, req["err"], os.O_WRONLY | os.O_CREAT | os.O_TRUNC)):
            f = os.open(path, flags, 0o644)
            os.dup2(f, fd)
            os.close(f)
        os.chdir(req["cwd"])
        for k, v in req["env"].items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
        code = 0
        try:
            if req.get("pre"):
                exec(compile(req["pre"], "<pre>", "exec"), {"__name__": "__pre__"})
            if req["code"] is not None:
                sys.argv = ["-c", *req["argv"]]
                exec(compile(req["code"], "<string>", "exec"), {"__name__": "__main__"})
            else:
                sys.argv = ["satp", *req["argv"]]
                import runpy

                runpy.run_module("satp.cli", run_name="__main__", alter_sys=True)
        except SystemExit as e:  # what the interpreter does with it
            if e.code is None or isinstance(e.code, int):
                code = e.code or 0
            else:
                print(e.code, file=sys.stderr)
                code = 1
        except BaseException:  # noqa: BLE001 - the interpreter prints it and exits 1
            traceback.print_exc()
            code = 1
        import atexit

        atexit._run_exitfuncs()
    finally:
        with contextlib.suppress(Exception):
            sys.stdout.flush()
            sys.stderr.flush()
        os._exit(code)


def _wait(pid: int, timeout: float | None) -> int | None:
    deadline = None if timeout is None else time.monotonic() + timeout
    while True:
        done, status = os.waitpid(pid, os.WNOHANG)
        if done:
            return os.waitstatus_to_exitcode(status)
        if deadline is not None and time.monotonic() > deadline:
            return None
        time.sleep(0.005)


def serve(preload: list[str]) -> None:
    for m in preload:
        importlib.import_module(m)
    reply_fd = os.dup(1)
    reply = os.fdopen(reply_fd, "w", buffering=1)
    null = os.open(os.devnull, os.O_WRONLY)
    os.dup2(null, 1)  # nothing but the replies reaches the client's pipe
    os.close(null)
    for line in sys.stdin:
        req = json.loads(line)
        op = req["op"]
        if op == "ready":
            rep = {"pid": os.getpid()}
        elif op == "start":
            sys.stdout.flush()
            sys.stderr.flush()
            pid = os.fork()
            if pid == 0:
                _child(req, reply_fd)
            rep = {"pid": pid}
        elif op == "poll":
            rep = {"rc": _wait(req["pid"], 0)}
        elif op == "wait":
            rep = {"rc": _wait(req["pid"], req["timeout"])}
        else:
            rep = {"error": f"unknown op {op}"}
        reply.write(json.dumps(rep) + "\n")


if __name__ == "__main__":
    serve(sys.argv[1:])
