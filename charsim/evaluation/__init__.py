"""Evaluation: everything that measures the simulator, the policy and the IIN, above them.

- :mod:`~charsim.evaluation.metrics`: the behaviour signatures and per-cell measures.
- :mod:`~charsim.evaluation.policy`: the policy's measured bar (``charsim eval policy``).
- :mod:`~charsim.evaluation.checkpoints`: choosing a policy checkpoint (``charsim eval checkpoints``).
- :mod:`~charsim.evaluation.iin`: the IIN's measured bar (``charsim eval iin``).
- :mod:`~charsim.evaluation.sweep`: sweeps over traffic densities (``charsim eval densities``).
- :mod:`~charsim.evaluation.paper`: the paper reproduction (``charsim eval paper``).
- :mod:`~charsim.evaluation.drivers`: what SUMO's own drivers read as (``charsim eval drivers``).

Nothing below this package imports it; the CLI (and the service) on top do.
"""
