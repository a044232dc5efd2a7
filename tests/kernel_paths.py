"""Rerun the float-sensitive tests under other kernel paths of this CPU.

torch and NumPy pick their vectorized float kernels at run time from the CPU (AVX-512, AVX2,
SSE); a result that depends on which one ran would pass here and fail on the next user's
machine. ``make test`` runs this after the suite: every test marked ``float_kernels`` runs
again with torch's scalar kernels (``ATEN_CPU_CAPABILITY=default``) and NumPy's SIMD kernels
turned off (``NPY_DISABLE_CPU_FEATURES``), and, on a CPU with AVX-512, once more on AVX2.

    python -m tests.kernel_paths [pytest args]
"""

from __future__ import annotations

import os
import subprocess
import sys


def numpy_dispatched() -> list[str]:
    """NumPy's run-time SIMD feature groups that this CPU has (and that are not disabled)."""
    from numpy._core._multiarray_umath import __cpu_dispatch__, __cpu_features__

    return [f for f in __cpu_dispatch__ if __cpu_features__.get(f)]


def torch_capability() -> str:
    import torch

    return torch.backends.cpu.get_cpu_capability().lower()


def paths() -> list[dict[str, str]]:
    """The kernel paths to rerun on, each as the environment variables that select it."""
    found = numpy_dispatched()
    out = [{"ATEN_CPU_CAPABILITY": "default", "NPY_DISABLE_CPU_FEATURES": " ".join(found)}]
    if torch_capability().startswith("avx512"):
        above_avx2 = [f for f in found if f != "X86_V3"]
        out.append(
            {"ATEN_CPU_CAPABILITY": "avx2", "NPY_DISABLE_CPU_FEATURES": " ".join(above_avx2)}
        )
    return out


def main(args: list[str]) -> int:
    for env in paths():
        shown = " ".join(f"{k}={v!r}" for k, v in env.items())
        print(f"float_kernels tests under {shown}", flush=True)
        cmd = [sys.executable, "-m", "pytest", "-m", "float_kernels", "-p", "no:cacheprovider"]
        code = subprocess.call([*cmd, *args], env={**os.environ, **env})
        if code != 0:
            return code
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
