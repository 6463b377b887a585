"""Training driver: multi-agent SAC with the helper in the loop, under a perfect channel.

``cosim train SCENARIO --method M --out DIR`` runs :func:`train`. E = ``training.n_envs``
environments are stepped as one batch with the fixed control interval
``control.training_interval_s`` (0.1 s, as in the paper); every message is delivered at once
(perfect channel). An environment whose episode ends (every UAV arrived, or the horizon) starts
the next episode at the following step, until ``--episodes`` episodes were started; the
episode counter counts finished episodes. After every batched env step the learner makes
``training.updates_per_step`` updates of ``training.batch_size`` joint transitions (once
``training.warmup_steps`` transitions, collected with uniform random actions, are in the
buffer). A transition is stored for every environment that was live at the start of the step.

Outputs in DIR:

* ``checkpoint.pt`` -- everything needed to continue exactly: networks, optimizer state,
  lambda, replay buffer, every generator's state, the world state, the episode counter and the
  per-episode log. Plain data only (``torch.load(weights_only=True)``), written atomically
  every ``training.checkpoint_every`` episodes, at the end, and on Ctrl-C (the first Ctrl-C
  stops at the end of the current env step, saves and exits; a second one aborts at once).
  ``--resume`` continues from it; the result is the same as an uninterrupted run (same
  thread count, same machine). The replay buffer is saved in full (its filled part), which
  makes checkpoints of a paper-scale run tens of MB.
* ``policy.pt`` -- the execution-only policy (actor + the helper's policy module), written with
  every checkpoint; ``cosim evaluate --policy DIR/policy.pt`` reads it.
* ``episodes.csv`` -- one row per episode, in the order they end: episode, env_steps
  (transitions collected so far), reward (episode return, mean over UAVs), collision_risk,
  arrived_fraction, travel_time_mean_s, travel_time_max_s (over the episode's UAVs; the horizon
  for a UAV that never arrived), steps (control rounds of the episode), wall_s (training wall
  time so far), updates, and the learner's mean statistics since the previous logged episode
  (q_loss, v_loss, pi_loss, entropy, alpha, q_mean).
* ``curve.png`` -- learning curves (reward, arrived fraction, collision risk per episode).
* ``manifest.json`` -- scenario hash, seed, method, package versions, git revision, command
  line (and those of every resume).

Seeds: networks from ``seed``; starts and wind, warm-up/exploration actions, replay sampling
and the learner's re-sampled actions from four generators derived from ``seed``. Evaluation
(:mod:`cosim.jobs.evaluate`) draws its start configurations from a different stream.
"""

from __future__ import annotations

import contextlib
import io
import json
import math
import os
import signal
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch

from agents.replay import ReplayBuffer
from agents.sac import SACConfig, SACLearner
from agents.spaces import ACT_DIM
from cosim.atomic import write_bytes_atomic, write_csv_atomic, write_json_atomic
from cosim.plant.world import World
from cosim.policy import Policy
from cosim.provenance import command_line, git_revision, versions
from cosim.scenario import Scenario, ScenarioError
from helper.batched import StackedMessages
from helper.method import Method

__all__ = ["train", "Trainer", "CHECKPOINT_FORMAT", "helper_options", "set_threads"]

CHECKPOINT_FORMAT = "uav-cosim-checkpoint/1"
CHECKPOINT, POLICY, LOG, CURVE, MANIFEST = (
    "checkpoint.pt", "policy.pt", "episodes.csv", "curve.png", "manifest.json"
)
BEST, VALIDATION = "policy_best.pt", "validation.csv"
STAT_KEYS = ("q_loss", "v_loss", "pi_loss", "entropy", "alpha", "q_mean")
LOG_COLUMNS = (
    "episode", "env_steps", "reward", "collision_risk", "arrived_fraction",
    "travel_time_mean_s", "travel_time_max_s", "steps", "wall_s", "updates", *STAT_KEYS,
)
ARRIVAL_BAR = 0.95  # validation: arrivals count up to this, then collision risk decides
_STREAMS = {"env": 1, "act": 2, "replay": 3, "learner": 4}


