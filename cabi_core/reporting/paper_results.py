"""The paper's reported numbers (appendix of Lyu, Li & Lu, NeurIPS 2022), to put beside ours.

They were measured on the real D4RL "-v0" datasets with 1M updates and 5 seeds (mean ± std; the
paper gives no std for its BCQ column). A rebuilt dataset is not the paper's data, so beside a
rebuilt set only the method's effect (CABI+X − X) compares, not the absolute scores.

- ``SCORES``: Tables 11–14, per (dataset, base learner): the base learner alone and CABI+X.
- ``K_SWEEP``: Table 6, CABI+TD3_BC for k = 0 (TD3_BC), 10, 20, 50, 100 (BOMI+TD3_BC).
- ``PREDICTION_ERROR``: Table 8, ε = E‖s' − ŝ'‖² + (r − r̂)² against the dataset, each model
  alone ("model") and on the samples the double check admits ("admitted").
- ``DISAGREEMENT``: Table 9, per (dataset, method): ε_i of direction f/b at rollout step i.
"""

from __future__ import annotations

from typing import NamedTuple


class PaperScore(NamedTuple):
    base: float  # the base learner alone
    base_std: float | None
    cabi: float  # CABI + the base learner
    cabi_std: float | None
    table: int


SCORES: dict[tuple[str, str], PaperScore] = {
    ("halfcheetah-random", "td3_bc"): PaperScore(10.2, 1.3, 15.1, 0.4, 14),
    ("hopper-random", "td3_bc"): PaperScore(11.0, 0.1, 11.9, 0.1, 14),
    ("walker2d-random", "td3_bc"): PaperScore(1.4, 0.6, 6.4, 1.5, 14),
    ("halfcheetah-medium-replay", "td3_bc"): PaperScore(43.3, 0.5, 44.4, 0.2, 14),
    ("hopper-medium-replay", "td3_bc"): PaperScore(31.4, 3.0, 31.3, 0.7, 14),
    ("walker2d-medium-replay", "td3_bc"): PaperScore(25.2, 5.1, 29.4, 1.3, 14),
    ("halfcheetah-medium", "td3_bc"): PaperScore(42.8, 0.3, 45.1, 0.1, 14),
    ("hopper-medium", "td3_bc"): PaperScore(99.5, 1.0, 100.4, 0.3, 14),
    ("walker2d-medium", "td3_bc"): PaperScore(79.7, 1.8, 82.0, 0.4, 14),
    ("halfcheetah-medium-expert", "td3_bc"): PaperScore(97.9, 4.4, 105.0, 0.2, 14),
    ("hopper-medium-expert", "td3_bc"): PaperScore(112.2, 0.2, 112.7, 0.0, 14),
    ("walker2d-medium-expert", "td3_bc"): PaperScore(101.1, 9.3, 108.4, 1.3, 14),
    ("halfcheetah-expert", "td3_bc"): PaperScore(105.7, 1.9, 107.6, 0.9, 14),
    ("hopper-expert", "td3_bc"): PaperScore(112.2, 0.2, 112.4, 0.1, 14),
    ("walker2d-expert", "td3_bc"): PaperScore(105.7, 2.7, 108.6, 1.5, 14),
    ("pen-cloned", "bcq"): PaperScore(44.0, None, 54.7, 2.0, 13),
    ("pen-human", "bcq"): PaperScore(68.9, None, 75.1, 1.5, 13),
    ("pen-expert", "bcq"): PaperScore(114.9, None, 127.6, 2.0, 13),
    ("door-cloned", "bcq"): PaperScore(0.0, None, 0.5, 0.2, 13),
    ("door-human", "bcq"): PaperScore(-0.0, None, 1.7, 0.1, 13),
    ("door-expert", "bcq"): PaperScore(99.0, None, 105.3, 0.5, 13),
    ("relocate-cloned", "bcq"): PaperScore(-0.3, None, -0.2, 0.0, 13),
    ("relocate-human", "bcq"): PaperScore(0.5, None, 0.1, 0.1, 13),
    ("relocate-expert", "bcq"): PaperScore(41.6, None, 105.9, 1.0, 13),
    ("hammer-cloned", "bcq"): PaperScore(0.4, None, 4.3, 1.6, 13),
    ("hammer-human", "bcq"): PaperScore(0.5, None, 3.1, 2.2, 13),
    ("hammer-expert", "bcq"): PaperScore(107.2, None, 128.9, 0.9, 13),
    ("halfcheetah-random", "iql"): PaperScore(16.2, 0.2, 18.4, 0.9, 12),
    ("hopper-random", "iql"): PaperScore(9.3, 1.8, 11.4, 0.1, 12),
    ("walker2d-random", "iql"): PaperScore(6.2, 2.2, 8.0, 0.5, 12),
    ("halfcheetah-medium-replay", "iql"): PaperScore(40.5, 0.4, 42.2, 0.2, 12),
    ("hopper-medium-replay", "iql"): PaperScore(33.4, 1.1, 36.8, 0.4, 12),
    ("walker2d-medium-replay", "iql"): PaperScore(15.8, 1.7, 17.2, 0.8, 12),
    ("halfcheetah-medium", "iql"): PaperScore(41.2, 0.1, 41.6, 0.1, 12),
    ("hopper-medium", "iql"): PaperScore(30.7, 0.0, 40.0, 12.9, 12),
    ("walker2d-medium", "iql"): PaperScore(50.8, 7.7, 55.1, 2.3, 12),
    ("halfcheetah-medium-expert", "iql"): PaperScore(89.0, 0.7, 96.7, 1.3, 12),
    ("hopper-medium-expert", "iql"): PaperScore(111.5, 1.0, 112.8, 0.2, 12),
    ("walker2d-medium-expert", "iql"): PaperScore(99.7, 2.9, 104.8, 1.0, 12),
    ("halfcheetah-expert", "iql"): PaperScore(100.8, 3.7, 104.7, 0.9, 12),
    ("hopper-expert", "iql"): PaperScore(112.0, 0.0, 112.8, 0.2, 12),
    ("walker2d-expert", "iql"): PaperScore(103.6, 2.0, 106.8, 3.7, 12),
    ("pen-cloned", "iql"): PaperScore(35.2, 7.3, 42.2, 6.1, 11),
    ("pen-human", "iql"): PaperScore(68.7, 8.6, 72.0, 9.1, 11),
    ("pen-expert", "iql"): PaperScore(118.4, 6.9, 129.1, 0.6, 11),
    ("door-cloned", "iql"): PaperScore(0.7, 0.5, 0.8, 0.4, 11),
    ("door-human", "iql"): PaperScore(3.3, 1.3, 11.5, 3.6, 11),
    ("door-expert", "iql"): PaperScore(105.2, 0.3, 105.7, 0.2, 11),
    ("relocate-cloned", "iql"): PaperScore(-0.2, 0.0, -0.1, 0.0, 11),
    ("relocate-human", "iql"): PaperScore(0.0, 0.0, 0.4, 0.3, 11),
    ("relocate-expert", "iql"): PaperScore(105.6, 0.5, 107.4, 0.2, 11),
    ("hammer-cloned", "iql"): PaperScore(1.6, 1.0, 2.4, 0.2, 11),
    ("hammer-human", "iql"): PaperScore(2.3, 0.6, 4.8, 1.8, 11),
    ("hammer-expert", "iql"): PaperScore(121.7, 1.3, 127.9, 1.2, 11),
}

