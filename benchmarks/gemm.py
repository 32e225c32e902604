"""How fast this machine multiplies fp32 matrices at the study's shapes: the compute floor.

    python benchmarks/gemm.py              # one process, one torch thread
    python benchmarks/gemm.py --procs 2    # the same in two processes at once (both cores busy)

docs/performance.md divides the matrix-product FLOPs of an update (or of a whole sweep) by these
rates to say how far a run is above what the arithmetic alone costs. Each shape is timed in 5
blocks after a warm-up; the median block's rate is printed, with the load average, which says
whether other work shared the machine. Rates differ between machines of one kind and between
days: compare a run's time with the floor measured on the same machine, near the same time.
"""

from __future__ import annotations

import _standalone  # noqa: F401  (first: takes this folder off sys.path)

import argparse
import json
import os
import statistics
import subprocess
import sys
import time

import torch

# (name, operands, FLOPs): a 200-unit layer at the batch of 32, at the 960 rows of a ranking of 30
# sampled actions per state, both for a group of 8 members, and one large square product.
SHAPES = [
    ("[960, 200] x [200, 200]", lambda: (torch.randn(960, 200), torch.randn(200, 200)), 2 * 960 * 200 * 200),
    ("[8, 32, 200] x [8, 200, 200] (baddbmm)",
     lambda: (torch.randn(8, 32, 200), torch.randn(8, 200, 200)), 2 * 8 * 32 * 200 * 200),
    ("[8, 960, 200] x [8, 200, 200] (baddbmm)",
     lambda: (torch.randn(8, 960, 200), torch.randn(8, 200, 200)), 2 * 8 * 960 * 200 * 200),
    ("[1024, 1024] x [1024, 1024]",
     lambda: (torch.randn(1024, 1024), torch.randn(1024, 1024)), 2 * 1024 ** 3),
]


def rate(operands, flops: int) -> float:
    """GFLOP/s of the product of ``operands``, the median of 5 blocks of about 0.2 s."""
    a, b = operands
    if a.dim() == 3:
        bias = torch.randn(a.shape[0], 1, b.shape[-1])
        product = lambda: torch.baddbmm(bias, a, b)  # noqa: E731
    else:
        product = lambda: a @ b  # noqa: E731
    product()
    started = time.perf_counter()
    product()
    repeats = max(1, int(0.2 / max(time.perf_counter() - started, 1e-6)))
    blocks = []
    for _ in range(5):
        started = time.perf_counter()
        for _ in range(repeats):
            product()
        blocks.append((time.perf_counter() - started) / repeats)
    return flops / statistics.median(blocks) / 1e9


def measure() -> list[float]:
    torch.set_num_threads(1)
    torch.manual_seed(0)
    return [rate(make(), flops) for _, make, flops in SHAPES]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--procs", type=int, default=1, help="processes measuring at once")
    parser.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:   # one of --procs processes: its rates as JSON
        print(json.dumps(measure()))
        return
    print(f"load average before: {' '.join(f'{x:.1f}' for x in os.getloadavg())}")
    if args.procs == 1:
        rates = [measure()]
    else:   # fresh interpreters started together, as a worker's processes are
        children = [subprocess.Popen([sys.executable, __file__, "--child"], stdout=subprocess.PIPE, text=True)
                    for _ in range(args.procs)]
        rates = [json.loads(child.communicate()[0]) for child in children]
    for k, (name, _, _) in enumerate(SHAPES):
        each = ", ".join(f"{r[k]:.1f}" for r in rates)
        print(f"{name:<42} {each} GFLOP/s" + (" (each process)" if args.procs > 1 else ""))
    print(f"load average after: {' '.join(f'{x:.1f}' for x in os.getloadavg())}; {torch.__version__}, "
          f"{torch.backends.cpu.get_cpu_capability()}")


if __name__ == "__main__":
    main()