def _generator(seed: int, stream: str) -> torch.Generator:
    return torch.Generator().manual_seed(int(seed) * 1_000 + _STREAMS[stream])


def keep_freed_memory() -> bool:
    """Ask glibc to keep freed memory instead of returning it to the OS (best effort).

    An update allocates and frees the same few MB-sized temporaries hundreds of times a second;
    by default glibc serves blocks this large with fresh ``mmap``s and unmaps them on free, so
    every temporary is page-faulted in again (a third of an update's time went to the kernel).
    Raising ``M_MMAP_THRESHOLD`` and ``M_TRIM_THRESHOLD`` keeps them in the heap for reuse. The
    process keeps its peak footprint (a few hundred MB). No effect off glibc.
    """
    try:
        import ctypes

        libc = ctypes.CDLL("libc.so.6")
        m_trim_threshold, m_mmap_threshold = -1, -3
        ok = libc.mallopt(m_mmap_threshold, 1 << 30) == 1
        return ok and libc.mallopt(m_trim_threshold, (1 << 31) - 1) == 1
    except (OSError, AttributeError):  # pragma: no cover - not glibc
        return False


def set_threads(threads: int | None) -> int:
    """Set torch's intra-op thread count (0 or None: the cores this process may use)."""
    if threads is None or threads == 0:
        try:
            threads = len(os.sched_getaffinity(0))
        except AttributeError:  # pragma: no cover - not Linux
            threads = os.cpu_count() or 1
    if threads < 0:
        raise ValueError(f"threads: must be >= 0, got {threads}")
    torch.set_num_threads(int(threads))
    return int(threads)


def helper_options(scn: Scenario) -> dict[str, Any]:
    """Options of the helper's message modules from the scenario (the temperature beta)."""
    return {} if scn.training.beta is None else {"beta": float(scn.training.beta)}


def _sac_config(scn: Scenario) -> SACConfig:
    t, w = scn.training, scn.world
    gamma = float(t.gamma)
    absorbing = w.reward.goal_cap / (1.0 - gamma) if gamma < 1.0 else None
    if absorbing is None:
        raise ScenarioError("training.gamma: must be < 1 (the goal state's value is r_g/(1-gamma))")
    return SACConfig(
        gamma=gamma,
        tau=float(t.tau),
        lr=float(t.lr),
        entropy=t.entropy if t.entropy == "auto" else float(t.entropy),
        init_entropy=float(t.entropy_init),
        alpha_lr=None if t.entropy_lr is None else float(t.entropy_lr),
        absorbing_value=absorbing,
    )


RESUME_FREE_KEYS = ("name", "description", "evaluation", "sweep", "radio", "message")
RESUME_FREE_TRAINING_KEYS = ("episodes", "checkpoint_every", "threads", "validation_episodes")


def training_hash(scn: Scenario) -> str:
    """Hash of the configuration a training run depends on; ``--resume`` requires it to match.

    Left out: labels, the radio, message and evaluation sections and the sweep (training runs
    under a perfect channel), and the bookkeeping keys ``training.episodes`` (resume with a
    larger ``--episodes`` to train longer), ``training.checkpoint_every`` and
    ``training.threads`` (a different thread count is allowed, but only the same one repeats
    an uninterrupted run bit for bit)."""
    import hashlib

    data = scn.model_dump(mode="json", exclude=set(RESUME_FREE_KEYS))
    for key in RESUME_FREE_TRAINING_KEYS:
        data["training"].pop(key, None)
    return hashlib.sha256(json.dumps(data, sort_keys=True).encode()).hexdigest()[:12]


