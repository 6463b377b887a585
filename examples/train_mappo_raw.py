"""MAPPO (or IPPO) from TorchRL's own parts on the crossing benchmark, with the emulated radio in
the loop: the UAVs learn what to send (``comm="raw"``: each action carries the vector a UAV
uploads; the base station relays the others' vectors, late or not at all when the link is
slow) and how to fly on what arrives.

Parts: ``cosim.envs.make_torchrl_env`` (the batched round with the radio), TorchRL's
``Collector``, ``MultiAgentMLP`` actor (shared weights, own inputs) and critic (centralised:
MAPPO; ``--critic local``: IPPO), a ``TanhNormal`` ``ProbabilisticActor``, ``ClipPPOLoss``
and the vectorised GAE. The discount counts simulated seconds: a round of Delta seconds
discounts by ``gamma ** (Delta / control.training_interval_s)`` (docs/environments.md).

Writes to ``--out``: ``curve.csv`` and ``curve.png`` (the learning curve: the batches' mean
reward per flying UAV-round, and the greedy policy's collision risk and arrivals on held-out
starts), ``ablation.csv`` (the learnt policy flown with the delivered vectors as they are and
zeroed, over the same starts) and ``policy.pt`` (the actor's and the critic's weights).

    python examples/train_mappo_raw.py --minutes 60 --out runs/mappo_raw
"""

from __future__ import annotations

import argparse
import csv
import time
from pathlib import Path

import torch
from tensordict.nn import NormalParamExtractor, TensorDictModule, TensorDictSequential
from torch import nn
from torchrl.collectors import Collector
from torchrl.envs.utils import ExplorationType, set_exploration_type, step_mdp
from torchrl.modules import MultiAgentMLP, ProbabilisticActor, TanhNormal
from torchrl.objectives import ClipPPOLoss
from torchrl.objectives.value.functional import vec_generalized_advantage_estimate

from cosim.envs import make_torchrl_env
from cosim.plant.metrics import summarize
from cosim.scenario import load

ROOT = Path(__file__).resolve().parents[1]
A = "agents"
AGE_SCALE = 10.0  # rounds: ages are fed as min(age, 10) / 10


class Features(nn.Module):
    """One flat input per agent: own state, the others' vectors, which are real, their ages,
    the radio context. ``zero_messages``: the delivered vectors read as zeros (the ablation)."""

    def __init__(self):
        super().__init__()
        self.zero_messages = False

    def forward(self, obs, message, mask, age, ctx):
        if self.zero_messages:
            message = torch.zeros_like(message)
        age = age.clamp(max=AGE_SCALE) / AGE_SCALE
        return torch.cat([obs, message.flatten(-2), mask.float(), age, ctx], -1)


def build(env, args):
    """(policy, critic, features): TorchRL modules over the environment's keys."""
    n, act = env.n_agents, env.core.action_dim
    feats = Features()
    keys = [(A, k) for k in ("observation", "message", "message_mask", "message_age",
                             "context")]
    feat_mod = TensorDictModule(feats, in_keys=keys, out_keys=[(A, "features")])
    n_in = sum(_size(env, k[1]) for k in keys)
    actor_net = nn.Sequential(
        MultiAgentMLP(n_in, 2 * act, n, centralized=False, share_params=True, depth=2,
                      num_cells=args.hidden, activation_class=nn.Tanh),
        NormalParamExtractor())
    actor = TensorDictSequential(
        feat_mod, TensorDictModule(actor_net, in_keys=[(A, "features")],
                                   out_keys=[(A, "loc"), (A, "scale")]))
    policy = ProbabilisticActor(
        actor, in_keys=[(A, "loc"), (A, "scale")], out_keys=[(A, "action")],
        spec=env.full_action_spec[A, "action"], distribution_class=TanhNormal,
        distribution_kwargs={"low": -1.0, "high": 1.0}, return_log_prob=True,
        log_prob_key=(A, "sample_log_prob"))
    critic_net = MultiAgentMLP(n_in, 1, n, centralized=args.critic == "central",
                               share_params=True, depth=2, num_cells=args.hidden,
                               activation_class=nn.Tanh)
    critic = TensorDictSequential(
        feat_mod, TensorDictModule(critic_net, in_keys=[(A, "features")],
                                   out_keys=[(A, "state_value")]))
    return policy, critic, feats


