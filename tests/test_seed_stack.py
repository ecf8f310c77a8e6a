"""Seeds trained together as one stacked computation (``cabi_core.training.loop``'s loop over a stack).

What must hold: in fp32 a stacked seed computes what the same seed's single run computes (up to
float rounding, from the same initial weights, batches and noise); each seed's checkpoint is the
single run's own format, so either layout continues it; a stacked run stopped and resumed ends
bitwise equal to an uninterrupted one, also when the kill fell between two seeds' checkpoint
writes; and bad combinations are refused before any work.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from cabi_core.agents import STACKED, make_learner
from cabi_core.agents.base import Batch
from cabi_core.agents.bcq import BCQSeeds
from cabi_core.agents.td3_bc import TD3BCSeeds
from cabi_core.training.checkpoint import load_checkpoint
from cabi_core.training.job import train_offline, train_offline_seeds
from cabi_core.training.loop import train_seeds
from cabi_core.training.mixing import MixedSampler
from tests.helpers import (
    REAL,
    SEEDS,
    SMALL,
    STACK_TRAIN,
    bandit_job,
    max_gap,
    train_one_seed,
    train_stacked,
    weights,
)

torch.set_num_threads(1)


def rounding_gap(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor]) -> float:
    """The largest difference between two learners' tensors, each against that tensor's scale
    (its largest magnitude, at least 1): how far apart fp32 rounding leaves two computations of
    the same numbers in different summation orders.

    A different order (S stacked ``baddbmm`` against one ``Linear``, and whichever kernel oneDNN
    picks on the CPU: AMX-capable Intel Xeons get other fp32 kernels than AMD EPYC) moves a
    result by a few units in the last place of its own magnitude, so the bound must scale with
    it. Most tensors here are O(1), where this is the plain difference; Adam's second moment of
    IQL's critics is ~1e3 (``return_range`` scales these rewards by 500), where one ulp is 6.1e-5
    and a fixed bound of 1e-4 asked for agreement to under 2 ulps. Measured on an Intel Xeon with
    AMX (one thread, the tests below): IQL 1.83e-4 absolute = 3 ulps of 980, 1.9e-7 scaled; TD3+BC
    6e-8; BCQ 1.1e-7, with its bf16 target 6.7e-7 (a rounding that crosses a bf16 step). So the
    bounds below (1e-5: 84 ulps of the scale, 1e-4: 840) keep a margin over rounding on either CPU
    and stay far under what a real difference between the layouts leaves: one update fewer, or
    other batches, gave 0.025-0.09 on this measure (40 updates of each learner, same settings).
    """
    assert a.keys() == b.keys()
    return max(float((a[k].float() - b[k].float()).abs().max()) / max(1.0, float(b[k].float().abs().max())) for k in a)


def test_stacked_update_matches_separate_learners():
    rng = np.random.default_rng(0)
    learners = [make_learner("td3_bc", 2, 1, SMALL, seed=s) for s in range(3)]
    for learner in learners:
        learner.prepare(REAL)
    stack = TD3BCSeeds(learners, [torch.Generator().manual_seed(10 + s) for s in range(3)])
    idx = [[rng.integers(0, len(REAL), 64) for _ in range(3)] for _ in range(25)]
    for step in idx:
        stack.update([Batch.from_transitions(REAL.take(i)) for i in step])
    for s, learner in enumerate(learners):
        torch.manual_seed(10 + s)  # the single learner draws its noise from the global RNG
        for step in idx:
            learner.update(Batch.from_transitions(REAL.take(step[s])))
        assert rounding_gap(weights(stack.member(s)), weights(learner)) < 1e-5
        assert stack.member(s).total_updates == learner.total_updates == 25
    # and the seeds really differ from each other (each its own init, batches and noise)
    assert max_gap(weights(stack.member(0)), weights(stack.member(1))) > 0.05


def test_stacked_seeds_match_single_runs_and_checkpoint_in_their_format(tmp_path):
    stack, results, paths = train_stacked(tmp_path)
    for i, seed in enumerate(SEEDS):
        alone, alone_res = train_one_seed(seed)
        assert rounding_gap(weights(stack.member(i)), weights(alone)) < 1e-4
        assert [e["step"] for e in results[i].evals] == [e["step"] for e in alone_res.evals] == [20, 40, 60]
        assert np.allclose([e["score"] for e in results[i].evals], [e["score"] for e in alone_res.evals], atol=1e-3)
        state = load_checkpoint(paths[i])
        assert state["step"] == 60 and state["learner"]["name"] == "td3_bc"
        assert state["run"]["train"]["seed"] == seed


def test_single_run_continues_a_stacked_seed(tmp_path):
    _, _, paths = train_stacked(tmp_path, stop_after=20)
    assert load_checkpoint(paths[1])["step"] == 20
    continued, res = train_one_seed(SEEDS[1], ckpt=paths[1])
    assert res.resumed_from == 20 and res.completed
    alone, _ = train_one_seed(SEEDS[1])
    assert rounding_gap(weights(continued), weights(alone)) < 1e-4


@pytest.mark.parametrize("precision", ["fp32", "bf16"])
def test_stop_and_resume_is_bitwise_identical(tmp_path, precision):
    """Also in bf16, whose fused Adam is re-armed on the seeds' checkpoints (saved with their own kernel)."""
    full, full_res, _ = train_stacked(tmp_path / "full", precision=precision)
    _part, part_res, _ = train_stacked(tmp_path / "part", stop_after=20, precision=precision)
    assert not part_res[0].completed and part_res[0].steps == 20
    resumed, res, _ = train_stacked(tmp_path / "part", precision=precision)
    assert res[0].resumed_from == 20
    for i in range(len(SEEDS)):
        assert max_gap(weights(resumed.member(i)), weights(full.member(i))) == 0.0
        assert res[i].evals == full_res[i].evals


