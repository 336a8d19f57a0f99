"""The ground floor every package stands on, and which knows nothing of cities, radio or paths:
the one exception hierarchy (``errors``), atomic file writing and bounded reading (``fileio``),
the executor of every batch of independent tasks (``executor``), the cache folder (``cache``),
compiled kernels' set-up (``jit``) and imports on first use (``lazy``)."""