class Trainer:
    """One training run in ``out_dir`` (see the module docstring)."""

    def __init__(
        self,
        scn: Scenario,
        method: str,
        out_dir: str | Path,
        seed: int | None = None,
        threads: int | None = None,
    ):
        self.scn = scn
        self.method = method
        self.out = Path(out_dir)
        self.seed = int(scn.seed if seed is None else seed)
        if self.seed < 0:
            raise ValueError(f"seed: must be >= 0, got {self.seed}")
        self.threads = set_threads(threads if threads is not None else scn.training.threads)
        keep_freed_memory()
        t = scn.training
        self.n_envs = int(t.n_envs)
        self.dt = float(scn.control.training_interval_s)
        self.world_params = scn.world
        n = self.world_params.num_uavs
        if Method.parse(method).agents_problem(n) is not None:
            raise ValueError(f"method: {method} needs K <= num_uavs - 1 = {n - 1}")
        self.config = _sac_config(scn)
        self.policy = Policy.fresh(method, n, seed=self.seed, obs_dim=self.world_params.obs_dim,
                                   share_parameters=bool(t.share_parameters),
                                   **helper_options(scn))
        self.policy.meta.update({"trained": True, "scenario": scn.name, "seed": self.seed})
        self.gens = {k: _generator(self.seed, k) for k in ("env", "act", "replay")}
        self.learner = SACLearner(
            self.policy.agents,
            StackedMessages(self.policy.helper),
            self.policy.helper.parameters(),
            self.config,
            generator=_generator(self.seed, "learner"),
        )
        self.buffer = ReplayBuffer(int(t.buffer_size), n, self.world_params.obs_dim, ACT_DIM)
        self.world = World(self.world_params, n_envs=self.n_envs)
        n_e = self.n_envs
        self.episode = 0  # finished episodes
        self.launched = 0  # started episodes
        self.running = torch.zeros(n_e, dtype=torch.bool)  # env holds an unfinished episode
        self.obs = self.world.observe()
        self.ep_return = torch.zeros(n_e, n, dtype=torch.float64)
        self.stat_sums = {key: torch.zeros((), dtype=torch.float64) for key in STAT_KEYS}
        self.stat_count = 0  # updates summed in stat_sums (since the last logged episode)
        self.env_steps = 0
        self.wall_s = 0.0
        self.rows: list[dict[str, Any]] = []
        self.validation: list[dict[str, Any]] = []  # one row per validated checkpoint
        self.best: dict[str, Any] | None = None  # the best validated checkpoint so far
        self._stop = False
        self.stopped_by = "episodes"  # or "time budget"
        self.on_step: Callable[[Trainer], None] | None = None  # test hook, after every env step

    # ------------------------------------------------------------------ control
    def request_stop(self) -> None:
        """Stop at the end of the current env step (checkpoint, then KeyboardInterrupt)."""
        self._stop = True

    @property
    def updates(self) -> int:
        return self.learner.updates

    # ------------------------------------------------------------------ episodes
    def _launch(self, total: int) -> None:
        """Start new episodes on idle environments while fewer than ``total`` were started."""
        idle = (~self.running).nonzero().squeeze(1)
        k = min(int(idle.numel()), total - self.launched)
        if k <= 0:
            return
        mask = torch.zeros(self.n_envs, dtype=torch.bool)
        mask[idle[:k]] = True
        self.obs = self.world.reset(self.gens["env"], env_mask=mask)
        self.ep_return[mask] = 0.0
        self.running |= mask
        self.launched += k

    def _step(self) -> None:
        """One batched env step, its transitions, its updates, and the episodes it ends."""
        world, t = self.world, self.scn.training
        obs = self.obs
        live = ~world.done
        active = live[:, None] & ~world.arrived
        if self.env_steps < t.warmup_steps:
            a = torch.rand(obs.shape[:-1] + (ACT_DIM,), generator=self.gens["act"]) * 2 - 1
        else:
            a = self.learner.act(obs, generator=self.gens["act"], flying=active)
        a = a * active.unsqueeze(-1)
        next_obs, reward, info = world.step(a, self.dt, self.gens["env"])
        idx = live.nonzero().squeeze(1)
        self.buffer.add(
            obs[idx], a[idx], reward[idx], next_obs[idx], active[idx], info["just_arrived"][idx]
        )
        self.ep_return += reward.to(torch.float64)
        self.env_steps += int(idx.numel())
        self.obs = next_obs
        if self.env_steps >= t.warmup_steps and len(self.buffer) >= t.batch_size:
            for _ in range(t.updates_per_step):
                stats = self.learner.update(self.buffer.sample(t.batch_size, self.gens["replay"]))
                for key in STAT_KEYS:
                    self.stat_sums[key] += stats[key]
            self.stat_count += t.updates_per_step
        ended = self.running & info["done"]
        if bool(ended.any()):
            self._log_episodes(ended.nonzero().squeeze(1).tolist())
            self.running &= ~ended

    def _log_episodes(self, envs: list[int]) -> None:
        m = self.world.metrics()
        nu = self.stat_count
        stats = {key: (float(v) / nu if nu else math.nan) for key, v in self.stat_sums.items()}
        for e in envs:
            self.episode += 1
            self.rows.append({
                "episode": self.episode,
                "env_steps": self.env_steps,
                "reward": float(self.ep_return[e].mean()),
                "collision_risk": float(m["collision_risk"][e]),
                "arrived_fraction": float(m["arrived"][e].to(torch.float64).mean()),
                "travel_time_mean_s": float(m["travel_time_s"][e].mean()),
                "travel_time_max_s": float(m["travel_time_s"][e].max()),
                "steps": int(m["rounds"][e]),
                "wall_s": round(self.wall_s, 3),
                "updates": self.updates,
                **stats,
            })
        for v in self.stat_sums.values():
            v.zero_()
        self.stat_count = 0

    # ------------------------------------------------------------------ run
    def run(
        self, episodes: int, progress: bool | None = None, time_budget_s: float | None = None
    ) -> dict[str, Any]:
        """Train until ``episodes`` episodes are done in total (counting resumed ones), or until
        the training wall time (counting resumed runs) reaches ``time_budget_s``; either way
        the end is a clean stop with a checkpoint (and, with validation, policy_best.pt)."""
        if episodes < 1:
            raise ValueError(f"episodes: must be >= 1, got {episodes}")
        every = int(self.scn.training.checkpoint_every)
        display = _Display(self, episodes, progress)
        old_handler = _install_sigint(self)
        t_last = time.perf_counter()
        try:
            with display:
                while True:
                    self._launch(episodes)
                    if not bool(self.running.any()):
                        break
                    before = self.episode
                    self._step()
                    now = time.perf_counter()
                    self.wall_s += now - t_last
                    t_last = now
                    if self.on_step is not None:
                        self.on_step(self)
                    display.step(self.episode != before)
                    if self.episode != before:
                        self._write_log()
                        if self.episode // every > before // every:
                            self.save()
                    if self._stop:
                        raise KeyboardInterrupt
                    if time_budget_s is not None and self.wall_s >= time_budget_s:
                        self.stopped_by = "time budget"
                        break
            self.save()
        except KeyboardInterrupt as exc:
            # a clean stop (end of an env step) is saved; a hard abort may have hit the middle
            # of a step, so the last periodic checkpoint stands
            if self._stop and not isinstance(exc, _HardAbort):
                self.save(validate=False)
            raise
        finally:
            _restore_sigint(old_handler)
        return self.summary()

    def summary(self) -> dict[str, Any]:
        last = self.rows[-min(len(self.rows), self.n_envs * 2):] if self.rows else []

        def mean(key: str) -> float:
            return sum(r[key] for r in last) / len(last) if last else math.nan

        return {
            "episodes": self.episode,
            "env_steps": self.env_steps,
            "updates": self.updates,
            "wall_s": self.wall_s,
            "reward": mean("reward"),
            "arrived_fraction": mean("arrived_fraction"),
            "collision_risk": mean("collision_risk"),
            "stopped_by": self.stopped_by,
        }

    # ------------------------------------------------------------------ files
    def _write_log(self) -> None:
        if self.rows:
            write_csv_atomic(self.rows, self.out / LOG, columns=list(LOG_COLUMNS))

    def save(self, validate: bool = True) -> None:
        """Checkpoint, execution-only policy and learning curve, each written atomically.

        With ``training.validation_episodes`` > 0 (and ``validate``), the policy is first flown
        deterministically from that many starts of the validation stream; the best so far is
        written to ``policy_best.pt`` (the most arrivals up to :data:`ARRIVAL_BAR`, then the least
        collision risk, then arrivals, then the shortest travel time). A Ctrl-C save skips it
        (the next periodic checkpoint validates)."""
        self.out.mkdir(parents=True, exist_ok=True)
        self.policy.meta.update({"episodes": self.episode, "updates": self.updates})
        k = int(self.scn.training.validation_episodes)
        fresh = not self.validation or self.validation[-1]["episode"] != self.episode
        if validate and k and fresh:
            self._validate(k)
        buf = io.BytesIO()
        torch.save(self.state_dict(), buf)
        write_bytes_atomic(self.out / CHECKPOINT, buf.getvalue())
        self.policy.save(self.out / POLICY, execution_only=True)
        self._write_log()
        if self.rows:
            plot_curves(self.rows, self.out / CURVE, f"{self.method} on {self.scn.name}",
                        self.validation)

    def _validate(self, k: int) -> None:
        from cosim.jobs.evaluate import VALIDATION_SEED_OFFSET, evaluate_policy

        res = evaluate_policy(self.scn, self.policy, episodes=k, seed=self.seed,
                              offset=VALIDATION_SEED_OFFSET)
        row = {"episode": self.episode, "updates": self.updates, "wall_s": round(self.wall_s, 3),
               **res}
        self.validation.append(row)
        # arrivals first up to the bar (0.95), then the least collision risk: a policy that
        # arrives by flying through the others must not win over one that avoids them
        arr = res["arrived_fraction"]
        key = [min(arr, ARRIVAL_BAR), -res["collision_risk"], arr, -res["travel_time_mean_s"]]
        if self.best is None or key > list(self.best["key"]):
            self.best = {**row, "key": key}
            meta_before = dict(self.policy.meta)
            self.policy.meta["validation"] = dict(row)
            self.policy.save(self.out / BEST, execution_only=True)
            self.policy.meta = meta_before
        write_csv_atomic(self.validation, self.out / VALIDATION)

    def state_dict(self) -> dict[str, Any]:
        return {
            "format": CHECKPOINT_FORMAT,
            "method": self.method,
            "seed": self.seed,
            "scenario_hash": self.scn.short_hash(),
            "training_hash": training_hash(self.scn),
            "episode": self.episode,
            "env_steps": self.env_steps,
            "wall_s": self.wall_s,
            "rows": list(self.rows),
            "validation": {"rows": list(self.validation), "best": self.best},
            "policy": self.policy.to_state(),
            "learner": self.learner.state_dict(),
            "replay": self.buffer.state_dict(),
            "generators": {k: g.get_state() for k, g in self.gens.items()},
            "world": self.world.state_dict(),
            "episodes": {
                "launched": self.launched,
                "running": self.running.clone(),
                "obs": self.obs.clone(),
                "ep_return": self.ep_return.clone(),
                "stat_sums": {k: v.clone() for k, v in self.stat_sums.items()},
                "stat_count": self.stat_count,
            },
        }

    def load_state_dict(self, state: dict[str, Any], source: str) -> None:
        if state.get("format") != CHECKPOINT_FORMAT:
            raise ValueError(f"{source}: not a {CHECKPOINT_FORMAT} file")
        for key, mine in (("method", self.method), ("seed", self.seed),
                          ("training_hash", training_hash(self.scn))):
            if state[key] != mine:
                what = {"method": "--method", "seed": "--seed",
                        "training_hash": "scenario (configuration hash of what training "
                                         "depends on)"}[key]
                raise ValueError(
                    f"{what}: the checkpoint in {source} was made with {key} {state[key]!r}, "
                    f"this run has {mine!r}"
                )
        loaded = Policy.from_state(state["policy"], source)
        self.policy.agents.load_state_dict(loaded.agents.state_dict())
        self.policy.helper.load_state_dict(loaded.helper.state_dict())
        self.policy.meta.update(loaded.meta)
        self.learner.load_state_dict(state["learner"])
        self.buffer.load_state_dict(state["replay"])
        for k, g in self.gens.items():
            g.set_state(state["generators"][k])
        self.world.load_state_dict(state["world"])
        self.episode = int(state["episode"])
        self.env_steps = int(state["env_steps"])
        self.wall_s = float(state["wall_s"])
        self.rows = [dict(r) for r in state["rows"]]
        val = state.get("validation") or {"rows": [], "best": None}
        self.validation = [dict(r) for r in val["rows"]]
        self.best = None if val["best"] is None else dict(val["best"])
        eps = state["episodes"]
        self.launched = int(eps["launched"])
        self.running = eps["running"].clone()
        self.obs = eps["obs"].clone()
        self.ep_return = eps["ep_return"].clone()
        self.stat_sums = {k: eps["stat_sums"][k].clone() for k in STAT_KEYS}
        self.stat_count = int(eps["stat_count"])

    def resume(self) -> None:
        path = self.out / CHECKPOINT
        if not path.exists():
            raise ValueError(f"--resume: no checkpoint at {path}")
        try:
            state = torch.load(path, map_location="cpu", weights_only=True)
        except Exception as exc:
            raise ValueError(f"--resume: cannot load {path} ({exc})") from None
        self.load_state_dict(state, str(path))

    def write_manifest(self, command: list[str], resumed: bool) -> None:
        self.out.mkdir(parents=True, exist_ok=True)
        path = self.out / MANIFEST
        entry = {"command": command, "time": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
                 "git_revision": git_revision(), "versions": versions(),
                 "threads": torch.get_num_threads()}
        if resumed and path.exists():
            manifest = json.loads(path.read_text())
            manifest.setdefault("resumed", []).append({**entry, "episode": self.episode})
        else:
            manifest = {
                "method": self.method,
                "seed": self.seed,
                "scenario_name": self.scn.name,
                "scenario_hash": self.scn.short_hash(),
                "training_hash": training_hash(self.scn),
                **entry,
                "scenario": self.scn.model_dump(mode="json", exclude={"sweep"}),
            }
        write_json_atomic(path, manifest)


