"""Training throughput per method: SAC updates/s and env steps/s (the `cosim train` inner loop).

* **updates/s**: full 4-agent SAC updates (:meth:`agents.sac.SACLearner.update`: policy, twin
  Q, V, target V, the helper's four message modules, entropy weight, one fused Adam step and
  the Polyak update) on minibatches of ``--batch`` joint transitions drawn from a filled replay
  buffer.
* **env steps/s**: what the driver does per batched step apart from the updates (actor forward
  for E = ``--n-envs`` environments through the helper's policy module, ``World.step`` with
  0.1 s, replay insertion), counted in transitions (E per batched step).
* **GFLOP/update** and achieved GFLOP/s: matrix-product FLOPs of one update (forward and
  backward) from ``torch.utils.flop_counter``, against the machine's large-matmul rate
  (``--peak``: a 2048^3 sgemm measured in the same run), which bounds what any implementation
  of this update reaches.

Methods are timed in interleaved windows (round robin, ``--windows`` each) so that load from
other processes on a shared machine hits all alike; the best window is reported, with the
median beside it.

    python benchmarks/bench_train.py [--threads 2] [--batch 256] [--methods vanilla mha3 ...]

``--channels``: the whole training loop (:class:`cosim.jobs.train.Trainer`: one batched env
step and its update, what ``cosim train`` repeats) under ``training.channel: perfect`` and
``emulated`` in one run, interleaved windows, on the scenario given (its training section:
batch, E, n-step); prints updates/s of both and their ratio per method:

    python benchmarks/bench_train.py --channels --scenario scenarios/crossing_radio.yaml \
        --threads 1 --methods isha3 vanilla
"""

from __future__ import annotations

import argparse
import platform
import statistics
import time

import torch
from torch.utils.flop_counter import FlopCounterMode

from agents.replay import ReplayBuffer
from agents.sac import SACConfig, SACLearner
from agents.spaces import ACT_DIM
from cosim import scenario as scn_mod
from cosim.jobs.train import keep_freed_memory
from cosim.plant.world import World
from cosim.policy import Policy
from helper.batched import StackedMessages

METHODS = ("none", "vanilla", "mha3", "isha3", "isha1")


class Case:
    def __init__(self, method: str, scn, batch: int, n_envs: int):
        n = scn.world.num_uavs
        params = scn.world
        od = params.obs_dim
        self.policy = Policy.fresh(method, n, seed=0, obs_dim=od,
                                   share_parameters=scn.training.share_parameters)
        self.msg = StackedMessages(self.policy.helper)
        self.learner = SACLearner(
            self.policy.agents, self.msg, self.policy.helper.parameters(),
            SACConfig(absorbing_value=100.0), torch.Generator().manual_seed(1),
        )
        g = torch.Generator().manual_seed(2)
        k = 20_000
        self.buf = ReplayBuffer(k, n, od, ACT_DIM)
        self.buf.add(
            torch.rand(k, n, od, generator=g), torch.rand(k, n, ACT_DIM, generator=g) * 2 - 1,
            torch.rand(k, n, generator=g), torch.rand(k, n, od, generator=g),
            torch.rand(k, n, generator=g) > 0.1, torch.rand(k, n, generator=g) > 0.98,
        )
        self.gen = g
        self.batch = batch
        self.world = World(params, n_envs=n_envs)
        self.env_gen = torch.Generator().manual_seed(3)
        self.obs = self.world.reset(self.env_gen)
        self.env_buf = ReplayBuffer(100_000, n, od, ACT_DIM)
        self.n_envs = n_envs

    def update(self) -> None:
        self.learner.update(self.buf.sample(self.batch, self.gen))

    def env_step(self) -> None:
        w = self.world
        if bool(w.done.all()):
            self.obs = w.reset(self.env_gen)
        live = ~w.done
        active = live[:, None] & ~w.arrived
        a = self.learner.act(self.obs, generator=self.gen, flying=active) * active.unsqueeze(-1)
        nxt, r, info = w.step(a, 0.1, self.env_gen)
        idx = live.nonzero().squeeze(1)
        self.env_buf.add(self.obs[idx], a[idx], r[idx], nxt[idx], active[idx],
                         info["just_arrived"][idx])
        self.obs = nxt

    def gflop_per_update(self) -> float:
        batch = self.buf.sample(self.batch, self.gen)
        with FlopCounterMode(display=False) as fc:
            self.learner.update(batch)
        return fc.get_total_flops() / 1e9


def rate(fn, seconds: float) -> float:
    fn()
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        fn()
        n += 1
    return n / (time.perf_counter() - t0)


