"""Policies beside the learned ones: constant and rule-based baselines, sampled PPO."""
