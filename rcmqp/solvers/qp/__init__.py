"""The QP backends: stages, budgets and one adapter per solver (docs/backends.md)."""

import sys
import types

if "proxsuite" not in sys.modules:
    # proxsuite's AVX2/AVX-512 builds round differently from run to run (their vector loops depend on
    # where its buffers land in memory); its generic build is as fast here and bit-reproducible
    _generic = types.ModuleType("proxsuite.instructionset")
    _generic.has_AVX512F = _generic.has_AVX2 = lambda: False
    sys.modules.setdefault("proxsuite.instructionset", _generic)
