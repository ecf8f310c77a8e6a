"""IQL training diagnostic: Q, V, advantage and weight statistics while training, and seeded evaluations.

    .venv/bin/python benchmarks/iql_diagnostic.py --task hopper-expert --file DATA.hdf5 \\
        [--steps 30000] [--eval-every 5000] [--log-every 1000] [--set normalize_states=false]

Every ``--log-every`` updates it prints, on the current batch: Q (min of the target critics), V,
the advantage Q − V (mean, std, 99th percentile), the AWR weights exp(β (Q − V)) clipped at 100
(mean, share saturated, effective sample size as a share of the batch), the actor's log σ, the
squared error of its mean against the batch actions and the actor lr. Every ``--eval-every`` it
evaluates the mean action and prints, over a fixed subsample of the data, the share of the total
AWR weight that falls on transitions within 100 steps of an episode's terminal (a fall) next to
that region's share of the data. On a rebuilt hopper-expert where IQL collapsed, a quarter of the weight sat on
the 4.5 % of transitions before falls and the effective batch was ~5 %, with raw and normalised
states alike; what separated the collapsing run from the working one was state normalisation
(see ``cabi_core/agents/iql.py``).
One process, ``--threads`` torch threads (default 1). Prints one JSON line at the end.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
import torch


def near_fall_mask(transitions, horizon: int = 100) -> np.ndarray:
    """Rows within ``horizon`` steps of a terminal of the same episode."""
    ep = np.asarray(transitions.extras["episode"])
    term = transitions.terminals > 0
    steps_to_end = np.zeros(len(ep), dtype=np.int64)
    nxt = 0
    for i in range(len(ep) - 1, -1, -1):  # rows are in episode order
        if i == len(ep) - 1 or ep[i + 1] != ep[i]:
            nxt = 0
        steps_to_end[i] = nxt
        nxt += 1
    fell = np.zeros(ep.max() + 1, dtype=bool)
    fell[ep[term]] = True
    return fell[ep] & (steps_to_end < horizon)


def weight_stats(agent, obs: torch.Tensor, act: torch.Tensor) -> dict[str, float]:
    with torch.no_grad():
        o = agent.normalize(obs)
        q = torch.min(agent.critic1_target(o, act), agent.critic2_target(o, act))
        v = agent.value(o)
        adv = q - v
        w = torch.exp(adv * agent.config.beta).clamp(max=100.0)
        mse = (agent.actor(o).mean - act).pow(2).mean()
    return {
        "q": float(q.mean()),
        "v": float(v.mean()),
        "adv_mean": float(adv.mean()),
        "adv_std": float(adv.std()),
        "adv_p99": float(torch.quantile(adv, 0.99)),
        "w_mean": float(w.mean()),
        "w_saturated": float((w >= 100.0).float().mean()),
        "ess_share": float(w.sum() ** 2 / (w.pow(2).sum() * len(w))),
        "bc_mse": float(mse),
        "_w": w,
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--task", default="hopper-expert")
    p.add_argument("--file", required=True, help="dataset file (e.g. a rebuilt hopper-expert.hdf5)")
    p.add_argument("--preset", default="mujoco")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="learner override (JSON value)")
    p.add_argument("--steps", type=int, default=30000)
    p.add_argument("--eval-every", type=int, default=5000)
    p.add_argument("--episodes", type=int, default=10)
    p.add_argument("--log-every", type=int, default=1000)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=1)
    a = p.parse_args(argv)
    torch.set_num_threads(a.threads)

    from cabi_core.agents import make_learner, resolve_config
    from cabi_core.datasets import load_dataset
    from cabi_core.envs import make_env
    from cabi_core.training.evaluation import evaluate
    from cabi_core.training.mixing import MixedSampler
    from flows.train import parse_settings

    overrides = parse_settings(a.set)
    ds = load_dataset(a.task, file=a.file)
    real = ds.transitions
    cfg = resolve_config("iql", a.preset, max_steps=a.steps, **overrides)
    agent = make_learner("iql", real.obs_dim, real.act_dim, cfg, seed=a.seed)
    agent.prepare(real, ds.episode_returns)
    sampler = MixedSampler(real, None, eta=1.0, batch_size=256, seed=a.seed + 1)
    print(f"{len(real)} transitions, reward scale {agent.reward_scale:.4g}, normalize_states={cfg.normalize_states}")

    sub = np.random.default_rng(0).choice(len(real), min(20000, len(real)), replace=False)
    sub_obs, sub_act = torch.as_tensor(real.observations[sub]), torch.as_tensor(real.actions[sub])
    fall = torch.as_tensor(near_fall_mask(real)[sub])

    evals, t0 = [], time.time()
    for step in range(1, a.steps + 1):
        batch = sampler.sample()
        agent.update(batch)
        if step % a.log_every == 0:
            s = weight_stats(agent, batch.observations, batch.actions)
            s.pop("_w")
            log_std = [round(float(x), 2) for x in agent.actor.log_std.detach()]
            print(
                f"{step:7d} {time.time() - t0:6.0f}s "
                + " ".join(f"{k}={v:.4g}" for k, v in s.items())
                + f" log_std={log_std} actor_lr={agent.actor_opt.param_groups[0]['lr']:.2e}",
                flush=True,
            )
        if step % a.eval_every == 0 or step == a.steps:
            r = evaluate(
                agent.act,
                lambda: make_env(a.task),
                episodes=a.episodes,
                seed=1000 + step,
                normalizer=ds.spec.normalized_score,
            )
            s = weight_stats(agent, sub_obs, sub_act)
            w = s.pop("_w")
            share = float(w[fall].sum() / w.sum()) if fall.any() else 0.0
            rec = {
                "step": step,
                "score": r.score,
                "mean_length": float(r.lengths.mean()),
                "near_fall_weight_share": share,
                "near_fall_data_share": float(fall.float().mean()),
                "ess_share": s["ess_share"],
                "bc_mse": s["bc_mse"],
            }
            evals.append(rec)
            print("EVAL " + " ".join(f"{k}={v:.4g}" for k, v in rec.items()), flush=True)
    print(json.dumps({"config": cfg.model_dump(mode="json"), "evals": evals}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
