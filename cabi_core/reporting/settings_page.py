"""Every setting of a cell beside the paper's: the resolved settings, and the generated table.

``cell_settings`` is what ``flows.single --show-settings`` prints: a resolved :class:`CellConfig`
flattened into one JSON-able dict with the learner's full config and where η and the horizons
come from. ``PAPER_SETTINGS`` lists each hyperparameter the paper (or, where its appendix is
silent, the authors' code) fixes, with its value and source; ``settings_markdown`` reads our value
of each from the code itself, so the table in ``docs/settings.md`` cannot disagree with what runs.
A row whose value differs from the paper's must say why, or the table is not written.

    python -m cabi_core.reporting.settings_page --write docs/settings.md
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from cabi_core.agents import LEARNER_NAMES, resolve_config
from cabi_core.datasets.registry import PAPER_DATASETS, TABLE7, TABLE7_SOURCE, get_spec
from cabi_core.models.dynamics import training_precision
from cabi_core.pipeline.config import CellConfig, CellRequest
from cabi_core.pipeline.layout import STAGE_VERSIONS

_APPENDIX = "paper: appendix"
_CODE = "authors' code"
CELL_OF = {
    "mujoco": ("hopper-medium", "td3_bc"),
    "bcq": ("door-human", "bcq"),
    "iql": ("hopper-medium", "iql"),
    "iql-adroit": ("door-human", "iql"),
    "adroit": ("door-human", "bcq"),
}


def cell_settings(cfg: CellConfig) -> dict[str, Any]:
    """The fully resolved settings of one cell (nothing is run, no file is read)."""
    spec = get_spec(cfg.task)
    table7 = spec.settings(cfg.base)
    learner = resolve_config(cfg.base, cfg.train.learner_preset, **cfg.train.learner_overrides)
    imagination = cfg.imagination
    if imagination is None or imagination.kept_per_step() == 0:
        eta_source = "no imagined samples: the real data alone"
    elif cfg.train.eta == table7.real_ratio:
        eta_source = table7.eta_source
    else:
        eta_source = "set by the user"
    horizons = (imagination.forward_horizon, imagination.backward_horizon) if imagination else (None, None)
    if imagination is None:
        horizon_source = "no imagination"
    elif horizons == (table7.forward_horizon, table7.backward_horizon):
        horizon_source = TABLE7_SOURCE if cfg.task in TABLE7 else "not in the paper: Table 7's most common horizon"
    else:
        horizon_source = "set by the user"
    return {
        "task": cfg.task,
        "seed": cfg.seed,
        "base": cfg.base,
        "method": cfg.method,
        "preset": cfg.preset,
        "k": imagination.keep_percent if imagination else None,
        "real_ratio": cfg.train.eta,
        "real_ratio_source": eta_source,
        "forward_horizon": horizons[0],
        "backward_horizon": horizons[1],
        "horizon_source": horizon_source,
        "dynamics": {**cfg.dynamics.model_dump(mode="json"), "precision_here": training_precision(cfg.dynamics)},
        "cvae": cfg.cvae.model_dump(mode="json"),
        "imagination": imagination.model_dump(mode="json") if imagination else None,
        "train": cfg.train.model_dump(mode="json"),
        "learner": {"preset": cfg.train.learner_preset, **learner.model_dump(mode="json")},
        "stage_versions": dict(STAGE_VERSIONS),
    }


@dataclass(frozen=True)
class PaperSetting:
    """One hyperparameter: where ours is read, the paper's value, its source, and what shows that
    ours behaves as theirs (a harness row or a test; empty where only the value was read)."""

    path: str  # dotted path into cell_settings(), e.g. "dynamics.hidden_units"
    paper: Any
    source: str
    cell: str = "mujoco"  # which representative cell (CELL_OF) ours is read from
    why: str = ""  # required where ours differs from the paper's
    checked_by: str = ""


# What backs a "same": a row of benchmarks/authors_side_by_side.py (run against the authors' code,
# table in docs/fidelity.md) or a test that computes the behaviour.
_H_DYN = "harness: dynamics"
_H_ELITES = "harness: dynamics (elites)"
_H_CVAE = "harness: cvae"
_H_IMAGINE = "harness: imagination"
_H_TD3 = "harness: td3_bc cabi_code"
_H_BCQ = "harness: bcq cabi_code"
_T = "test: tests/"
_HOLDOUT_TEST = f"{_T}test_dynamics.py::test_holdout_size_rule"
_PENALTY_TEST = f"{_H_IMAGINE}; {_T}test_imagination.py::test_reward_penalty_on_a_hand_computed_case"

PAPER_SETTINGS: tuple[PaperSetting, ...] = (
    PaperSetting("dynamics.ensemble_size", 7, _APPENDIX, checked_by=_H_DYN),
    PaperSetting("dynamics.num_elites", 5, _APPENDIX, checked_by=_H_ELITES),
    PaperSetting("dynamics.hidden_layers", 4, f"{_CODE} (cabi_config.py transition_layers)", checked_by=_H_DYN),
    PaperSetting("dynamics.hidden_units", 400, f"{_CODE} (cabi_config.py hidden_layer_size)", checked_by=_H_DYN),
    PaperSetting("dynamics.lr", 1e-3, f"{_CODE} (transition_lr)", checked_by=_H_DYN),
    PaperSetting("dynamics.weight_decay", 7.5e-5, f"{_CODE} (Adam weight_decay, every parameter)", checked_by=_H_DYN),
    PaperSetting("dynamics.loss_form", "authors", f"{_CODE} (NLL mean over members, rows and dims)", checked_by=_H_DYN),
    PaperSetting("dynamics.lr_decay", 0.99, f"{_CODE} (ExponentialLR per epoch)"),
    PaperSetting("dynamics.batch_size", 256, f"{_CODE} (transition_batch_size)"),
    PaperSetting("dynamics.epochs", 100, f"{_CODE} (forward_train_epoch; the backward loop runs on to 200)"),
    PaperSetting("dynamics.epochs", 80, f"{_CODE} (cabi_config.py: 80 for adroit tasks)", cell="adroit"),
    PaperSetting("dynamics.early_stop_patience", None, f"{_CODE} (with_cnt = False)"),
    PaperSetting("dynamics.holdout_max", 1000, _APPENDIX, checked_by=_HOLDOUT_TEST),
    PaperSetting("dynamics.holdout_fraction", 0.2, f"{_CODE} (min(20 % + 1, 1000))", checked_by=_HOLDOUT_TEST),
    PaperSetting("dynamics.max_logstd_init", 1.0, f"{_CODE} (EnsembleTransition)", checked_by=_H_DYN),
    PaperSetting("dynamics.min_logstd_init", -5.0, f"{_CODE} (EnsembleTransition)", checked_by=_H_DYN),
    PaperSetting("dynamics.logstd_bound_penalty", 0.01, f"{_CODE} (0.01 · (max − min log-std))", checked_by=_H_DYN),
    PaperSetting("dynamics.bootstrap", True, f"{_CODE} (a resample per member per epoch)"),
    PaperSetting("dynamics.normalize_inputs", False, f"{_CODE} (no input normalisation)", checked_by=_H_DYN),
    PaperSetting(
        "dynamics.precision",
        "fp32",
        f"{_CODE} (fp32 on a GPU)",
        why="speed: auto is bf16 autocast where the CPU has bf16 units and the ensemble is ≥ 256 "
        "wide (--show-settings prints dynamics.precision_here); guard: elites' hold-out MSE within 2 % of fp32 "
        "(+0.9 % on a rebuilt hopper-medium, 20 epochs)",
    ),
    PaperSetting(
        "dynamics.fused_adam",
        False,
        f"{_CODE} (torch.optim.Adam)",
        why="speed: the same Adam update as one fused kernel, equal up to float rounding (tested)",
    ),
    PaperSetting("cvae.hidden_units", 750, f"{_CODE} (VAE e1/e2/d1/d2)", checked_by=_H_CVAE),
    PaperSetting("cvae.hidden_layers", 2, f"{_CODE} (VAE)", checked_by=_H_CVAE),
    PaperSetting("cvae.latent_factor", 2, f"{_CODE} (latent_dim = 2 · action dim)", checked_by=_H_CVAE),
    PaperSetting("cvae.kl_weight", 0.5, f"{_CODE} (recon + 0.5 · KL)", checked_by=_H_CVAE),
    PaperSetting("cvae.lr", 1e-3, f"{_CODE} (Adam default lr)", checked_by=_H_CVAE),
    PaperSetting("cvae.batch_size", 256, f"{_CODE} (transition_batch_size)"),
    PaperSetting(
        "cvae.schedule",
        "authors",
        f"{_CODE} (train_vae: a fixed number of steps on all rows, no hold-out)",
        checked_by=f"{_T}test_cvae.py::test_authors_schedule_trains_fixed_steps_on_every_row",
    ),
    PaperSetting("cvae.max_steps", 200, f"{_CODE} (vae_train_epoch = 200 steps)"),
    PaperSetting("cvae.latent_clip", 0.5, f"{_CODE} (z clipped to ±0.5 when sampling)", checked_by=_H_IMAGINE),
    PaperSetting("cvae.log_std_min", -4.0, f"{_CODE} (encoder log-std clamp)", checked_by=_H_CVAE),
    PaperSetting("cvae.log_std_max", 15.0, f"{_CODE} (encoder log-std clamp)", checked_by=_H_CVAE),
    PaperSetting("k", 20.0, _APPENDIX, checked_by=_H_IMAGINE),
    PaperSetting("imagination.rollout_batch", 60_000, f"{_CODE} (data_collection_per_epoch)"),
    PaperSetting("imagination.rounds", 200, f"{_CODE} (model_epoch)"),
    PaperSetting("imagination.capacity", 2_000_000, f"{_CODE} (buffer_size, a FIFO)"),
    PaperSetting(
        "imagination.reward_penalty",
        3.0,
        f"{_CODE} (cabi_config.py rew_penalty; the appendix does not mention it)",
        checked_by=_PENALTY_TEST,
    ),
    PaperSetting(
        "imagination.uncertainty",
        "disagreement",
        f"{_CODE} (cabi_config.py uncertainty_mode)",
        checked_by=_PENALTY_TEST,
    ),
    PaperSetting("train.steps", 1_000_000, _APPENDIX),
    PaperSetting("train.batch_size", 256, f"{_CODE} (batch_size)", checked_by=_H_TD3),
    PaperSetting(
        "real_ratio",
        0.9,
        "paper: appendix Table 7; split as the authors' code, int(256 · η) real rows",
        checked_by=f"{_H_TD3}; {_T}test_mixing.py::test_split_counts",
    ),
    PaperSetting("train.eval_every", 5000, f"{_CODE} (steps_per_epoch)"),
    PaperSetting(
        "train.eval_episodes",
        100,
        f"{_CODE} (OnlineCallBackFunction number_of_runs = 100, every evaluation)",
        why="cost on a CPU: 100 episodes every 5000 steps is 2·10^7 simulator steps per MuJoCo cell "
        "(about as long as the learner's 10^6 updates); intermediate evaluations take 10, the final "
        "evaluation (the cell's score) the authors' 100",
    ),
    PaperSetting("train.final_eval_episodes", 100, f"{_CODE} (number_of_runs = 100)"),
    PaperSetting("learner.alpha", 2.5, f"TD3_BC paper; {_CODE}", checked_by=_H_TD3),
    PaperSetting("learner.policy_noise", 0.2, f"TD3_BC paper; {_CODE}", checked_by=_H_TD3),
    PaperSetting("learner.noise_clip", 0.5, f"TD3_BC paper; {_CODE}", checked_by=_H_TD3),
    PaperSetting("learner.policy_freq", 2, f"TD3_BC paper; {_CODE}", checked_by=_H_TD3),
    PaperSetting(
        "learner.actor_on_first_step",
        True,
        f"{_CODE} (td3_bc.py: the actor on steps 1, 3, 5, …; TD3_BC's own code on 2, 4, 6, …)",
        checked_by=f"{_H_TD3}; {_T}test_agents_td3_bc.py::test_authors_preset_updates_the_actor_on_odd_steps",
    ),
    PaperSetting("learner.actor_lr", 3e-4, f"TD3_BC paper; {_CODE}", checked_by=_H_TD3),
    PaperSetting("learner.critic_lr", 3e-4, f"TD3_BC paper; {_CODE}", checked_by=_H_TD3),
    PaperSetting("learner.hidden_dim", 256, f"TD3_BC paper; {_CODE} (hidden_layer_size)", checked_by=_H_TD3),
    PaperSetting(
        "learner.n_hidden",
        3,
        f"{_CODE} (Net(layer_num=2): an input block and two hidden blocks; the TD3_BC paper: 2, preset paper)",
        checked_by=_H_TD3,
    ),
    PaperSetting("learner.discount", 0.99, f"TD3_BC paper; {_CODE}", checked_by=_H_TD3),
    PaperSetting("learner.tau", 0.005, f"TD3_BC paper; {_CODE}", checked_by=_H_TD3),
    PaperSetting("learner.normalize_states", True, f"TD3_BC paper; {_CODE} (normalize = True)", checked_by=_H_TD3),
    PaperSetting("learner.state_std_ddof", 1, f"{_CODE} (torch.std, the sample std, + 0.001)", checked_by=_H_TD3),
    PaperSetting("learner.phi", 0.001, f"{_CODE} (bcq_config.py)", cell="bcq", checked_by=_H_BCQ),
    PaperSetting("learner.lmbda", 0.75, f"{_CODE} (bcq_config.py lam)", cell="bcq", checked_by=_H_BCQ),
    PaperSetting(
        "learner.vae_hidden", [750, 750], f"{_CODE} (vae_features × vae_layers)", cell="bcq", checked_by=_H_BCQ
    ),
    PaperSetting(
        "learner.actor_hidden",
        [400, 400],
        f"{_CODE} (jitter_features × jitter_layers)",
        cell="bcq",
        checked_by=_H_BCQ,
    ),
    PaperSetting(
        "learner.critic_hidden",
        [400, 400],
        f"{_CODE} (value_features × value_layers)",
        cell="bcq",
        checked_by=_H_BCQ,
    ),
    PaperSetting("learner.vae_lr", 1e-3, f"{_CODE} (vae_lr)", cell="bcq", checked_by=_H_BCQ),
    PaperSetting("learner.actor_lr", 3e-4, f"{_CODE} (jitter_lr)", cell="bcq", checked_by=_H_BCQ),
    PaperSetting("learner.critic_lr", 3e-4, f"{_CODE} (critic_lr)", cell="bcq", checked_by=_H_BCQ),
    PaperSetting("learner.kl_weight", 1.0, f"{_CODE} (kl_coef; 0.5 on pen-human)", cell="bcq", checked_by=_H_BCQ),
    PaperSetting("learner.vae_loss_reduction", "sum", f"{_CODE} (sums over dimensions)", cell="bcq", checked_by=_H_BCQ),
    PaperSetting("learner.n_target_samples", 10, f"{_CODE} (10 repeats in the target)", cell="bcq", checked_by=_H_BCQ),
    PaperSetting("learner.n_eval_candidates", 100, f"{_CODE} (100 repeats in get_action)", cell="bcq"),
    PaperSetting("learner.discount", 0.99, f"{_CODE} (gamma)", cell="bcq", checked_by=_H_BCQ),
    PaperSetting("learner.tau", 0.005, f"{_CODE} (soft_target_tau, every step)", cell="bcq", checked_by=_H_BCQ),
    PaperSetting("learner.normalize_states", False, f"{_CODE} (BCQ: mean 0, std 1)", cell="bcq", checked_by=_H_BCQ),
    PaperSetting("learner.expectile", 0.7, "IQL paper (official configs)", cell="iql"),
    PaperSetting("learner.beta", 3.0, "IQL paper, MuJoCo (temperature)", cell="iql"),
    PaperSetting("learner.beta", 0.5, "IQL paper, Adroit (temperature)", cell="iql-adroit"),
    PaperSetting("learner.actor_dropout", 0.1, "IQL paper, Adroit", cell="iql-adroit"),
    PaperSetting("learner.hidden_dim", 256, "IQL paper (official configs)", cell="iql"),
    PaperSetting("learner.reward_scaling", "return_range", "IQL paper, MuJoCo (1000 / return range)", cell="iql"),
    PaperSetting(
        "learner.normalize_states",
        False,
        "IQL paper (raw states)",
        cell="iql",
        why="measured: on raw states IQL's hopper-expert policy fell and decayed (32.8 → 1.7 → "
        "21.7 at 10k/60k/100k steps); normalised states reached 114.3 at 100k "
        "(benchmarks/iql_diagnostic.py); normalize_states=False restores the official form",
    ),
)

# What the authors' code does that no setting of ours names.
NOT_SETTINGS_NOTE = (
    "*same value* marks a row whose number was read from the authors' code and config but whose "
    "behaviour no test or harness row computes. Where the two implementations differ without a "
    "setting (explained in docs/fidelity.md): the authors' two CVAEs train on the same batch rows "
    "at each step, ours each on its own seeded rows; the authors' hold-out split, bootstrap indices "
    "and rollout draws come from torch's and numpy's global generators, ours from a seeded "
    "generator per stage; IQL is not in the authors' code, so its rows cite the IQL paper."
)


def _lookup(settings: dict[str, Any], path: str) -> Any:
    value: Any = settings
    for part in path.split("."):
        value = value[part]
    return value


def _fmt(value: Any) -> str:
    if isinstance(value, float):
        return f"{value:g}"
    if isinstance(value, (list, tuple)):
        return "×".join(str(v) for v in value)
    return "—" if value is None else str(value)


def _representative(kind: str) -> dict[str, Any]:
    task, base = CELL_OF[kind]
    return cell_settings(CellRequest(task=task, base=base).resolve())


def settings_rows() -> list[dict[str, str]]:
    """One row per paper setting, ours read from the resolved default cells."""
    cells = {kind: _representative(kind) for kind in CELL_OF}
    rows = []
    for s in PAPER_SETTINGS:
        ours = _lookup(cells[s.cell], s.path)
        same = _fmt(ours) == _fmt(s.paper)
        if not same and not s.why:
            raise ValueError(
                f"{s.path} ({s.cell}): ours {ours!r} differs from the paper's {s.paper!r} and the table gives no reason"
            )
        task, base = CELL_OF[s.cell]
        verdict = ("same" if s.checked_by else "same value") if same else f"differs — {s.why}"
        rows.append(
            {
                "setting": s.path,
                "cell": f"{task} / {base}",
                "ours": _fmt(ours),
                "paper": _fmt(s.paper),
                "source": s.source,
                "checked by": s.checked_by or "—",
                "ours vs paper": verdict,
            }
        )
    return rows


_STAGE_OF = {"k": "imagination", "real_ratio": "train"}
# which representative cells' rows describe a cell, the first kind winning where two name a setting
_LEARNER_KINDS = {"td3_bc": ("mujoco",), "bcq": ("bcq",), "iql": ("iql",)}


def _kinds(cfg: CellConfig, learner_row: bool) -> tuple[str, ...]:
    adroit = get_spec(cfg.task).domain == "adroit"
    if not learner_row:
        return ("adroit", "mujoco") if adroit else ("mujoco",)
    if cfg.base == "iql" and adroit:
        return ("iql-adroit", "iql")
    return _LEARNER_KINDS.get(cfg.base, ())


def cell_setting_rows(cfg: CellConfig) -> list[dict[str, str]]:
    """This cell's settings beside the paper's (or the authors' code's), grouped by stage: the rows
    of ``PAPER_SETTINGS`` that describe a cell of its learner and domain, ours read from the cell
    itself, so a setting the cell changes is marked beside the default's reason."""
    settings = cell_settings(cfg)
    adroit = get_spec(cfg.task).domain == "adroit"
    chosen: dict[str, PaperSetting] = {}
    for s in PAPER_SETTINGS:
        if adroit and "MuJoCo" in s.source:  # a MuJoCo-only value (IQL's temperature, reward scale)
            continue
        kinds = _kinds(cfg, s.path.startswith("learner."))
        if s.cell in kinds and (s.path not in chosen or kinds.index(s.cell) < kinds.index(chosen[s.path].cell)):
            chosen[s.path] = s
    rows = []
    for path, s in chosen.items():
        stage = _STAGE_OF.get(path, path.split(".")[0])
        if cfg.imagination is None and stage in ("dynamics", "cvae", "imagination"):
            continue  # a plain learner fits no model
        ours = _lookup(settings, path)
        paper, source = s.paper, s.source
        if path == "real_ratio":
            table7 = get_spec(cfg.task).settings(cfg.base)
            paper, source = table7.real_ratio, table7.eta_source
        if _fmt(ours) == _fmt(paper):
            verdict = "same" if s.checked_by else "same value"
        elif s.why and _fmt(ours) == _fmt(_default_of(s)):
            verdict = f"differs — {s.why}"  # the project's default, for the reason the table gives
        else:
            verdict = "differs — set for this cell"
        rows.append(
            {
                "stage": stage,
                "setting": path.split(".")[-1] if "." in path else path,
                "ours": _fmt(ours),
                "paper": _fmt(paper),
                "source": source,
                "ours vs paper": verdict,
            }
        )
    return sorted(rows, key=lambda r: ["dynamics", "cvae", "imagination", "train", "learner"].index(r["stage"]))


