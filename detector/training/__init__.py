"""Training of the MCFF detector: RoI samples, the paper's loss, the loop and its log."""