def test_kill_between_seed_writes_resumes_from_the_common_step(tmp_path):
    """Seed 0 has step 40 written, the others still 20: all restart from 20 and end equal."""
    full, _full_res, _ = train_stacked(tmp_path / "full")
    _, _, paths = train_stacked(tmp_path / "part", stop_after=40)
    for p in paths[1:]:  # undo the later seeds' step-40 write, as a kill before them would
        p.with_name(p.name + ".prev").replace(p)
    assert load_checkpoint(paths[0])["step"] == 40 and load_checkpoint(paths[1])["step"] == 20
    resumed, res, _ = train_stacked(tmp_path / "part")
    assert res[0].resumed_from == 20
    for i in range(len(SEEDS)):
        assert max_gap(weights(resumed.member(i)), weights(full.member(i))) == 0.0


def test_bf16_is_a_different_but_sane_computation(tmp_path):
    stack, results, _ = train_stacked(tmp_path, precision="bf16")
    ref, _, _ = train_stacked(tmp_path / "fp32")
    gap = max_gap(weights(stack.member(0)), weights(ref.member(0)))
    assert 0.0 < gap < 0.5
    assert all(np.isfinite(e["score"]) for r in results for e in r.evals)


class _Unstackable:
    name = "not-a-learner"


def test_refuses_what_cannot_be_stacked(tmp_path):
    with pytest.raises(ValueError, match="must differ"):
        train_stacked(tmp_path, seeds=[1, 1])
    with pytest.raises(ValueError, match="no stacked implementation"):
        train_seeds([_Unstackable()], [None], None, [STACK_TRAIN])
    learners = [make_learner("td3_bc", 2, 1, SMALL, seed=0), make_learner("td3_bc", 2, 1, {"hidden_dim": 16}, seed=1)]
    with pytest.raises(ValueError, match="same config"):
        TD3BCSeeds(learners, [torch.Generator(), torch.Generator()])


def test_stacked_iql_matches_separate_learners_and_resumes_exactly(tmp_path):
    cfg = {"hidden_dim": 16, "max_steps": 40, "reward_scaling": "return_range"}
    tc = STACK_TRAIN.model_copy(update={"steps": 40})

    def job(seeds=SEEDS, **fields):
        return bandit_job(
            "iql", tc, seeds, **{"learner_config": cfg, "episode_returns": np.array([-3.0, -1.0]), **fields}
        )

    paths = [tmp_path / f"iql{s}.pt" for s in SEEDS]
    full, _full_res = train_offline_seeds(job())
    for i, seed in enumerate(SEEDS):
        alone, _alone_res = train_offline(job([seed]))
        assert rounding_gap(weights(full.member(i)), weights(alone)) < 1e-4
        assert alone.actor_opt.param_groups[0]["lr"] == pytest.approx(full.actor_opt.param_groups[0]["lr"])
    train_offline_seeds(job(checkpoints=paths), stop_after=20)
    resumed, res = train_offline_seeds(job(checkpoints=paths))
    assert res[0].resumed_from == 20
    for i in range(len(SEEDS)):
        assert max_gap(weights(resumed.member(i)), weights(full.member(i))) == 0.0
    with pytest.raises(ValueError, match="dropout"):
        train_offline_seeds(job([0, 1], learner_config="adroit"))


