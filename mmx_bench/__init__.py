"""mmx-bench: the Multi-modal Experts Network comparison, reproducible."""

import os

# The same seed must simulate the same bytes on every x86 machine. NumPy dispatches some float64
# functions (sin, cos, exp, log, ...) to its own AVX-512 code where the CPU has it, which rounds
# differently from the libm path every other x86 CPU takes (numpy/numpy#23523); so the suite's
# processes keep NumPy off those paths (set before NumPy is first imported; set the variable yourself to override).
os.environ.setdefault("NPY_DISABLE_CPU_FEATURES", "X86_V4 AVX512_ICL AVX512_SPR")

__version__ = "0.1.0"