def _size(env, key: str) -> int:
    shape = env.core.fields[key][0]
    return int(torch.Size(shape).numel())


@torch.no_grad()
def advantages(batch, critic, gamma: float, lmbda: float, t_ref: float) -> None:
    """GAE with the discount per simulated second, written into ``batch`` (E, T); landed
    UAVs (their actions are ignored) get no advantage."""
    critic(batch)
    critic(batch["next"])
    reward = batch["next", A, "reward"]
    n = reward.shape[-2]
    per_agent = lambda t: t.unsqueeze(-2).expand(*t.shape[:-1], n, 1)  # noqa: E731
    g = per_agent(gamma ** (batch["next", "interval_s"] / t_ref))
    adv, target = vec_generalized_advantage_estimate(
        g, lmbda, batch[A, "state_value"], batch["next", A, "state_value"], reward,
        per_agent(batch["next", "done"]), per_agent(batch["next", "terminated"]), time_dim=1)
    flying = batch[A, "mask"].unsqueeze(-1)
    live = adv[flying]
    adv = torch.where(flying, (adv - live.mean()) / (live.std() + 1e-8), 0.0)
    batch.set((A, "advantage"), adv)
    batch.set((A, "value_target"), target)


@torch.no_grad()
def evaluate(scn, args, policy, feats, episodes: int, seed: int, zero: bool = False) -> dict:
    """The greedy policy on ``episodes`` held-out starts, each flown to its end."""
    env = make_torchrl_env(scn, num_envs=episodes, comm="raw", vector_dim=args.vector_dim,
                           seed=seed)
    feats.zero_messages = zero
    td = env.reset()
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        while not bool(env.core.done.all()):
            td = step_mdp(env.step(policy(td)))
    feats.zero_messages = False
    return summarize(env.metrics())


def train(args) -> None:
    torch.manual_seed(args.seed)
    torch.set_num_threads(args.threads)
    over = [f"radio.downlink.power_dbm={args.dl_power}"] if args.dl_power is not None else []
    scn = load(args.scenario, over + list(args.set))
    env = make_torchrl_env(scn, num_envs=args.envs, comm="raw", vector_dim=args.vector_dim,
                           seed=args.seed)
    policy, critic, feats = build(env, args)
    loss = ClipPPOLoss(policy, critic, clip_epsilon=0.2, entropy_coeff=args.entropy,
                       normalize_advantage=False)
    loss.set_keys(reward=(A, "reward"), action=(A, "action"), value=(A, "state_value"),
                  sample_log_prob=(A, "sample_log_prob"), done=(A, "done"),
                  terminated=(A, "terminated"), advantage=(A, "advantage"),
                  value_target=(A, "value_target"))
    optim = torch.optim.Adam(loss.parameters(), lr=args.lr)
    collector = Collector(env, policy, frames_per_batch=args.envs * args.steps, total_frames=-1,
                          auto_register_policy_transforms=False)  # the policy needs none
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    gamma, t_ref = float(scn.training.gamma), float(scn.control.training_interval_s)
    t0, last_eval, frames, rows = time.perf_counter(), -1e9, 0, []
    print(f"{scn.name}: N = {env.n_agents}, E = {args.envs}, vector_dim = {args.vector_dim}, "
          f"DL {scn.radio.downlink.power_dbm:g} dBm, critic {args.critic}, "
          f"{args.minutes:g} min")
    for it, batch in enumerate(collector):
        frames += batch.numel() * env.n_agents
        advantages(batch, critic, gamma, args.lmbda, t_ref)
        flat = batch.reshape(-1)
        for _ in range(args.epochs):
            for idx in torch.randperm(flat.shape[0]).split(args.minibatch):
                parts = loss(flat[idx])
                total = parts["loss_objective"] + parts["loss_critic"] + parts["loss_entropy"]
                optim.zero_grad()
                total.backward()
                nn.utils.clip_grad_norm_(loss.parameters(), 1.0)
                optim.step()
        collector.update_policy_weights_()
        wall = time.perf_counter() - t0
        flying = batch[A, "mask"]
        row = {"iteration": it, "minutes": wall / 60, "agent_steps": frames,
               "reward_per_flying_uav_round": float(batch["next", A, "reward"][flying].mean()),
               "mean_interval_s": float(batch["next", "interval_s"].mean())}
        done = wall >= args.minutes * 60
        if done or wall - last_eval >= args.eval_every * 60:
            last_eval = wall
            row.update({f"eval_{k}": v for k, v in evaluate(
                scn, args, policy, feats, args.eval_episodes, args.seed + 1).items()})
        rows.append(row)
        print(" ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}"
                       for k, v in row.items()), flush=True)
        if done:
            break
    collector.shutdown()
    write_outputs(out, rows, policy, critic)
    ablation(out, scn, args, policy, feats)


