"""Paper reproduction (``charsim eval paper``): Table 1 and Figures 2–5 of the IIN paper.

:func:`paper_report` writes one report directory::

    REPORT.md                  Table 1 (ours beside the paper's), goals, figures, notes
    fig2_robustness.png        accuracy over sigma_test for several sigma_train (l = 100)
    fig3_length.png            accuracy over l_test for several l_train (sigma = 0)
    fig4_true_vs_inferred.png  true vs inferred c_1..c_3, 3-std bands: LSTM, FF IIN, VI
    fig5_families.png          LSTM IIN on the gaussian, poisson and gamma families
    table1.{csv,parquet}       every Table 1 cell (accuracy mean/std/3 std/3 s.e., times)
    fig2_robustness.{csv,parquet}, fig3_length.{csv,parquet}, fig4_true_vs_inferred.{csv,parquet},
    fig5_families.{csv,parquet}  the numbers behind each figure (binned where plotted so)
    estimates.parquet          every single inference (true and inferred character)
    config.yaml, summary.json  the resolved configuration, the goals and file list
    models/                    the IINs the report trained (variants for Figures 2, 3, 5)

What is measured (choices the paper leaves open are fixed here and repeated in REPORT.md):

- Accuracy is the paper's ``1 − ||c_mu − ĉ_mu||² / N`` per inference; a cell is ``n``
  inferences on random windows of ``l`` steps from held-out trajectories (trajectories
  drawn uniformly, then a start where a full window fits); all methods see the same
  windows with the same noise draw. We report mean, std, ``mean ± 3 std`` (the paper's
  stated band) and ``3 s.e.`` (``3 std / sqrt(n)``; the paper's bands are as narrow as
  that).
- Single-point methods (feed-forward IIN, VI, l = 1) are scored on decision steps (where
  the driver chose the action it then held), so the pair (õ, ã) belongs together.
- Table 1 uses the test noise ``noise`` (default 0, as Figure 3); the likelihood methods are
  told the noise level, the IINs are trained for it (``sigma_train = noise``).
- Run time: ``s/inference`` is the wall time of one batched call over all ``n`` windows
  divided by ``n``; ``latency`` is the median wall time of one window inferred alone
  (B = 1), the paper's per-sample setting. Both on this machine's CPU, 1 torch thread
  unless the caller set more.
- Figures 2/3/5 need IINs trained with other ``sigma_train``, ``l_train`` and character
  families; the report trains them itself with one budget (``train`` base config +
  ``train_minutes``), generating the family datasets with :func:`charsim.datasets.generate`.

The directory is assembled under a temporary name and renamed at the end
(:func:`charsim.io.staged_dir`): an interrupted or failed run leaves nothing behind.

Modules: :mod:`~.config` (:class:`PaperConfig` and the paper's numbers), :mod:`~.scoring`
(held-out windows, accuracy records, binning), :mod:`~.timing` (latency, online updates,
the interleaved speed-up), :mod:`~.report` (:func:`paper_report`, step by step),
:mod:`~.markdown` (goals and ``REPORT.md``) and :mod:`~.plots` (the figures).
"""

from __future__ import annotations

from charsim.evaluation.paper.config import (
    FAMILY_BOX,
    PAPER_COMPLEXITY,
    PAPER_LSTM_200_SAMPLES_S,
    PAPER_RUNTIME_S,
    PAPER_TABLE1,
    SPEEDUP_GOAL,
    PaperConfig,
    make_config,
    quick_config,
    quick_train_config,
)
from charsim.evaluation.paper.report import Progress, paper_report
from charsim.evaluation.paper.scoring import HeldOut, binned

__all__ = [
    "FAMILY_BOX", "PAPER_COMPLEXITY", "PAPER_LSTM_200_SAMPLES_S", "PAPER_RUNTIME_S", "PAPER_TABLE1",
    "SPEEDUP_GOAL", "HeldOut", "PaperConfig", "Progress", "binned", "make_config", "paper_report",
    "quick_config", "quick_train_config",
]