def peak_gflops() -> float:
    a, b = torch.randn(2048, 2048), torch.randn(2048, 2048)
    a @ b
    best = 0.0
    for _ in range(3):
        t0 = time.perf_counter()
        for _ in range(5):
            a @ b
        best = max(best, 5 * 2 * 2048**3 / (time.perf_counter() - t0) / 1e9)
    return best


def channels(args) -> None:
    """``--channels``: the training loop under both channels (module docstring)."""
    import tempfile

    from cosim.jobs.train import Trainer

    trainers = {}
    for m in args.methods:
        for ch in ("perfect", "emulated"):
            extra = ["training.downlink_power_dbm=null"] if ch == "perfect" else []
            scn = scn_mod.load(args.scenario or scn_mod.builtin_path("paper"),
                               args.set + [f"training.channel={ch}", "training.warmup_steps=0",
                                           "training.critic_only_updates=0"] + extra)
            tr = Trainer(scn, m, tempfile.mkdtemp(prefix="bench-train-"), seed=0,
                         threads=args.threads)

            def step(tr=tr):
                tr._launch(10**9)
                tr._step()
            for _ in range(max(8, scn.training.batch_size // scn.training.n_envs + 2)):
                step()  # fill the buffer past one batch
            trainers[(m, ch)] = step
    rates: dict = {k: [] for k in trainers}
    for fn in trainers.values():
        rate(fn, 0.5)
    for _ in range(args.windows):
        for k, fn in trainers.items():
            rates[k].append(rate(fn, args.seconds))
    print(f"torch {torch.__version__}, {args.threads} thread(s); scenario "
          f"{args.scenario or 'paper'}; the training loop (one env step and one update)")
    print(f"{'method':8} {'perfect upd/s':>14} {'emulated upd/s':>15} {'ratio':>6} "
          f"{'(median ratio)':>15}")
    for m in args.methods:
        p, e = rates[(m, "perfect")], rates[(m, "emulated")]
        pairs = [b / a for a, b in zip(p, e, strict=True)]
        print(f"{m:8} {statistics.median(p):14.2f} {statistics.median(e):15.2f} "
              f"{statistics.median(e) / statistics.median(p):6.2f} "
              f"{statistics.median(pairs):15.2f}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", type=int, default=2, help="torch.set_num_threads (2)")
    ap.add_argument("--batch", type=int, default=256, help="SAC minibatch (256)")
    ap.add_argument("--n-envs", type=int, default=16, help="environments per batched step (16)")
    ap.add_argument("--methods", nargs="+", default=list(METHODS))
    ap.add_argument("--scenario", default=None, help="scenario YAML (default: the paper's)")
    ap.add_argument("--seconds", type=float, default=2.0, help="length of one window (2 s)")
    ap.add_argument("--windows", type=int, default=5, help="windows per method and metric (5)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="override a dotted scenario key, e.g. training.share_parameters=true")
    ap.add_argument("--channels", action="store_true",
                    help="the training loop under the perfect and the emulated channel")
    args = ap.parse_args()
    if args.channels:
        keep_freed_memory()
        return channels(args)

    torch.set_num_threads(args.threads)
    keep_freed_memory()
    scn = scn_mod.load(args.scenario or scn_mod.builtin_path("paper"), args.set)
    cases = {m: Case(m, scn, args.batch, args.n_envs) for m in args.methods}
    ups: dict[str, list[float]] = {m: [] for m in cases}
    eps: dict[str, list[float]] = {m: [] for m in cases}
    for c in cases.values():  # warm-up
        rate(c.update, 0.5)
        rate(c.env_step, 0.2)
    for _ in range(args.windows):
        for m, c in cases.items():
            ups[m].append(rate(c.update, args.seconds))
            eps[m].append(rate(c.env_step, args.seconds / 2) * c.n_envs)
    peak = peak_gflops()

    print(f"torch {torch.__version__}, {args.threads} thread(s), {platform.processor() or ''} "
          f"{platform.machine()}; batch {args.batch}, N = {scn.world.num_uavs}, "
          f"E = {args.n_envs}, shared parameters {scn.training.share_parameters}; "
          f"large-sgemm rate {peak:.0f} GFLOP/s")
    print(f"{'method':8} {'updates/s':>10} {'(median)':>9} {'ms/update':>10} {'GFLOP/upd':>10} "
          f"{'GFLOP/s':>8} {'env steps/s':>12} {'(median)':>9}")
    for m, c in cases.items():
        best, med = max(ups[m]), statistics.median(ups[m])
        gf = c.gflop_per_update()
        print(f"{m:8} {best:10.1f} {med:9.1f} {1e3 / best:10.1f} {gf:10.2f} {gf * best:8.0f} "
              f"{max(eps[m]):12.0f} {statistics.median(eps[m]):9.0f}")


if __name__ == "__main__":
    main()
