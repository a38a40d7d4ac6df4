"""Agents: SB3 training and evaluation on uncertainty observations, baselines."""