def test_stacked_task_writes_each_seed_where_its_single_run_looks(tmp_path):
    from tasks.train import train_learner_task

    request = {
        "task": "riskworld-random",
        "base": "td3_bc",
        "steps": 40,
        "eval_every": 20,
        "eval_episodes": 1,
        "out": str(tmp_path),
        "learner_overrides": {"hidden_dim": 16},
    }
    together = train_learner_task.fn(request, [0, 1], precision="fp32", progress=False)
    assert [r["seed"] for r in together] == [0, 1] and together[0]["layout"] == "stacked"
    (alone,) = train_learner_task.fn(request, [1], progress=False)
    assert alone["out"] == together[1]["out"] and alone["resumed_from"] == 40
    assert alone["final_score"] == together[1]["final_score"]


BCQ_SMALL = {"vae_hidden": (24, 24), "actor_hidden": (16, 16), "critic_hidden": (16, 16), "n_target_samples": 4}


@pytest.mark.parametrize("extra", [{}, {"bf16_target": True, "vae_loss_reduction": "sum"}])
def test_stacked_bcq_matches_separate_learners_and_resumes_exactly(tmp_path, extra):
    """BCQ draws three noises per update; with each seed's generator in place of the global RNG
    the stack computes each seed's single run (also with the single learner's bf16 target path)."""
    tc = STACK_TRAIN.model_copy(update={"steps": 40})

    def job(seeds=SEEDS, **fields):
        return bandit_job("bcq", tc, seeds, learner_config={**BCQ_SMALL, **extra}, **fields)

    full, full_res = train_offline_seeds(job())
    for i, seed in enumerate(SEEDS):
        alone, alone_res = train_offline(job([seed]))
        assert rounding_gap(weights(full.member(i)), weights(alone)) < 1e-5
        assert np.allclose([e["score"] for e in full_res[i].evals], [e["score"] for e in alone_res.evals], atol=1e-3)
        assert full.member(i).state_dict()["optimizers"].keys() == alone.state_dict()["optimizers"].keys()
    assert max_gap(weights(full.member(0)), weights(full.member(1))) > 0.05
    paths = [tmp_path / f"bcq{s}.pt" for s in SEEDS]
    train_offline_seeds(job(checkpoints=paths), stop_after=20)
    continued, res = train_offline(job([SEEDS[2]], checkpoints=[paths[2]]))  # one seed goes on alone
    assert res.resumed_from == 20 and rounding_gap(weights(continued), weights(full.member(2))) < 1e-5
    resumed, res = train_offline_seeds(job(SEEDS[:2], checkpoints=paths[:2]))
    assert res[0].resumed_from == 20
    for i in range(2):
        assert max_gap(weights(resumed.member(i)), weights(full.member(i))) == 0.0


def test_stacked_bcq_in_bf16_is_close_but_not_equal():
    learners = [make_learner("bcq", 2, 1, BCQ_SMALL, seed=s) for s in range(2)]
    twins = [make_learner("bcq", 2, 1, BCQ_SMALL, seed=s) for s in range(2)]
    for learner in learners + twins:
        learner.prepare(REAL)
    fp32 = BCQSeeds(learners, [torch.Generator().manual_seed(s) for s in range(2)])
    bf16 = BCQSeeds(twins, [torch.Generator().manual_seed(s) for s in range(2)], precision="bf16")
    rng = np.random.default_rng(1)
    for _ in range(20):
        idx = [rng.integers(0, len(REAL), 64) for _ in range(2)]
        batches = [Batch.from_transitions(REAL.take(i)) for i in idx]
        m32, m16 = fp32.update(batches), bf16.update(batches)
    gap = max_gap(weights(fp32.member(0)), weights(bf16.member(0)))
    assert 0.0 < gap < 0.1
    assert torch.allclose(m32["critic_loss"], m16["critic_loss"], rtol=0.2, atol=1e-3)


