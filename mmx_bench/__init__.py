"""mmx-bench: the Multi-modal Experts Network comparison, reproducible."""

import os

# The same seed must simulate the same bytes on every x86 machine. Where the CPU has AVX-512, NumPy runs
# some float64 functions (sin, cos, exp, log, ...) on AVX-512 code that rounds differently from the
# AVX2 and baseline paths (numpy/numpy#23523; those two agreed in tests/test_sim.py); so the suite's
# processes keep NumPy off it. Set before NumPy is first imported (the simulator warns if it was too
# late); set the variable yourself to override.
os.environ.setdefault("NPY_DISABLE_CPU_FEATURES", "X86_V4 AVX512_ICL AVX512_SPR")

__version__ = "0.1.0"
