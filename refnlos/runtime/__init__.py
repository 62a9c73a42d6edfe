"""What every compute layer shares: the Dr.Jit backend choice and the resource checks.

- :mod:`refnlos.runtime.backend`: ``llvm`` / ``cuda`` choice, LLVM discovery (only for the LLVM
  backend), the Dr.Jit array types, GPU memory queries.
- :mod:`refnlos.runtime.resources`: the one memory-check rule (planned bytes against a share of
  the memory available to the device that holds them).

Both ``refnlos.transport`` and ``refnlos.imaging`` use it, so neither imports the other. Nothing
here imports drjit at import time.
"""
