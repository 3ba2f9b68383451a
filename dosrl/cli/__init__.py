"""The command layer: Hydra entry points on top of the library.

* :mod:`.solve` — ``python -m dosrl`` (and the ``dosrl`` console script): config -> system ->
  game -> solver -> policy -> ``summary.json``, checkpoint and report;
* :mod:`.evaluate` — ``dosrl-evaluate`` (also ``dosrl evaluate``, ``python -m dosrl.evaluate``):
  Monte Carlo scoring of checkpoints and policies;
* :mod:`.command_line` — before Hydra runs: ``--version``, and every override checked against
  the config it changes (a typo: one line, exit status 2, nothing written);
* :mod:`.training` — the one training loop every learner runs under (time and step budgets,
  resuming, checkpoints, the optional exact reference);
* :mod:`.monitor` — TensorBoard (scalars and labelled figures) and the progress bar;
* :mod:`.figures` — the figures: policies and stage values for TensorBoard, ``levels.png``;
* :mod:`.report` — summaries, the console reports and atomic output files;
* :mod:`.hydra_config` — composing ``conf/``, run directories, refusing bad input cleanly, and
  the job's log (``dosrl.log``: the printed report and the libraries' INFO).

Nothing in the library imports this package.
"""
