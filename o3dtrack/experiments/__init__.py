"""The experiments behind ``o3dtrack bench`` and ``o3dtrack demo``: benchmarks, the demo, the
held-out generalisation runs and the monitor's fault injection, all on the library's own chain."""
