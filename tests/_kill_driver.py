"""Kill one writer at every fault point of its commit, each kill a real SIGKILL of its own process, paying the
imports and the writer's work before its commit once.

``python -m tests._kill_driver SPEC.json`` (a clean environment; :func:`tests._commit_kill.kill_each` starts it)
imports the modules SPEC names (``preload``; nothing is computed in this process, so no thread pool exists
yet), then for each group (one writer, ``{"stage", "old", "work", "steps", "dests", "argv" | "call" +
"kwargs"}``, optionally ``"reruns"`` or ``"reruns_whole"``):

1. copies ``old`` (the older committed state) to ``work``, forks a process W that works there and runs the
   writer: the ``satp`` command line (``argv``: what ``python -m satp ARGV`` runs, :func:`satp.cli.main`)
   or a function (``call``: ``"module:function"`` with ``kwargs``; both name paths relative to ``work``);
2. when W reaches ``<stage>.commit:staged`` (everything staged, nothing changed yet: the point every kill of
   the commit passes), it copies ``work`` aside and, per step, forks a child that sets
   ``SATP_KILL_AT=<stage>.commit:<step>`` and goes on with the commit, so it dies by the real SIGKILL of
   :func:`satp.faults.point` there (or exits, which the test then reports); ``work`` as the child left it
   becomes ``dests[i]`` and the copy made at ``staged`` is put back for the next one. W then ends;
3. (``reruns``: one folder per step, where a copy of what its kill left goes) for a writer that reads
   nothing of the folder it commits into before its :class:`satp.commit.Commit` is made (the report: no
   skip check), W stops at that constructor instead: a child K goes on to ``staged`` and the kills (step
   2); then per step W copies what the kill left to ``reruns[i]``, puts it at ``work``'s place and forks
   a child that goes on from the constructor (which finishes a half-done commit first,
   :func:`satp.commit.settle`) to the writer's end: what running the writer again over that folder
   does, the writer's work before its commit paid once for the kills and the reruns together. Only for
   a writer whose work after its constructor is plain file writes: a child forked from a process that
   has computed would hang in a thread pool the fork did not copy (polars, Arrow). Otherwise
   (``reruns_whole``: likewise) each rerun is the whole writer, in a child forked from this process,
   which has computed nothing. A writer that decides from the folder first (a manifest skip: the floors,
   the cache) needs the whole rerun.

The children run the writer's own commit code on the folder the writer staged, from the same absolute
paths (the copy goes back under the same name; the child re-enters it), so what a kill leaves is what a
``kill -9`` of ``satp ...`` at that step leaves, and the state before ``staged`` is computed once instead
of once per step (a report's figures, the floors' fits). The staging folder is named after W (K), which
has ended by the time the test looks, like a killed writer's.

Prints one JSON line (:func:`run`): per step ``{"kill", "rc", "log", "cpu_s"}``, ``rc`` as
:class:`subprocess.Popen` gives it (-9: killed by SIGKILL), ``log`` the end of the child's output, ``cpu_s``
the child's CPU seconds; per rerun the same (``rc`` 0: the writer ended well); per group the same of W.
"""

from __future__ import annotations

import importlib
import json
import os
import shutil
import sys
import time


def _wait(pid: int, deadline: float) -> tuple[int | None, float | None]:
    """(rc as Popen gives it, CPU seconds) of child ``pid``; killed past ``deadline`` (rc None)."""
    while True:
        done, status, usage = os.wait4(pid, os.WNOHANG)
        if done:
            rc = -os.WTERMSIG(status) if os.WIFSIGNALED(status) else os.WEXITSTATUS(status)
            return rc, usage.ru_utime + usage.ru_stime
        if time.monotonic() > deadline:
            os.kill(pid, 9)
            os.waitpid(pid, 0)
            return None, None
        time.sleep(0.005)


def _log_to(path: str) -> None:
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
    os.dup2(fd, 1)
    os.dup2(fd, 2)
    os.close(fd)


def _read_log(path: str) -> str:
    try:
        with open(path, errors="replace") as f:
            return f.read()[-3000:]
    finally:
        os.unlink(path)


def _run_writer(group: dict) -> int:
    """Run the group's writer in this process; its exit code (a SystemExit's, 1 for an exception)."""
    try:
        if "argv" in group:
            sys.argv = ["satp", *group["argv"]]
            from satp.cli import main

            main()
        else:
            mod, fn = group["call"].split(":")
            getattr(importlib.import_module(mod), fn)(**group.get("kwargs", {}))
    except SystemExit as e:
        return e.code if isinstance(e.code, int) else (0 if e.code is None else 1)
    except BaseException:  # noqa: BLE001 - reported to the test through the log
        import traceback

        traceback.print_exc()
        return 1
    return 0


_CHILD = False  # set in a child forked at the hook: it runs the writer to its end (or death) and exits


def _writer(group: dict, out_path: str, deadline: float) -> None:
    """Process W (module docstring, steps 1-2): writes its results to ``out_path``, never returns."""
    import satp.commit as cm

    work, stage = group["work"], group["stage"]
    real = cm.point
    results: list[dict] = []

    def at(name: str) -> None:
        global _CHILD
        if name != f"{stage}.commit:staged" or results:
            return real(name)
        keep = work.rstrip("/") + ".at-staged"
        shutil.copytree(work, keep, symlinks=True)
        for step, dest in zip(group["steps"], group["dests"]):
            log = f"{dest}.log"
            pid = os.fork()
            if pid == 0:  # the killed writer: on with the commit, to its death at ``step``
                _CHILD = True
                _log_to(log)
                os.chdir(work)
                cm.point = real
                os.environ["SATP_KILL_AT"] = f"{stage}.commit:{step}"
                real(name)
                return None
            rc, cpu = _wait(pid, deadline)
            os.rename(work, dest)
            shutil.copytree(keep, work, symlinks=True)
            results.append({"kill": f"{stage}.commit:{step}", "rc": rc, "log": _read_log(log), "cpu_s": cpu})
        shutil.rmtree(keep)
        _finish(out_path, results)

    cm.point = at
    if group.get("reruns"):
        _rerun_at_commit(group, out_path, deadline, real)
    _run_and_end(group, work)


