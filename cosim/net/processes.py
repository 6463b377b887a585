"""The nodes of a plan as separate OS processes (``python -m cosim.net``), one per group.

The helper gets a process of its own; the agents ``agents_per_process`` to a process. Each
process loads the policy file itself (saved to a temporary file when the plan has none),
logs to ``<log_dir>/<label>.log`` and exits on ``SHUTDOWN``, when the emulator's liveliness
token disappears, or when its parent process is gone.
"""

from __future__ import annotations

import contextlib
import os
import subprocess
import sys
import tempfile
from pathlib import Path

from cosim.net.auth import ENV_PASSWORD, ENV_USER, Credentials
from cosim.net.host import NodePlan

__all__ = ["NodeProcesses"]


class NodeProcesses:
    """Spawned node processes; :meth:`close` waits for them (and kills the ones that hang)."""

    def __init__(self, plan: NodePlan, run_id: str, connect: str, *, agents_per_process: int = 1,
                 lease_ms: int = 1000, log_dir: str | os.PathLike | None = None,
                 credentials: Credentials | None = None):
        self.plan = plan
        self.credentials = credentials  # handed over in the environment, never in argv
        self.processes: dict[str, subprocess.Popen] = {}
        self._tmpdirs: list[tempfile.TemporaryDirectory] = []
        self.log_dir = self._log_dir(log_dir)
        base = [sys.executable, "-m", "cosim.net", "--connect", connect, "--run-id", run_id,
                "--policy", str(self._policy_file()), "--dtype", plan.dtype,
                "--lease-ms", str(lease_ms), "--seed", str(plan.seed),
                "--ablation", plan.ablation]
        if not plan.deterministic:
            base.append("--stochastic")
        self.groups = {}  # label -> the agents hosted there
        jobs = []
        if plan.radio:
            jobs.append(("helper", ["--node", "helper"]
                         + (["--attention"] if plan.send_attention else [])))
        for i in range(0, plan.n, agents_per_process):
            g = list(range(i, min(i + agents_per_process, plan.n)))
            label = f"uav{g[0]}" if len(g) == 1 else f"uav{g[0]}-{g[-1]}"
            self.groups[label] = g
            jobs.append((label, ["--node", "agent", "--uavs", ",".join(map(str, g))]))
        for label, extra in jobs:
            self._spawn(label, base + extra)

    def _policy_file(self) -> Path:
        if self.plan.policy_path is not None:
            return Path(self.plan.policy_path)
        tmp = tempfile.TemporaryDirectory(prefix="uavcosim-policy-")
        self._tmpdirs.append(tmp)
        path = Path(tmp.name) / "policy.pt"
        self.plan.policy.save(path)
        return path

    def _log_dir(self, log_dir) -> Path:
        if log_dir is None:
            tmp = tempfile.TemporaryDirectory(prefix="uavcosim-nodes-")
            self._tmpdirs.append(tmp)
            return Path(tmp.name)
        path = Path(log_dir)
        path.mkdir(parents=True, exist_ok=True)
        return path

    def _spawn(self, label: str, argv: list[str]) -> None:
        env = dict(os.environ)
        env.setdefault("PYTHONUNBUFFERED", "1")
        repo = str(Path(__file__).resolve().parents[2])
        env["PYTHONPATH"] = repo + os.pathsep + env.get("PYTHONPATH", "")
        for key in (ENV_USER, ENV_PASSWORD):
            env.pop(key, None)
        if self.credentials is not None:
            env.update(self.credentials.to_env())
        log = open(self.log_dir / f"{label}.log", "wb")
        try:
            self.processes[label] = subprocess.Popen(
                argv, stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT,
                env=env, start_new_session=True)  # Ctrl-C reaches the orchestrator only
        finally:
            log.close()

    def check_running(self) -> None:
        """Raise if a node process has exited (during startup), with its log's tail."""
        for label, p in self.processes.items():
            if p.poll() is not None:
                raise RuntimeError(f"node process {label} exited with {p.returncode} during "
                                   f"startup:\n{self.log_tail(label)}")

    def pid(self, name: str) -> int | None:
        """OS pid of the process hosting node ``name`` (``uav3``, ``helper``) or None."""
        if name in self.processes:
            return self.processes[name].pid
        for label, g in self.groups.items():
            if name.startswith("uav") and int(name[3:]) in g:
                return self.processes[label].pid
        return None

    def log_tail(self, label: str, n: int = 2000) -> str:
        try:
            return (self.log_dir / f"{label}.log").read_text(errors="replace")[-n:]
        except OSError:
            return "(no log)"

    def close(self) -> None:
        for p in self.processes.values():
            try:
                p.wait(3.0)
            except subprocess.TimeoutExpired:
                p.kill()
                with contextlib.suppress(Exception):
                    p.wait(2.0)
        self.processes = {}
        for tmp in self._tmpdirs:
            with contextlib.suppress(Exception):
                tmp.cleanup()
        self._tmpdirs = []
