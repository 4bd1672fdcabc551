"""Timing helpers shared by the benchmarks: warm up, then the median of repeated timed runs."""
import statistics
import time

import jax

# Dense bf16 tensor-core peaks by the vendors' datasheets (TFLOP/s), for MFU.
BF16_PEAK_TFLOPS = {"H100": 989.0, "H200": 989.0}


def device_name() -> str:
    d = jax.devices()[0]
    return getattr(d, "device_kind", d.platform)


def bf16_peak() -> float:
    kind = device_name()
    for name, peak in BF16_PEAK_TFLOPS.items():
        if name in kind:
            return peak * 1e12
    return float("nan")


def time_fn(fn, *args, warmup=3, repeats=20):
    """Median wall time (s) of fn(*args), synchronising on its outputs."""
    for _ in range(warmup):
        jax.block_until_ready(fn(*args))
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t0)
    return statistics.median(times), times


def print_table(title, header, rows):
    print(f"\n{title}")
    print("| " + " | ".join(header) + " |")
    print("|" + "|".join("---" for _ in header) + "|")
    for row in rows:
        print("| " + " | ".join(str(c) for c in row) + " |")