def _rerun_at_commit(group: dict, out_path: str, deadline: float, point) -> None:
    """Step 3 of the module docstring, in W: at the commit's constructor a child K goes on to the kills (step 2),
    then each rerun is a child forked here (``point``: the fault points as they are, no kill hook); their
    results go to ``out_path + ".reruns"``."""
    import satp.commit as cm

    work, stage = group["work"], group["stage"]
    real = cm.Commit.__init__
    results: list[dict] = []

    def init(self, folder, name, *a, **kw):
        global _CHILD
        if (kw.get("stage") or (a[0] if a else None) or name) != stage or results:
            return real(self, folder, name, *a, **kw)
        cm.Commit.__init__ = real
        pid = os.fork()
        if pid == 0:  # K: on with the commit, to ``staged`` and the kills
            return real(self, folder, name, *a, **kw)
        rc, cpu = _wait(pid, deadline)
        results.append({"kill": f"{stage}.commit:(kills)", "rc": rc, "log": "", "cpu_s": cpu})
        shutil.rmtree(work)  # the staged state K put back after its last kill
        for dest, again in zip(group["dests"], group["reruns"]):
            shutil.copytree(dest, again, symlinks=True)  # the rerun goes over a copy of what the kill left
            log = f"{again}.log"
            os.rename(again, work)
            pid = os.fork()
            if pid == 0:  # the writer run again: on from its commit, over what the kill left
                _CHILD = True
                _log_to(log)
                os.chdir(work)
                cm.point = point
                return real(self, folder, name, *a, **kw)
            rc, cpu = _wait(pid, deadline)
            os.rename(work, again)
            results.append({"kill": f"{stage}.rerun:{os.path.basename(again)}", "rc": rc, "log": _read_log(log),
                            "cpu_s": cpu})
        with open(out_path + ".reruns", "w") as f:
            json.dump(results[1:], f)
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(0 if results[0]["rc"] == 0 else 4)

    cm.Commit.__init__ = init


def _rerun_whole(group: dict, folder: str, deadline: float) -> dict:
    """Run the writer again, whole, in ``folder`` (a copy of what a kill left), in a child forked from this
    process (nothing computed here yet: no thread pool to lose in the fork)."""
    global _CHILD
    log = f"{folder}.log"
    pid = os.fork()
    if pid == 0:
        _CHILD = True
        _log_to(log)
        _run_and_end(group, folder)
    rc, cpu = _wait(pid, deadline)
    return {"kill": f"{group['stage']}.rerun:{os.path.basename(folder)}", "rc": rc, "log": _read_log(log),
            "cpu_s": cpu}


def _run_and_end(group: dict, work: str) -> None:
    """Run the writer in ``work``; only a forked child (or a writer that never reached its hook) ends here."""
    os.chdir(work)
    code = _run_writer(group)
    sys.stdout.flush()
    sys.stderr.flush()
    if _CHILD:
        os._exit(code)
    print(f"the writer ended (exit {code}) without reaching {group['stage']}'s commit")
    sys.stdout.flush()
    os._exit(code or 3)


def _finish(out_path: str, results: list[dict]) -> None:
    with open(out_path, "w") as f:
        json.dump(results, f)
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(0)


def run(spec: dict) -> dict:
    """Every group of ``spec`` (module docstring), one after another -> ``{"kills": [...], "writers": [...]}``:
    each step's result, and each group's process W (``{"stage", "rc", "log", "cpu_s"}``; rc 0: it reached
    ``staged`` and forked every step)."""
    for m in spec.get("preload", []):
        importlib.import_module(m)
    kills, writers, reruns = [], [], []
    for i, group in enumerate(spec["groups"]):
        deadline = time.monotonic() + float(spec.get("timeout_s", 240))
        shutil.copytree(group["old"], group["work"], symlinks=True)
        base = group["work"].rstrip("/")
        res_path, log = f"{base}.results-{os.getpid()}-{i}.json", f"{base}.writer.log"
        pid = os.fork()
        if pid == 0:
            _log_to(log)
            _writer(group, res_path, deadline)
        rc, cpu = _wait(pid, deadline)
        writers.append({"stage": group["stage"], "rc": rc, "log": _read_log(log), "cpu_s": cpu})
        for path, into in ((res_path, kills), (res_path + ".reruns", reruns)):
            if os.path.exists(path):
                with open(path) as f:
                    into += json.load(f)
                os.unlink(path)
        shutil.rmtree(group["work"], ignore_errors=True)
        for dest, again in zip(group["dests"], group.get("reruns_whole", [])):
            shutil.copytree(dest, again, symlinks=True)
            reruns.append(_rerun_whole(group, again, deadline))
    return {"kills": kills, "reruns": reruns, "writers": writers}


if __name__ == "__main__":
    with open(sys.argv[1]) as f:
        print(json.dumps(run(json.load(f))))
