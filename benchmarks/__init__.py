"""Benchmarks of nmp_jax against independent implementations of the same closed loop.

``python -m benchmarks [--quick]`` runs everything and writes ``benchmarks/results``;
see ``benchmarks/README.md``. Modules: :mod:`~benchmarks.baselines` (NumPy, solve_ivp,
python-control and hand-written ``lax.scan`` loops), :mod:`~benchmarks.suite` (the
sections), :mod:`~benchmarks.measure` (timing, memory, FLOP counts),
:mod:`~benchmarks.profile` (kernels per step), :mod:`~benchmarks.machine`,
:mod:`~benchmarks.report` (table and plot), :mod:`~benchmarks.worker` (subprocesses).
"""
