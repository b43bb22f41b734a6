"""Evaluation: the paper reproduction (``charsim eval paper``) and sweeps over traffic densities."""
