"""CPU detection and the precision rule: bf16 only where the CPU has bf16 units and, under
``auto``, only once the stage's accuracy guard has passed; forcing bf16 without units is refused."""

from __future__ import annotations

from pathlib import Path

import pytest

from cabi_core.hardware import Hardware, choose_precision, detect

WITH = Hardware("test cpu", 2, 1, avx512_bf16=True, amx_bf16=False, torch_capability="AVX512")
WITHOUT = Hardware("old cpu", 2, 1, avx512_bf16=False, amx_bf16=False, torch_capability="AVX2")


def test_detect_reads_this_machine():
    hw = detect()
    assert hw.cores >= 1 and hw.torch_threads >= 1 and hw.cpu
    flags = Path("/proc/cpuinfo").read_text()
    assert hw.amx_bf16 == ("amx_bf16" in flags) and hw.avx512_bf16 == ("avx512_bf16" in flags)
    d = hw.to_dict()
    assert d["bf16"] == hw.bf16 and f"{hw.cores} cores" in hw.summary()


@pytest.mark.parametrize(
    "setting, guard, hw, expected",
    [
        ("fp32", True, WITH, "fp32"),
        ("auto", False, WITH, "fp32"),
        ("auto", True, WITH, "bf16"),
        ("auto", True, WITHOUT, "fp32"),
        ("bf16", False, WITH, "bf16"),
    ],
)
def test_precision_rule(setting, guard, hw, expected):
    assert choose_precision(setting, guard_passed=guard, hardware=hw) == expected


def test_forcing_bf16_without_units_is_refused():
    with pytest.raises(ValueError, match="no bf16 units"):
        choose_precision("bf16", guard_passed=True, hardware=WITHOUT)
    with pytest.raises(ValueError, match="fp32, bf16 or auto"):
        choose_precision("fp16", guard_passed=True, hardware=WITH)  # type: ignore[arg-type]


def test_dynamics_auto_precision_follows_width_and_cpu():
    from cabi_core.models.dynamics import BF16_MIN_WIDTH, DynamicsConfig, training_precision

    paper, narrow = DynamicsConfig(), DynamicsConfig(hidden_units=64)
    assert paper.precision == "auto" and paper.hidden_units >= BF16_MIN_WIDTH
    assert training_precision(paper) == ("bf16" if detect().bf16 else "fp32")
    assert training_precision(narrow) == "fp32"
    assert training_precision(paper.model_copy(update={"precision": "fp32"})) == "fp32"


def test_fit_report_records_the_precision_used():
    import numpy as np

    from cabi_core.models.dynamics import DynamicsConfig, fit_dynamics
    from cabi_core.transitions import Transitions

    rng = np.random.default_rng(0)
    obs = rng.standard_normal((300, 3)).astype(np.float32)
    data = Transitions(obs, rng.uniform(-1, 1, (300, 1)), rng.standard_normal(300), obs * 0.9, np.zeros(300))
    cfg = DynamicsConfig(ensemble_size=2, num_elites=1, hidden_layers=1, hidden_units=16, epochs=1)
    assert fit_dynamics(data, "forward", cfg)[1].precision == "fp32"
    if detect().bf16:
        forced = cfg.model_copy(update={"precision": "bf16"})
        assert fit_dynamics(data, "forward", forced)[1].precision == "bf16"
