"""Where the group engine computes: ``aectl worker --device cpu | cuda | cuda:N``.

Only the stacked model moves (agents/stacked/base.py): the runs' agents, environments, replay
buffers and generators stay on the host, so a checkpoint is the same wherever its run trained.
A run's numbers depend on the device: on a GPU they are reproducible on the same kind of GPU, with
the same group width and the same torch, which is why a result's provenance names the device.
"""

from __future__ import annotations

import os
import re
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    import torch

_DEVICE_NAME = re.compile(r"cpu|cuda(:\d+)?")


def check_device_name(name: str) -> None:
    """A ValueError unless ``name`` is cpu, cuda or cuda:N, whether or not this machine has it
    (``aectl slurm`` writes a script for other machines)."""
    if not _DEVICE_NAME.fullmatch(name):
        raise ValueError(f"--device must be cpu, cuda or cuda:N, got {name!r}")


def resolve_device(name: str) -> "torch.device":
    """The torch device ``name`` names, checked to be one this machine has; a ValueError that says
    why not otherwise. Choosing a GPU also makes its arithmetic reproducible (``reproducible_on``)."""
    check_device_name(name)
    import torch  # here, not at import: a worker on the host needs no torch to claim its jobs

    device = torch.device(name)
    if device.type == "cuda":
        if not torch.cuda.is_available():
            cpu_only = ", a CPU-only build" if torch.version.cuda is None else ""
            build = f"torch {torch.__version__}{cpu_only}"
            raise ValueError(f"--device {name}: this machine has no CUDA device that torch can use "
                             f"({build})")
        count = torch.cuda.device_count()
        if device.index is not None and device.index >= count:
            raise ValueError(f"--device {name}: this machine has {count} CUDA device(s), "
                             f"cuda:0 to cuda:{count - 1}")
        reproducible_on(device)
    return device


def reproducible_on(device: "torch.device") -> None:
    """Ask a GPU for the same bits from the same inputs: deterministic kernels where torch has a
    choice (cuBLAS needs a fixed workspace for that, set before its first call), and full float32
    products, never TensorFloat-32. Kernels without a deterministic form warn instead of failing."""
    import torch

    if device.type != "cuda":
        return
    os.environ.setdefault("CUBLAS_WORKSPACE_CONFIG", ":4096:8")
    torch.use_deterministic_algorithms(True, warn_only=True)
    torch.backends.cuda.matmul.allow_tf32 = False
    torch.backends.cudnn.allow_tf32 = False


def describe_device(name: str) -> str:
    """The device for a result's provenance: "cpu", or a GPU with its model and compute capability
    (a run's bits are the same only on the same kind)."""
    if not name.startswith("cuda"):
        return "cpu"
    import torch

    device = torch.device(name)
    index = device.index if device.index is not None else torch.cuda.current_device()
    major, minor = torch.cuda.get_device_capability(index)
    return f"cuda:{index} ({torch.cuda.get_device_name(index)}, compute capability {major}.{minor})"
