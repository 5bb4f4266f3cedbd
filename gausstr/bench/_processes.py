"""The child processes of ``gausstr bench model``: a measurement in a fresh interpreter (its
JSON result read back), and busy processes to compete with."""

from __future__ import annotations

import json
import os
import subprocess
import sys

__all__ = ["run_python", "child_case", "busy_processes", "stop_processes"]


def run_python(code: str, timeout: float = 3600, threads: int | None = None,
               spin: bool = False) -> dict:
    """Run ``code`` in a fresh interpreter and return the JSON of its last output line. Its
    environment has the thread defaults of :mod:`gausstr.threads` (``spin``: without them, the
    OpenMP runtime's own spinning wait policy, for comparison) and ``OMP_NUM_THREADS=threads``;
    this checkout comes first on its path."""
    from ..threads import ENV_DEFAULTS, apply_env_defaults

    env = dict(os.environ)
    if spin:
        for k in ENV_DEFAULTS:
            env.pop(k, None)
    else:
        apply_env_defaults(env)
    if threads is not None:
        env["OMP_NUM_THREADS"] = str(threads)
    root = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    env["PYTHONPATH"] = os.pathsep.join([root] + [p for p in [env.get("PYTHONPATH")] if p])
    out = subprocess.run([sys.executable, "-W", "ignore", "-c", code], capture_output=True,
                         text=True, timeout=timeout, env=env)
    if out.returncode != 0:
        tail = (out.stderr or out.stdout).strip().splitlines()[-3:]
        return {"error": f"exit {out.returncode}: " + " | ".join(tail)}
    return json.loads(out.stdout.strip().splitlines()[-1])


def child_case(fn: str, variant: str, device: str, reps: int, threads: int, **kw) -> dict:
    """``gausstr.bench.model.<fn>(variant, device, reps, **kw)`` in a fresh interpreter with
    ``threads`` torch threads: its result dict."""
    extra = "".join(f", {k}={v!r}" for k, v in kw.items())
    code = ("import json, torch; from gausstr.bench import model as m; "
            f"torch.set_num_threads({threads}); "
            f"print(json.dumps(m.{fn}({variant!r}, {device!r}, {reps}{extra})))")
    return run_python(code, timeout=3600, threads=threads)


def busy_processes(n: int) -> list:
    """``n`` processes spinning at ``while True: pass`` (stop them with :func:`stop_processes`)."""
    return [subprocess.Popen([sys.executable, "-c", "while True: pass"],
                             stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
            for _ in range(n)]


def stop_processes(procs) -> None:
    """Kill the processes ``procs`` and wait for them."""
    for p in procs:
        p.kill()
    for p in procs:
        p.wait()
