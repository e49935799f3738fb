"""Primitives: validation errors and checks, the package's one ``jit`` and its XLA
options, the batch-last layout, compensated sums, vectorisable trigonometry, counter-based
random numbers, crash-safe files and progress bars. Nothing here knows a quadrotor."""