def _default_of(s: PaperSetting) -> Any:
    """Ours in the representative default cell the row was written for."""
    return _lookup(_representative(s.cell), s.path)


def table7_rows() -> list[dict[str, str]]:
    """η and the horizon of every (dataset, learner) pair, with where each comes from."""
    rows = []
    for name in PAPER_DATASETS:
        spec = get_spec(name)
        for base in LEARNER_NAMES:
            cfg = cell_settings(CellRequest(task=name, base=base).resolve())
            rows.append(
                {
                    "dataset": name,
                    "learner": base,
                    "H": str(cfg["forward_horizon"]),
                    "η": _fmt(cfg["real_ratio"]),
                    "η source": spec.settings(base).eta_source,
                }
            )
    return rows


def _markdown(rows: list[dict[str, str]]) -> str:
    head = list(rows[0])
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    lines += ["| " + " | ".join(r[h].replace("|", "\\|") for h in head) + " |" for r in rows]
    return "\n".join(lines)


def settings_markdown() -> str:
    """The whole of ``docs/settings.md``."""
    return "\n".join(
        [
            "# Settings beside the paper's",
            "",
            "Generated from the code by `python -m cabi_core.reporting.settings_page --write docs/settings.md`; a test fails",
            "when this file is stale. *Ours* is read from the resolved default cell named in each row",
            "(`python -m flows.single --task T --base B --show-settings` prints every setting of a cell).",
            "*Paper* is the paper's value, or the authors' code's (github.com/dmksjfl/CABI) where the",
            "appendix is silent; the base learners' rows cite their own papers.",
            "",
            _markdown(settings_rows()),
            "",
            NOT_SETTINGS_NOTE,
            "",
            "## Horizons and η per dataset and learner (appendix Table 7)",
            "",
            "Table 7 lists η for BCQ and IQL on Adroit and for TD3_BC and IQL on MuJoCo; the other pairs",
            "take the authors' code default of the learner and say so.",
            "",
            _markdown(table7_rows()),
            "",
        ]
    )


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m cabi_core.reporting.settings_page", description=__doc__.split("\n\n")[0]
    )
    p.add_argument("--write", metavar="FILE", help="write the table there (default: print it)")
    a = p.parse_args(argv)
    text = settings_markdown()
    if a.write:
        Path(a.write).write_text(text)
    else:
        sys.stdout.write(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
