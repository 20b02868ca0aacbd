"""The workflow around experiments: configuration, checkpoints, run logs, metrics, figures.

* :mod:`~torchcontain.workflow.config` -- dataclass configs with documented fields, YAML and
  ``--set`` overrides, validation.
* :mod:`~torchcontain.workflow.checkpoint` -- the checkpoint format (``weights_only`` loads).
* :mod:`~torchcontain.workflow.runlog` -- run directories, TensorBoard.
* :mod:`~torchcontain.workflow.metrics`, :mod:`~torchcontain.workflow.plotting` -- the
  paper's claims measured on a flight, and its figures (matplotlib is imported there only).
"""
