"""What this CPU can do, and which numeric path a run takes on it.

Precision settings are ``"fp32"``, ``"bf16"`` or ``"auto"``. ``auto`` takes bf16 only where the
CPU has bf16 matrix units *and* the stage's accuracy guard has passed for that path (the caller
says so with ``guard_passed``); everything else stays fp32, so a faster path that changes results
is never on by default before its guard. Forcing ``"bf16"`` on a CPU without bf16 instructions
is refused: torch would emulate it, slower than fp32.

Measured on these machines (torch 2.13 CPU, one thread, S = 5 stacked 256 x 256 x 256 matmuls):
AMD EPYC with AVX-512 BF16 and no AMX: fp32 ~95 GFLOP/s, bf16 ~200 GFLOP/s (2x); an Intel CPU
with AMX-BF16 measured 700–1000 GFLOP/s in bf16 on 256–1024-wide matrices. The gain from
bf16 therefore depends on the machine; :func:`detect` is recorded in each artefact's provenance.
"""

from __future__ import annotations

import os
import platform
from dataclasses import asdict, dataclass
from functools import lru_cache
from typing import Literal

import torch

Precision = Literal["fp32", "bf16"]
PrecisionSetting = Literal["fp32", "bf16", "auto"]


@dataclass(frozen=True)
class Hardware:
    cpu: str
    cores: int  # CPUs this process may run on
    torch_threads: int
    avx512_bf16: bool
    amx_bf16: bool
    torch_capability: str

    @property
    def bf16(self) -> bool:
        """bf16 matmuls in hardware (AVX-512 BF16 dot products or AMX tiles)."""
        return self.avx512_bf16 or self.amx_bf16

    def summary(self) -> str:
        units = "AMX-BF16" if self.amx_bf16 else "AVX512-BF16" if self.avx512_bf16 else "no bf16 units"
        return (
            f"{self.cpu}, {self.cores} cores, torch threads {self.torch_threads}, {units}, "
            f"torch CPU capability {self.torch_capability}"
        )

    def to_dict(self) -> dict:
        return {**asdict(self), "bf16": self.bf16}


def _cpu_flags_and_model() -> tuple[set[str], str]:
    flags: set[str] = set()
    model = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                key, _, value = line.partition(":")
                key = key.strip()
                if key == "flags" and not flags:
                    flags = set(value.split())
                elif key == "model name":
                    model = value.strip()
    except OSError:
        pass
    return flags, model


@lru_cache(maxsize=1)
def _static() -> tuple[str, bool, bool, str]:
    flags, model = _cpu_flags_and_model()
    capability = torch.backends.cpu.get_cpu_capability()
    return model, "avx512_bf16" in flags, "amx_bf16" in flags, capability


def usable_cores() -> int:
    """The cores this process may run on (its affinity mask, which a container or ``taskset``
    narrows below the machine's count)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


def detect() -> Hardware:
    model, avx512_bf16, amx, capability = _static()
    return Hardware(model, usable_cores(), torch.get_num_threads(), avx512_bf16, amx, capability)


def choose_precision(
    setting: PrecisionSetting,
    *,
    guard_passed: bool,
    hardware: Hardware | None = None,
    device: torch.device | None = None,
) -> Precision:
    """The precision a stage runs in, from its setting; see the module docstring for the rule.
    On a CUDA ``device`` the same rule holds with the GPU's bf16 support in place of the CPU's."""
    if device is not None and device.type == "cuda":
        return _cuda_precision(setting, guard_passed, device)
    hw = hardware or detect()
    if setting == "fp32":
        return "fp32"
    if setting == "bf16":
        if not hw.bf16:
            raise ValueError(
                f"precision bf16 was asked for, but this CPU has no bf16 units ({hw.summary()}); use fp32 or auto"
            )
        return "bf16"
    if setting == "auto":
        return "bf16" if hw.bf16 and guard_passed else "fp32"
    raise ValueError(f"precision must be fp32, bf16 or auto, not {setting!r}")


def _cuda_precision(setting: PrecisionSetting, guard_passed: bool, device: torch.device) -> Precision:
    if setting not in ("fp32", "bf16", "auto"):
        raise ValueError(f"precision must be fp32, bf16 or auto, not {setting!r}")
    with torch.cuda.device(device):
        supported = torch.cuda.is_bf16_supported()
    if setting == "bf16" and not supported:
        raise ValueError(f"precision bf16 was asked for, but {torch.cuda.get_device_name(device)} has no bf16")
    if setting == "fp32" or not supported:
        return "fp32"
    return "bf16" if setting == "bf16" or guard_passed else "fp32"


# ---- the device a run computes on ---------------------------------------------------------------

# ``auto``, ``cpu``, ``cuda`` or ``cuda:N``: what a cell, the grid and the benchmarks accept.
DEVICE_PATTERN = r"^(auto|cpu|cuda(:[0-9]+)?)$"


class DeviceUnavailable(ValueError):
    """A device was asked for that this machine does not have (one line for the user)."""


def resolve_device(setting: str | torch.device = "auto") -> torch.device:
    """The concrete device of a setting: ``auto`` is the first CUDA GPU when torch sees one, else
    the CPU. Asking for CUDA where torch has none (the CPU build, or no GPU) is refused here,
    before any stage starts, rather than failing inside the first stage that allocates."""
    text = str(setting).strip().lower()
    if text == "auto":
        return torch.device("cuda", 0) if torch.cuda.is_available() else torch.device("cpu")
    try:
        device = torch.device(text)
    except RuntimeError:
        raise DeviceUnavailable(f"device must be auto, cpu, cuda or cuda:N, not {setting!r}") from None
    if device.type == "cpu":
        return torch.device("cpu")
    if device.type != "cuda":
        raise DeviceUnavailable(f"device must be auto, cpu, cuda or cuda:N, not {setting!r}")
    if not torch.cuda.is_available():
        build = "a CPU-only build" if torch.version.cuda is None else f"built for CUDA {torch.version.cuda}"
        raise DeviceUnavailable(f"device {text} was asked for, but torch {torch.__version__} ({build}) sees no GPU")
    index = 0 if device.index is None else device.index
    if index >= torch.cuda.device_count():
        raise DeviceUnavailable(f"device {text} was asked for, but torch sees {torch.cuda.device_count()} GPU(s)")
    return torch.device("cuda", index)


def device_info(device: torch.device) -> dict[str, str]:
    """What an artefact's provenance says about where it was computed (the GPU's name on CUDA)."""
    if device.type != "cuda":
        return {"device": "cpu"}
    return {"device": str(device), "gpu": torch.cuda.get_device_name(device), "cuda": str(torch.version.cuda)}


def autocast(device: torch.device, enabled: bool = True) -> torch.autocast:
    """bf16 autocast on ``device`` (CPU or CUDA): the one way every stage lowers its precision."""
    return torch.autocast(device.type, dtype=torch.bfloat16, enabled=enabled)


def host_randn(like: torch.Tensor) -> torch.Tensor:
    """Standard normal noise shaped as ``like``, drawn from the CPU's generator and moved to its
    device: a seed then makes the same draws on every device, and the checkpoint's RNG state (the
    CPU's) is all a resumed run needs. On the CPU it is ``torch.randn_like`` draw for draw."""
    return torch.randn(like.shape, dtype=like.dtype).to(like.device)