# ---------------------------------------------------------------------------- display
class _Display:
    """A rich progress bar on a terminal; otherwise one line per E finished episodes (logs)."""

    def __init__(self, trainer: Trainer, total: int, progress: bool | None):
        from rich.console import Console

        self.tr = trainer
        self.total = total
        self.console = Console(stderr=True)
        self.live = self.console.is_terminal if progress is None else progress
        self._t0 = time.perf_counter()
        self._u0 = trainer.updates
        self._rate = 0.0
        self._n = 0
        self._printed = trainer.episode
        self.bar = None

    def __enter__(self) -> _Display:
        if self.live:
            from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

            self.bar = Progress(
                TextColumn("[bold]{task.description}"), BarColumn(),
                TextColumn("episode {task.completed:.0f}/{task.total:.0f}"),
                TextColumn("{task.fields[info]}"), TimeElapsedColumn(),
                console=self.console, transient=False,
            )
            self.bar.__enter__()
            self.task = self.bar.add_task(
                f"train {self.tr.method}", total=self.total, completed=self.tr.episode,
                info="",
            )
        return self

    def __exit__(self, *exc: Any) -> None:
        if self.bar is not None:
            self.bar.__exit__(*exc)

    def _updates_per_s(self) -> float:
        now = time.perf_counter()
        if now - self._t0 >= 2.0:
            self._rate = (self.tr.updates - self._u0) / (now - self._t0)
            self._t0, self._u0 = now, self.tr.updates
        return self._rate

    def _info(self) -> str:
        rows = self.tr.rows[-self.tr.n_envs:]
        if rows:
            rew = sum(r["reward"] for r in rows) / len(rows)
            risk = sum(r["collision_risk"] for r in rows) / len(rows)
            arr = sum(r["arrived_fraction"] for r in rows) / len(rows)
            txt = f"reward {rew:.3g}  arrived {arr:.2f}  risk {risk:.3f}"
        else:
            txt = "reward -  arrived -  risk -"
        return f"{txt}  {self._updates_per_s():.0f} upd/s"

    def step(self, ended: bool) -> None:
        self._n += 1
        if self.bar is not None:
            if ended or self._n % 25 == 0:
                self.bar.update(self.task, completed=self.tr.episode, info=self._info())
        elif ended and self.tr.episode - self._printed >= self.tr.n_envs:
            self._printed = self.tr.episode
            self.console.print(
                f"episode {self.tr.episode}/{self.total}  {self._info()}  "
                f"env steps {self.tr.env_steps}  updates {self.tr.updates}  "
                f"wall {self.tr.wall_s:.0f} s", highlight=False, soft_wrap=True,
            )