K_SWEEP: dict[str, dict[float, float]] = {
    "halfcheetah-random": {0.0: 10.2, 10.0: 14.8, 20.0: 15.1, 50.0: 14.0, 100.0: 11.4},
    "hopper-random": {0.0: 11.0, 10.0: 10.3, 20.0: 11.9, 50.0: 10.6, 100.0: 9.3},
    "walker2d-random": {0.0: 1.4, 10.0: 4.9, 20.0: 6.4, 50.0: 5.8, 100.0: 4.3},
    "halfcheetah-medium": {0.0: 42.8, 10.0: 44.6, 20.0: 45.1, 50.0: 44.4, 100.0: 44.3},
    "hopper-medium": {0.0: 99.5, 10.0: 99.7, 20.0: 100.4, 50.0: 32.3, 100.0: 3.1},
    "walker2d-medium": {0.0: 79.7, 10.0: 78.7, 20.0: 82.0, 50.0: 79.8, 100.0: 78.6},
}

PREDICTION_ERROR: dict[str, dict[str, float]] = {
    "pen-cloned": {"fwd_model": 837.5, "bwd_model": 777.4, "fwd_admitted": 751.5, "bwd_admitted": 603.0},
    "pen-human": {"fwd_model": 195.0, "bwd_model": 177.8, "fwd_admitted": 107.5, "bwd_admitted": 97.8},
    "pen-expert": {"fwd_model": 169.01, "bwd_model": 179.8, "fwd_admitted": 143.58, "bwd_admitted": 149.8},
    "door-cloned": {"fwd_model": 24.7, "bwd_model": 27.7, "fwd_admitted": 0.05, "bwd_admitted": 0.01},
    "door-human": {"fwd_model": 18.2, "bwd_model": 20.2, "fwd_admitted": 4.4, "bwd_admitted": 6.0},
    "door-expert": {"fwd_model": 4.3, "bwd_model": 10.5, "fwd_admitted": 1.8, "bwd_admitted": 6.3},
    "relocate-cloned": {"fwd_model": 351.9, "bwd_model": 1271.4, "fwd_admitted": 0.0, "bwd_admitted": 0.9},
    "relocate-human": {"fwd_model": 229.5, "bwd_model": 267.4, "fwd_admitted": 178.6, "bwd_admitted": 205.1},
    "relocate-expert": {"fwd_model": 201.5, "bwd_model": 48.3, "fwd_admitted": 167.5, "bwd_admitted": 37.9},
    "hammer-cloned": {"fwd_model": 1330.8, "bwd_model": 1984.3, "fwd_admitted": 72.3, "bwd_admitted": 1602.2},
    "hammer-human": {"fwd_model": 577.9, "bwd_model": 596.4, "fwd_admitted": 480.9, "bwd_admitted": 477.8},
    "hammer-expert": {"fwd_model": 601.1, "bwd_model": 561.4, "fwd_admitted": 557.2, "bwd_admitted": 503.4},
}

