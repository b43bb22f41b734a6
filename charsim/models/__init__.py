"""Trained models that ship with charsim (each with a model card next to it)."""
