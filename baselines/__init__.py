"""Baselines: the 3DGS-Base control and adapters for external streaming methods."""
