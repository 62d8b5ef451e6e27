"""GPU timing for your own measurements, the same the sweeps and benchmarks use: ``time_gpu(fn)``
times a callable with CUDA events after warm-up (the wall clock on the CPU, labelled as such) and
returns the median of many runs; ``StageTimer`` times the stages of a frame; ``fp32_rate``
measures a device's FMA throughput, the ceiling a kernel's arithmetic is compared with."""

from __future__ import annotations

import warp as wp

from ._device import StageTimer, resolve_device, time_gpu

__all__ = ["StageTimer", "fp32_rate", "time_gpu"]


FMA_CHAINS = 8  # independent chains per thread, so the FMA pipes never wait on a result


@wp.kernel
def fma_kernel(iterations: int, m: float, c: float, out: wp.array(dtype=float)):
    """``x <- x * m + c`` on FMA_CHAINS independent chains per thread (2 FLOP per step each)."""
    tid = wp.tid()
    x0 = float(tid) * 1.0e-9
    x1 = x0 + 0.1
    x2 = x0 + 0.2
    x3 = x0 + 0.3
    x4 = x0 + 0.4
    x5 = x0 + 0.5
    x6 = x0 + 0.6
    x7 = x0 + 0.7
    for _ in range(iterations):
        x0 = x0 * m + c
        x1 = x1 * m + c
        x2 = x2 * m + c
        x3 = x3 * m + c
        x4 = x4 * m + c
        x5 = x5 * m + c
        x6 = x6 * m + c
        x7 = x7 * m + c
    out[tid] = x0 + x1 + x2 + x3 + x4 + x5 + x6 + x7


def fp32_rate(device=None, threads: int | None = None, iterations: int | None = None, repeats: int = 10) -> dict:
    """Measured FP32 FMA throughput of ``device``: ``{"gflops", "ms", "threads", "iterations", "clock"}``.

    Each thread runs 8 independent chains of ``x * m + c`` (one FMA, 2 FLOP, on CUDA, where
    contraction is on); the median of ``repeats`` timed launches is used. Defaults: 2^21 threads
    x 2048 iterations on CUDA (about 69 GFLOP), a small load on the CPU.
    """
    dev = resolve_device(device)
    if threads is None:
        threads = (1 << 21) if dev.is_cuda else 1024
    if iterations is None:
        iterations = 2048 if dev.is_cuda else 256
    out = wp.empty(threads, dtype=float, device=dev)
    # m just below 1 and c small keep every chain finite and away from denormals.
    args = [int(iterations), 0.999, 1.0e-3]
    t = time_gpu(lambda: wp.launch(fma_kernel, dim=threads, inputs=args, outputs=[out], device=dev), dev,
                 warmup=2, repeats=repeats)
    flops = 2.0 * FMA_CHAINS * threads * iterations
    return {"gflops": flops / (t["median_ms"] * 1e-3) / 1e9, "ms": t["median_ms"], "threads": threads,
            "iterations": iterations, "clock": t["clock"], "out": out}
