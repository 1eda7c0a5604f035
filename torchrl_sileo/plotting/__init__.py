"""The paper's figures and a sweep's table, from the CSV logs of runs.

A run folder (``recipes/train.py``'s run dir) holds ``eval.csv`` (``step`` = environment steps, ``reward``,
``seed``, ``agent_step``, ...), for SILEO agents ``skills.csv`` (skill counts at each evaluation) and
``skills/graph_<agent step>.json`` (the skill graph at each pruning), and, for hydra runs, ``.hydra/``. One
function per figure: :func:`plot_learning_curves` (runs against the published TD-MPC2 curve, packaged under
``data/tdmpc2_results``: the paper's figures 4-6), :func:`plot_pruning_curves` (skills and composites over
training), :func:`plot_skill_graph`, :func:`summarize_sweep` (mean ± std over seeds per setting of a sweep) and
:func:`plot_transfer` (matched skill distances and returns before and after a coupling, ``recipes/transfer.py``)
and :func:`summarize_transfer` (Table 1 over seeds),
:func:`plot_factoring` and :func:`plot_demo`, one module each.
"""

from __future__ import annotations

from torchrl_sileo.plotting._common import X_COLUMNS, curve, read_reference, read_runs
from torchrl_sileo.plotting.curves import plot_learning_curves, plot_pruning_curves
from torchrl_sileo.plotting.demo import plot_demo
from torchrl_sileo.plotting.factoring import plot_factoring
from torchrl_sileo.plotting.graphs import plot_skill_graph
from torchrl_sileo.plotting.sweeps import SweepSummary, summarize_sweep
from torchrl_sileo.plotting.transfer import TransferPanel, plot_transfer, summarize_transfer

__all__ = [
    "X_COLUMNS",
    "SweepSummary",
    "TransferPanel",
    "curve",
    "plot_demo",
    "plot_factoring",
    "plot_learning_curves",
    "plot_pruning_curves",
    "plot_skill_graph",
    "plot_transfer",
    "read_reference",
    "read_runs",
    "summarize_sweep",
    "summarize_transfer",
]
