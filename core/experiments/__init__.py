"""Accuracy experiments run as modules (python -m core.experiments.<name>); not imported by core itself."""
