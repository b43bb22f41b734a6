"""The simulator: the only package that talks to SUMO (libsumo in-process, or TraCI)."""