DISAGREEMENT: dict[tuple[str, str], dict[str, float]] = {
    ("pen-human", "cabi"): {"b1": 0.23, "b2": 19.93, "b3": 19.25, "f1": 0.23, "f2": 20.63, "f3": 21.24},
    ("pen-human", "bomi"): {"b1": 1857.14, "b2": 1693.7, "b3": 1686.21, "f1": 1829.21, "f2": 1608.66, "f3": 1608.94},
    ("door-human", "cabi"): {"b1": 0.53, "b2": 0.4, "b3": 0.38, "f1": 0.53, "f2": 0.21, "f3": 0.21},
    ("door-human", "bomi"): {"b1": 36.19, "b2": 29.38, "b3": 30.07, "f1": 36.03, "f2": 28.06, "f3": 29.04},
    ("relocate-human", "cabi"): {"b1": 0.0, "b2": 4.68, "b3": 4.72, "f1": 0.0, "f2": 5.32, "f3": 5.45},
    ("relocate-human", "bomi"): {"b1": 265.34, "b2": 193.56, "b3": 195.08, "f1": 268.37, "f2": 237.03, "f3": 236.64},
    ("hammer-human", "cabi"): {"b1": 0.69, "b2": 5.63, "b3": 5.43, "f1": 0.67, "f2": 5.56, "f3": 5.53},
    ("hammer-human", "bomi"): {"b1": 402.67, "b2": 260.93, "b3": 258.86, "f1": 401.58, "f2": 261.43, "f3": 259.86},
    ("pen-cloned", "cabi"): {"b1": 136.89, "b2": 359.91, "b3": 331.18, "f1": 159.58, "f2": 373.1, "f3": 359.56},
    ("pen-cloned", "bomi"): {
        "b1": 11624.98,
        "b2": 22350.11,
        "b3": 21939.83,
        "f1": 12048.06,
        "f2": 22506.36,
        "f3": 22440.26,
    },
    ("door-cloned", "cabi"): {"b1": 0.0, "b2": 0.0, "b3": 0.0, "f1": 0.0, "f2": 0.0, "f3": 0.0},
    ("door-cloned", "bomi"): {"b1": 30.68, "b2": 61.03, "b3": 62.96, "f1": 46.35, "f2": 63.75, "f3": 62.89},
    ("relocate-cloned", "cabi"): {"b1": 0.0, "b2": 0.0, "b3": 0.0, "f1": 0.0, "f2": 0.0, "f3": 0.0},
    ("relocate-cloned", "bomi"): {"b1": 269.66, "b2": 909.64, "b3": 889.79, "f1": 745.77, "f2": 938.51, "f3": 929.95},
    ("hammer-cloned", "cabi"): {"b1": 0.0, "b2": 0.02, "b3": 0.03, "f1": 0.0, "f2": 0.01, "f3": 0.01},
    ("hammer-cloned", "bomi"): {"b1": 1021.85, "b2": 4443.9, "b3": 4447.14, "f1": 3791.1, "f2": 4509.45, "f3": 4395.46},
    ("pen-expert", "cabi"): {"b1": 0.41, "b2": 56.12, "b3": 52.69, "f1": 0.42, "f2": 21.92, "f3": 26.05},
    ("pen-expert", "bomi"): {"b1": 1953.54, "b2": 9569.12, "b3": 9399.45, "f1": 1965.76, "f2": 9642.54, "f3": 9691.13},
    ("door-expert", "cabi"): {"b1": 1.01, "b2": 0.79, "b3": 0.69, "f1": 0.95, "f2": 0.94, "f3": 1.04},
    ("door-expert", "bomi"): {"b1": 258.51, "b2": 276.6, "b3": 276.12, "f1": 257.49, "f2": 261.84, "f3": 263.52},
    ("relocate-expert", "cabi"): {"b1": 0.06, "b2": 0.06, "b3": 0.05, "f1": 0.05, "f2": 1.47, "f3": 2.18},
    ("relocate-expert", "bomi"): {"b1": 652.63, "b2": 631.83, "b3": 631.74, "f1": 649.59, "f2": 770.99, "f3": 784.79},
    ("hammer-expert", "cabi"): {"b1": 1.02, "b2": 11.24, "b3": 10.7, "f1": 1.03, "f2": 58.07, "f3": 60.78},
    ("hammer-expert", "bomi"): {
        "b1": 6198.06,
        "b2": 92882.87,
        "b3": 92102.51,
        "f1": 6135.13,
        "f2": 82422.41,
        "f3": 82633.47,
    },
}
