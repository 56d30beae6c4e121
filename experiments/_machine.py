"""The machine a benchmark ran on (no JAX import: the long-recording benchmark's parent
process stays light)."""

import os


def cpu():
    """The processor, e.g. 'AMD EPYC, AVX2, 2 cores': speed figures are only comparable
    on the same one (XLA's CPU kernels use the widest vector unit there is)."""
    import platform

    name, flags = platform.processor() or platform.machine(), set()
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                key, _, val = line.partition(":")
                if key.strip() == "model name" and name == platform.machine():
                    name = val.strip()
                elif key.strip() in ("flags", "Features"):  # x86, ARM
                    flags = set(val.split())
                    break
    except OSError:  # not Linux: the platform's name alone
        pass
    vec = next((v for f, v in (("avx512f", "AVX-512"), ("avx2", "AVX2"), ("avx", "AVX"),
                               ("asimd", "NEON")) if f in flags), None)
    return ", ".join(x for x in (name, vec, f"{os.cpu_count()} cores") if x)