@pytest.mark.parametrize("base", ["td3_bc", "iql", "bcq"])
def test_bf16_stack_runs_fused_adam_and_gives_each_seed_its_own_kernel(base):
    """The bf16 stack's Adams run the fused kernel: the same update as the seeds' own Adam up to
    float rounding (checked against the same stack with the kernel flags put back), while each
    seed's state, and a single learner continuing it, keep the seed's own kernel."""
    preset = BCQ_SMALL if base == "bcq" else {**SMALL, "reward_scaling": "none"} if base == "iql" else SMALL

    def stack(kernel: str):
        learners = [make_learner(base, 2, 1, preset, seed=s) for s in range(2)]
        for learner in learners:
            learner.prepare(REAL)
        out = STACKED[base](learners, [torch.Generator().manual_seed(s) for s in range(2)], precision="bf16")
        adams = [v for v in vars(out).values() if isinstance(v, torch.optim.Adam)]
        assert adams and all(g["fused"] is True for opt in adams for g in opt.param_groups)
        if kernel == "seeds'":
            for opt in adams:
                for group in opt.param_groups:
                    group["fused"], group["foreach"] = None, None
        return out

    fused, plain = stack("fused"), stack("seeds'")
    rng = np.random.default_rng(1)
    for _ in range(20):
        idx = [rng.integers(0, len(REAL), 64) for _ in range(2)]
        batches = [Batch.from_transitions(REAL.take(i)) for i in idx]
        fused.update(batches), plain.update(batches)
    assert 0.0 <= rounding_gap(weights(fused.member(0)), weights(plain.member(0))) < 1e-3
    seed_state = fused.member_state(0)
    single = make_learner(base, 2, 1, preset, seed=0)
    adams = {name: opt for name, opt in seed_state["optimizers"].items() if "param_groups" in opt}
    own = {name: [g.get("fused") for g in getattr(single, name).param_groups] for name in adams}
    assert {name: [g.get("fused") for g in opt["param_groups"]] for name, opt in adams.items()} == own
    continued = fused.member(0)
    assert all(g.get("fused") in (None, False) for name in own for g in getattr(continued, name).param_groups)
    fp32 = STACKED[base](
        [make_learner(base, 2, 1, preset, seed=s) for s in range(2)], [torch.Generator() for _ in range(2)]
    )
    assert not any(
        g.get("fused") for v in vars(fp32).values() if isinstance(v, torch.optim.Adam) for g in v.param_groups
    )


def test_auto_layout_stacks_bcq_only_where_that_is_faster(tmp_path, prefect_harness):
    """flows.train's auto layout: BCQ's fp32 stack is slower than its seeds alone, so it trains
    them one by one; asked for explicitly, the stack runs (and lands where single runs look)."""
    from flows.train import train_flow

    common = {
        "task": "riskworld-random",
        "base": "bcq",
        "seed": [0, 1],
        "steps": 20,
        "eval_every": 10,
        "eval_episodes": 1,
        "last_evals": 1,
        "learner_overrides": BCQ_SMALL,
        "progress": False,
    }
    alone = train_flow(**common, out=str(tmp_path / "auto"), precision="fp32")
    assert [r.get("layout") for r in alone] == [None, None]
    together = train_flow(**common, out=str(tmp_path / "stacked"), layout="stacked", precision="fp32")
    assert [r.get("layout") for r in together] == ["stacked", "stacked"]
    assert [r["final_score"] for r in together] == pytest.approx([r["final_score"] for r in alone], abs=1e-3)


@pytest.mark.parametrize("base", ["td3_bc", "iql", "bcq"])
def test_a_one_seed_stack_computes_the_single_learner(base):
    """Both forms share their loss functions; a stack of one seed follows the single learner (fp32)."""
    small = {"bcq": BCQ_SMALL, "td3_bc": {"hidden_dim": 16}, "iql": {"hidden_dim": 16}}[base]
    single = make_learner(base, REAL.obs_dim, REAL.act_dim, small, seed=1)
    single.prepare(REAL, np.asarray([1.0, 2.0]))
    twin = make_learner(base, REAL.obs_dim, REAL.act_dim, small, seed=1)
    twin.prepare(REAL, np.asarray([1.0, 2.0]))
    sampler = MixedSampler(REAL, None, eta=1.0, batch_size=16, seed=0)
    batches = [sampler.sample() for _ in range(6)]
    torch.manual_seed(5)
    for b in batches:
        single.update(b)
    stack = STACKED[base]([twin], [torch.Generator().manual_seed(5)])
    for b in batches:
        stack.update([b])
    got, want = stack.member_state(0)["modules"], single.state_dict()["modules"]
    for net in want:
        for name in want[net]:
            torch.testing.assert_close(got[net][name], want[net][name], rtol=1e-5, atol=1e-6)


def test_a_generated_dataset_gives_each_stacked_seed_its_own_draw():
    """Each seed of a learner-alone stack trains on its own draw of a generated dataset, episode
    returns included (IQL's return-range reward scale reads them), as that seed does alone."""
    from cabi_core.pipeline.train_stage import RequestRun, TrainRequest
    from cabi_core.training.job import build_run

    request = TrainRequest(
        task="riskworld-random",
        base="iql",
        steps=40,
        learner_overrides={"reward_scaling": "return_range", "hidden_dim": 16},
    )
    together = RequestRun(request, [0, 1]).job(progress=False)
    alone = RequestRun(request, [1]).job(progress=False)
    stacked_seed, own = together.seeds[1], alone.seeds[0]
    assert np.array_equal(stacked_seed.real.observations, own.real.observations)
    assert np.array_equal(stacked_seed.episode_returns, own.episode_returns)
    assert not np.array_equal(together.seeds[0].episode_returns, stacked_seed.episode_returns)
    scales = [build_run(together, seed)[0].reward_scale for seed in together.seeds]
    assert scales[1] == build_run(alone, own)[0].reward_scale != scales[0]