def write_outputs(out: Path, rows: list[dict], policy, critic) -> None:
    keys = sorted({k for r in rows for k in r}, key=lambda k: (k.startswith("eval"), k))
    with open(out / "curve.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=keys)
        w.writeheader()
        w.writerows(rows)
    torch.save({"policy": policy.state_dict(), "critic": critic.state_dict()},
               out / "policy.pt")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a, b) = plt.subplots(1, 2, figsize=(10, 3.6))
    a.plot([r["minutes"] for r in rows], [r["reward_per_flying_uav_round"] for r in rows])
    a.set(xlabel="minutes", ylabel="reward per flying UAV-round", title="training batches")
    ev = [r for r in rows if "eval_collision_risk" in r]
    b.plot([r["minutes"] for r in ev], [r["eval_collision_risk"] for r in ev], "o-",
           label="collision risk")
    b.plot([r["minutes"] for r in ev], [r["eval_arrived_fraction"] for r in ev], "s-",
           label="arrived fraction")
    b.set(xlabel="minutes", title="greedy policy, held-out starts")
    b.legend()
    fig.tight_layout()
    fig.savefig(out / "curve.png", dpi=120)


def ablation(out: Path, scn, args, policy, feats) -> None:
    """The learnt policy over the same starts, with the delivered vectors and with zeros."""
    seed, k = args.seed + 2, args.ablation_episodes
    rows = [{"vectors": name, **evaluate(scn, args, policy, feats, k, seed, zero)}
            for name, zero in (("delivered", False), ("zeroed", True))]
    with open(out / "ablation.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    for r in rows:
        print(f"ablation, vectors {r['vectors']:9}: collision risk {r['collision_risk']:.4f}, "
              f"arrived {r['arrived_fraction']:.3f}, travel {r['travel_time_mean_s']:.2f} s "
              f"({k} episodes)")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, required=True, help="wall-clock training budget")
    ap.add_argument("--out", default="runs/mappo_raw")
    ap.add_argument("--scenario", default=str(ROOT / "scenarios" / "crossing.yaml"))
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="scenario override (repeatable), e.g. world.num_uavs=8")
    ap.add_argument("--dl-power", type=float, default=36.0,
                    help="BS power in dBm (36: every UAV's 4-float vectors fit the cap)")
    ap.add_argument("--vector-dim", type=int, default=4)
    ap.add_argument("--critic", choices=("central", "local"), default="central",
                    help="central: MAPPO; local: IPPO")
    ap.add_argument("--envs", type=int, default=64)
    ap.add_argument("--steps", type=int, default=32, help="rounds per environment per batch")
    ap.add_argument("--epochs", type=int, default=4)
    ap.add_argument("--minibatch", type=int, default=256, help="environment-rounds")
    ap.add_argument("--hidden", type=int, default=128)
    ap.add_argument("--lr", type=float, default=3e-4)
    ap.add_argument("--lmbda", type=float, default=0.95)
    ap.add_argument("--entropy", type=float, default=1e-3)
    ap.add_argument("--eval-every", type=float, default=5.0, help="minutes")
    ap.add_argument("--eval-episodes", type=int, default=32)
    ap.add_argument("--ablation-episodes", type=int, default=128)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=1)
    train(ap.parse_args())


if __name__ == "__main__":
    main()