class _HardAbort(KeyboardInterrupt):
    """A second Ctrl-C: abort now, without a checkpoint."""


def _install_sigint(trainer: Trainer) -> Any:
    """First Ctrl-C: stop cleanly at the end of the env step; second: the default."""
    import threading

    if threading.current_thread() is not threading.main_thread():
        return None

    def handler(signum: int, frame: Any) -> None:
        if trainer._stop:
            raise _HardAbort
        trainer.request_stop()

    return signal.signal(signal.SIGINT, handler)


def _restore_sigint(old: Any) -> None:
    if old is not None:
        with contextlib.suppress(ValueError):
            signal.signal(signal.SIGINT, old)


# ---------------------------------------------------------------------------- curves
def plot_curves(
    rows: list[dict[str, Any]],
    path: str | Path,
    title: str,
    validation: list[dict[str, Any]] | None = None,
) -> None:
    """Reward, arrived fraction and collision risk per episode (with a moving average), and
    the deterministic validation results at the checkpoints (dots) when there are any."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from cosim.atomic import atomic_path

    ep = [r["episode"] for r in rows]
    win = max(1, min(50, len(rows) // 10))

    def smooth(vals: list[float]) -> list[float]:
        out, acc = [], 0.0
        for i, v in enumerate(vals):
            acc += v
            if i >= win:
                acc -= vals[i - win]
            out.append(acc / min(i + 1, win))
        return out

    fig, axes = plt.subplots(3, 1, figsize=(7, 7.5), sharex=True)
    for ax, key, label in zip(
        axes,
        ("reward", "arrived_fraction", "collision_risk"),
        ("episode return (mean over UAVs)", "arrived fraction", "collision risk"),
        strict=True,
    ):
        vals = [r[key] for r in rows]
        ax.plot(ep, vals, lw=0.5, alpha=0.35, color="tab:blue")
        ax.plot(ep, smooth(vals), lw=1.5, color="tab:blue", label="training (stochastic)")
        if validation and key != "reward":
            ax.plot([r["episode"] for r in validation], [r[key] for r in validation], ".",
                    ms=4, color="tab:orange", label="validation (deterministic)")
            ax.legend(loc="best", fontsize=7)
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    axes[-1].set_xlabel("episode")
    axes[0].set_title(title)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=90)
    plt.close(fig)


# ---------------------------------------------------------------------------- entry point
def train(
    scn: Scenario,
    method: str,
    out_dir: str | Path,
    episodes: int | None = None,
    seed: int | None = None,
    resume: bool = False,
    threads: int | None = None,
    progress: bool | None = None,
    command: list[str] | None = None,
    time_budget_min: float | None = None,
) -> dict[str, Any]:
    """Train ``method`` on ``scn`` into ``out_dir`` (module docstring); returns a summary.
    ``time_budget_min``: stop cleanly once the training wall time reaches it."""
    if time_budget_min is not None and not time_budget_min > 0:
        raise ValueError(f"--time-budget: must be > 0 minutes, got {time_budget_min}")
    out = Path(out_dir)
    trainer = Trainer(scn, method, out, seed=seed, threads=threads)
    if resume:
        trainer.resume()
    elif (out / CHECKPOINT).exists():
        raise ValueError(
            f"--out: {out} already holds a checkpoint; pass --resume to continue it "
            "or choose another directory"
        )
    total = int(scn.training.episodes if episodes is None else episodes)
    if total < 1:
        raise ValueError(f"--episodes: must be >= 1, got {total}")
    trainer.write_manifest(command if command is not None else command_line(), resume)
    budget = None if time_budget_min is None else 60.0 * float(time_budget_min)
    return trainer.run(total, progress=progress, time_budget_s=budget)
